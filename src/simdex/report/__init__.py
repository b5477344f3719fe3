"""The static HTML report of a mining run: :mod:`simdex.report.page` (``write_report``) and
:mod:`simdex.report.plots` (its figures)."""
