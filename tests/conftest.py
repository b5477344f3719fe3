"""Shared fixtures: the bundled real EgoDex episodes and a pool built from them once."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
EGODEX = REPO / "data" / "egodex_sample"
G1 = REPO / "data" / "g1_inspire_pick_bottle"


@pytest.fixture(scope="session")
def egodex_root() -> Path:
    return EGODEX


@pytest.fixture(scope="session")
def real_pool(tmp_path_factory):
    """A pool of all 13 bundled real episodes (built once per test session)."""
    from simdex.pool import Pool

    out = tmp_path_factory.mktemp("real_pool") / "pool"
    return Pool.build(EGODEX, out, workers=1)


@pytest.fixture(scope="session")
def g1_store(tmp_path_factory):
    """All 100 real G1 + Inspire episodes imported once per test session."""
    from simdex.robot import RobotStore

    out = tmp_path_factory.mktemp("g1") / "robot"
    return RobotStore.import_dataset(G1, "g1_inspire", out, workers=1)


def copy_episodes(dst: Path, rels: list[str]) -> Path:
    """Copy some real episodes (hdf5 and mp4) into a fresh root ``dst``."""
    for rel in rels:
        for ext in (".hdf5", ".mp4"):
            src = (EGODEX / rel).with_suffix(ext)
            if src.exists():
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, (dst / rel).with_suffix(ext))
    return dst
