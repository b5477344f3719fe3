"""simdex: mine egocentric human data that resembles robot demonstrations (SiMDex).

The main objects, imported lazily so ``import simdex`` stays instant::

    simdex.Pool.build(root, out) / simdex.Pool.open(path)          human pool store
    simdex.RobotStore.import_dataset(dataset, embodiment, out)      robot store
    simdex.mine(robot, pool, out, simdex.MineConfig(...))           the three-stage cascade
    simdex.Run.open(path)                                           a finished run
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Pool": "simdex.pool",
    "Store": "simdex.store",
    "RobotStore": "simdex.robot.store",
    "Embodiment": "simdex.robot.embodiment",
    "mine": "simdex.cascade.mine",
    "sample_random": "simdex.cascade.mine",
    "MineConfig": "simdex.cascade.mine",
    "RecallConfig": "simdex.cascade.recall",
    "Run": "simdex.cascade.run",
    "EgoDexConfig": "simdex.sources.egodex",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'simdex' has no attribute {name!r}")
