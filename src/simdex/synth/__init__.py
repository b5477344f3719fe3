"""Synthetic data for scale tests and benchmarks.

- :mod:`simdex.synth.egodex`: bimanual hand episodes in the real EgoDex HDF5 layout
  (:class:`SynthConfig`, :func:`generate_episode`, :func:`write_egodex`, :func:`render_video`).
- :mod:`simdex.synth.pool`: a pool store written directly from generated episodes
  (:func:`synth_pool`), up to the paper's 32M samples.
- :mod:`simdex.synth.skills`: the hand model and the library of labelled skills (:data:`SKILLS`).
"""

from __future__ import annotations

from simdex.synth.egodex import (
    JOINT_NAMES,
    SynthConfig,
    generate_episode,
    render_video,
    write_egodex,
    write_hdf5,
)
from simdex.synth.pool import synth_pool
from simdex.synth.skills import SKILLS

__all__ = ["JOINT_NAMES", "SKILLS", "SynthConfig", "generate_episode", "render_video",
           "synth_pool", "write_egodex", "write_hdf5"]
