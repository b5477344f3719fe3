"""Executors that run units of work: :mod:`simdex.engines.local` (processes on this machine) and
:mod:`simdex.engines.ray` (a Ray cluster, the optional extra). Both keep item order, so outputs
never depend on the engine or the worker count."""
