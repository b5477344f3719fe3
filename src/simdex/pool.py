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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError, check_int
from simdex.io import sha256_file
from simdex.sources.egodex import (
    POSITION_BOUND_M,
    EgoDexConfig,
    find_episodes,
    process_episode,
    read_raw,
)
from simdex.store import EpisodeRecord, Store, shard_done, write_shard

log = logging.getLogger(__name__)

SHARD_EPISODES = 64
"""Episodes per shard: small enough to balance across workers, large enough to amortise."""


@dataclass(frozen=True)
class ShardTask:
    """One unit of work: episodes ``paths`` of ``root`` → store shard ``out``; ``key`` (settings
    and the files' size and mtime) decides whether a finished shard can be reused."""

    root: str
    paths: tuple[str, ...]
    out: str
    config: EgoDexConfig
    checksums: bool = True
    key: str = ""


def _video_frames(path: Path) -> int:
    """The video's frame count from its container, -1 if it cannot be opened."""
    from simdex.video import video_info

    try:
        return video_info(path).n_frames
    except InputError:
        return -1


def _one(root: Path, rel: str, cfg: EgoDexConfig) -> tuple[EpisodeRecord, list[tuple[str, str]]]:
    rec = process_episode(read_raw(root / rel, root), cfg)
    notes: list[tuple[str, str]] = []
    if rec.metadata.get("untracked_frames"):
        notes.append((rel, f"{rec.metadata['untracked_frames']} frame(s) with non-finite or "
                           f"out-of-range joints (beyond {POSITION_BOUND_M:g} m) marked invalid"))
    if rec.video:
        nv = _video_frames(root / rec.video)
        if nv < 0:
            notes.append((rec.video, f"video cannot be opened or decoded; {rel} is kept "
                                     "without video"))
            rec.video = ""
        elif nv != rec.n_frames:
            notes.append((rec.video, f"video has {nv} frames, {rel} has {rec.n_frames}; "
                                     "video ignored"))
            rec.video = ""
    return rec, notes


def build_shard(task: ShardTask) -> str:
    """Process one shard of episodes and write it (skipped when already complete)."""
    out = Path(task.out)
    if shard_done(out, task.key):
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
        except MemoryError:
            raise
        except Exception as e:  # one bad file never costs the rest of the build
            log.warning("%s: unexpected %s while reading: %s", rel, type(e).__name__, e)
            errors.append((rel, f"unreadable episode ({type(e).__name__}: {e}); skipped"))
            continue
        records.append(rec)
        errors += notes
    write_shard(out, records, errors, robot=False, inputs=inputs, key=task.key)
    return task.out


class Pool(Store):
    """The human pool store (see :mod:`simdex.store` for the arrays)."""

    kind = "pool"

    @classmethod
    def build(cls, root: str | Path, out: str | Path, workers: int | None = None,
              config: EgoDexConfig | None = None, engine=None,
              progress: Callable[[int, int], None] | None = None,
              shard_episodes: int = SHARD_EPISODES, overwrite: bool = False) -> Pool:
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
        overwrite : replace whatever ``out`` holds (otherwise a directory holding anything but a
            pool is refused); the new store always replaces the old one only once complete
        """
        from simdex.build import build_store, digest, file_stat, require_an_episode

        root, out = Path(root).resolve(), Path(out)
        cfg = config or EgoDexConfig()
        if not root.is_dir():
            raise SimdexError(f"{root}: no such directory")
        check_int("shard_episodes", shard_episodes)
        rejected: list[tuple[str, str]] = []
        paths = [p.relative_to(root).as_posix() for p in find_episodes(root, rejected)]
        for rel, reason in rejected:
            log.warning("skipped: %s: %s", rel, reason)
        if not paths:
            first = f" ({rejected[0][0]}: {rejected[0][1]})" if rejected else ""
            raise SimdexError(f"{root}: no EgoDex episodes (*.hdf5) found{first}")
        settings = {"egodex": cfg.to_dict(), "shard_episodes": shard_episodes,
                    "episode_paths_sha": _list_hash(paths)}
        # each episode's files (the .hdf5 and, if present, its .mp4) with size and mtime
        files_of = {}
        for rel in paths:
            mp4 = Path(rel).with_suffix(".mp4").as_posix()
            files_of[rel] = {f: file_stat(root / f) for f in (rel, mp4)
                             if f == rel or (root / mp4).exists()}
        fingerprint = {f: st for files in files_of.values() for f, st in files.items()}
        shard_cfg = {"egodex": cfg.to_dict(), "checksums": True}

        def make_tasks(shard_root: Path) -> list[ShardTask]:
            out_tasks = []
            for k, i in enumerate(range(0, len(paths), shard_episodes)):
                part = tuple(paths[i:i + shard_episodes])
                files = {f: st for r in part for f, st in files_of[r].items()}
                out_tasks.append(ShardTask(str(root), part, str(shard_root / f"{k:06d}"), cfg,
                                           key=digest([shard_cfg, files])))
            return out_tasks

        log.info("pool build: %d episodes", len(paths))
        build_store(out, "pool", settings, fingerprint, make_tasks, build_shard, "pool build",
                    source_root=str(root), engine=engine, workers=workers, progress=progress,
                    check=lambda tasks: require_an_episode(tasks, str(root), "read"),
                    errors=rejected, overwrite=overwrite)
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
