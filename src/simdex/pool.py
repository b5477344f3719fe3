"""The human pool: EgoDex episodes turned into a store of window samples.

    >>> pool = Pool.build("data/egodex_sample", "out/pool")      # doctest: +SKIP
    >>> pool = Pool.open("out/pool"); pool.n_samples             # doctest: +SKIP

The build is cut into shards of episodes (sorted by path); each shard is one unit of work
(:func:`build_shard`) that any engine can run, and the store is assembled from the shards in
order. So the store is byte-for-byte the same for any number of workers, and a build killed at any
point resumes from the shards already done.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.io import read_json, sha256_file
from simdex.sources.egodex import EgoDexConfig, find_episodes, process_episode, read_raw
from simdex.store import EpisodeRecord, Store, assemble, shard_done, write_shard

log = logging.getLogger(__name__)

SHARD_EPISODES = 64
"""Episodes per shard: small enough to balance across workers, large enough to amortise."""


@dataclass(frozen=True)
class ShardTask:
    """One unit of work: episodes ``paths`` of ``root`` → store shard ``out``."""

    root: str
    paths: tuple[str, ...]
    out: str
    config: EgoDexConfig
    checksums: bool = True


def _video_frames(path: Path) -> int:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else -1
    finally:
        cap.release()


def _one(root: Path, rel: str, cfg: EgoDexConfig) -> tuple[EpisodeRecord, list[tuple[str, str]]]:
    rec = process_episode(read_raw(root / rel, root), cfg)
    notes: list[tuple[str, str]] = []
    if rec.video:
        nv = _video_frames(root / rec.video)
        if nv != rec.n_frames:
            notes.append((rec.video, f"video has {nv} frames, {rel} has {rec.n_frames}; "
                                     "video ignored"))
            rec.video = ""
    return rec, notes


def build_shard(task: ShardTask) -> str:
    """Process one shard of episodes and write it (skipped when already complete)."""
    out = Path(task.out)
    if shard_done(out):
        return task.out
    root = Path(task.root)
    records, errors, inputs = [], [], {}
    for rel in task.paths:
        if task.checksums:
            try:
                inputs[rel] = sha256_file(root / rel)
                mp4 = (root / rel).with_suffix(".mp4")
                if mp4.exists():
                    inputs[str(Path(rel).with_suffix(".mp4"))] = sha256_file(mp4)
            except OSError as e:
                errors.append((rel, f"unreadable file ({e})"))
                continue
        try:
            rec, notes = _one(root, rel, task.config)
        except InputError as e:
            errors.append((e.path, e.reason))
            continue
        records.append(rec)
        errors += notes
    write_shard(out, records, errors, robot=False, inputs=inputs)
    return task.out


class Pool(Store):
    """The human pool store (see :mod:`simdex.store` for the arrays)."""

    kind = "pool"

    @classmethod
    def build(cls, root: str | Path, out: str | Path, workers: int | None = None,
              config: EgoDexConfig | None = None, engine=None,
              progress: Callable[[int, int], None] | None = None,
              shard_episodes: int = SHARD_EPISODES) -> Pool:
        """Build (or resume building) a pool from every ``*.hdf5`` under ``root``.

        Parameters
        ----------
        root : directory walked for EgoDex episodes (``<root>/**/<N>.hdf5``)
        out : the store directory to write
        workers : processes for the local engine (default: all cores)
        config : quality settings; part of the manifest
        engine : an engine from :func:`simdex.engines.local.get_engine` (default local)
        progress : called as ``progress(done, total)`` in shards
        shard_episodes : episodes per shard (the unit of work)
        """
        from simdex.engines.local import run_shards

        root, out = Path(root).resolve(), Path(out)
        cfg = config or EgoDexConfig()
        if not root.is_dir():
            raise SimdexError(f"{root}: no such directory")
        paths = [p.relative_to(root).as_posix() for p in find_episodes(root)]
        if not paths:
            raise SimdexError(f"{root}: no EgoDex episodes (*.hdf5) found")
        settings = {"egodex": cfg.to_dict(), "shard_episodes": shard_episodes,
                    "episode_paths_sha": _list_hash(paths)}
        if (out / "manifest.json").exists():
            if read_json(out / "manifest.json").get("settings") == settings:
                log.info("%s is already built with these settings", out)
                return cls.open(out)
            (out / "manifest.json").unlink()  # a rebuild: never leave a stale complete marker
        shard_root = out / "_shards"
        tasks = [ShardTask(str(root), tuple(paths[i:i + shard_episodes]),
                           str(shard_root / f"{k:06d}"), cfg)
                 for k, i in enumerate(range(0, len(paths), shard_episodes))]
        log.info("pool build: %d episodes", len(paths))
        run_shards(build_shard, tasks, "pool build", engine, workers, progress)
        assemble(out, [Path(t.out) for t in tasks], kind="pool", settings=settings, inputs={},
                 source_root=str(root))
        shutil.rmtree(shard_root, ignore_errors=True)
        return cls.open(out)

    def summary(self) -> dict:
        """Counts for ``simdex pool info``: episodes, samples, hours, tasks, errors, validity."""
        n_frames = self.column("n_frames")
        tasks = self.column("task")
        uniq, counts = np.unique(tasks, return_counts=True) if len(tasks) else ([], [])
        return {
            "path": str(self.path),
            "episodes": self.n_episodes,
            "frames": self.n_frames,
            "samples": self.n_samples,
            "hours": float(n_frames.sum()) / 30.0 / 3600.0,
            "short_episodes": self.manifest.get("n_short_episodes", 0),
            "tasks": dict(zip(map(str, uniq), map(int, counts), strict=True)),
            "with_video": int(self.column("has_video").sum()),
            "without_confidences": int((~self.column("confidence_known")).sum()),
            "valid_left": _weighted(self.column("valid_left"), n_frames),
            "valid_right": _weighted(self.column("valid_right"), n_frames),
            "samples_valid_left": float(((np.asarray(self.sample_valid) & 1) > 0).mean())
            if self.n_samples else 0.0,
            "samples_valid_right": float(((np.asarray(self.sample_valid) & 2) > 0).mean())
            if self.n_samples else 0.0,
            "errors": [dict(path=p, reason=r) for p, r in zip(
                self.errors.column("path").to_pylist(), self.errors.column("reason").to_pylist(),
                strict=True)],
        }


def _weighted(frac: np.ndarray, w: np.ndarray) -> float:
    return float((frac * w).sum() / max(w.sum(), 1))


def _list_hash(paths: list[str]) -> str:
    import hashlib

    return hashlib.sha256("\n".join(paths).encode()).hexdigest()
