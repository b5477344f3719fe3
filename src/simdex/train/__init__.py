"""Co-training on robot demonstrations and mined human samples (SiMDex §3.3).

- :mod:`simdex.train.data`: robot and human items in the 88-D action space, the two weighted
  streams (:class:`~simdex.train.data.StreamSampler`), normalisation statistics.
- :mod:`simdex.train.flow`: the π0 flow-matching objective (masked MSE) and the Euler sampler.
- :mod:`simdex.train.model`: the :class:`~simdex.train.model.Policy` interface and a small
  reference transformer.
- :mod:`simdex.train.loop`: :func:`~simdex.train.loop.train`, checkpoints, resume.
- :mod:`simdex.train.evaluate`: ``evaluate.evaluate(model, robot)`` on held-out robot data
  (single-sample and mean-of-K MSE, energy score, trivial baselines).
- :mod:`simdex.train.flywheel`: :func:`~simdex.train.flywheel.flywheel`, closed-loop adaptive
  mining (mine, train, score on held-out robot windows, re-mine by error).

Importing this package imports no torch; the submodules that need it import it themselves.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "train": "loop", "TrainConfig": "loop", "TrainResult": "loop", "load_policy": "loop",
    "evaluate_policy": "evaluate", "EvalResult": "evaluate",  # evaluate() is in .evaluate
    "PolicyConfig": "model", "Policy": "model", "Observation": "model",
    "flywheel": "flywheel", "FlywheelConfig": "flywheel", "FlywheelResult": "flywheel",
    "validation_split": "data",
    "NormStats": "data", "StreamSampler": "data", "ChunkSource": "data", "load_mined": "data",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'simdex.train' has no attribute {name!r}")
    return getattr(importlib.import_module(f"simdex.train.{_EXPORTS[name]}"), name)
