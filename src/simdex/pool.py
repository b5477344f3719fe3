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

from simdex.errors import InputError, SimdexError, check_int
from simdex.io import atomic_write_json, read_json, sha256_file
from simdex.layout import WINDOW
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
                    check=lambda tasks: (require_an_episode(tasks, str(root), "read"),
                                         require_a_sample(tasks, str(root))),
                    errors=rejected, overwrite=overwrite)
        return cls.open(out)

    @classmethod
    def add(cls, pool: str | Path, roots: list[str | Path], workers: int | None = None,
            engine=None, progress: Callable[[int, int], None] | None = None,
            shard_episodes: int = SHARD_EPISODES) -> tuple[Pool, dict]:
        """Append the EgoDex episodes under ``roots`` to the pool at ``pool``.

        An episode already in the pool (the same file, by resolved path) is skipped and
        reported; one whose file changed since it was added is an error naming it (rebuild the
        pool to take the new bytes). The new episodes are read in shards, as by :meth:`build`
        (resumable after a kill), and appended after the pool's own: every existing sample
        keeps its id, so the persisted pose indexes are extended, not rebuilt
        (:mod:`simdex.cascade.index_cache`). The grown pool equals a pool built from the same
        episodes in the same order, up to MiniLM's batch rounding of the new instructions'
        embeddings (see ``docs/formats.md``). The old pool stays readable until the grown one
        replaces it.

        Returns the grown pool and ``{"added": [...], "skipped": [(path, reason)], ...}``.
        """
        from simdex.build import digest, file_stat, run_shards
        from simdex.outdir import claim, ensure_free_space, swap_into_place
        from simdex.store import assemble, store_checksum, write_sealed

        pool = Path(pool)
        base = cls.open(pool)
        src_root = Path(base.manifest.get("source_root") or pool).resolve()
        cfg = EgoDexConfig(**base.manifest["settings"]["egodex"])
        have = {(src_root / p).resolve() for p in base.column("path")}
        built = _read_json_or(pool / "build.json", {}).get("fingerprint", {})
        inputs = base.manifest.get("inputs", {})
        skipped: list[tuple[str, str]] = []
        new: list[tuple[Path, str]] = []  # (root, path relative to it)
        seen: set[Path] = set()
        rejected: list[tuple[str, str]] = []
        for root in roots:
            root = Path(root).resolve()
            if not root.is_dir():
                raise SimdexError(f"{root}: no such directory")
            for ep in find_episodes(root, rejected):
                absolute = (root / ep.relative_to(root)).resolve()
                stored = _stored_path(absolute, src_root)
                if absolute in have:
                    _check_unchanged(absolute, stored, built, inputs)
                    skipped.append((stored, "already in the pool"))
                    continue
                if absolute in seen:
                    skipped.append((stored, "given twice"))
                    continue
                seen.add(absolute)
                new.append((root, ep.relative_to(root).as_posix()))
        for rel, reason in rejected:
            log.warning("skipped: %s: %s", rel, reason)
        for path, reason in skipped:
            log.info("skipped: %s: %s", path, reason)
        report = {"added": [], "skipped": skipped, "rejected": rejected,
                  "episodes_before": base.n_episodes}
        if not new:
            log.info("%s: nothing to add (%d already in the pool)", pool, len(skipped))
            return base, report
        with claim(pool, "pool") as staging:
            shard_root = staging / "_add"
            tasks = []
            for root in dict.fromkeys(r for r, _ in new):
                rels = [q for r, q in new if r == root]
                for k, i in enumerate(range(0, len(rels), shard_episodes)):
                    part = tuple(rels[i:i + shard_episodes])
                    files = {f: file_stat(root / f) for f in part}
                    tasks.append(ShardTask(str(root), part,
                                           str(shard_root / f"{digest(str(root))[:12]}-{k:06d}"),
                                           cfg, key=digest([{"egodex": cfg.to_dict()}, files])))
            run_shards(build_shard, tasks, "pool add", engine, workers, progress)
            for t in tasks:
                _rebase_shard(Path(t.out), Path(t.root), src_root)
            need = sum(f.stat().st_size for f in (pool / "frames").glob("*.npy"))
            need += sum(f.stat().st_size for t in tasks for f in Path(t.out).glob("*.npy"))
            ensure_free_space(staging, 2 * need, "growing the pool")
            for d in ("frames", "samples"):
                shutil.rmtree(staging / d, ignore_errors=True)
            settings = {**base.manifest["settings"]}
            paths = base.column("path").tolist() + [
                _stored_path((r / q).resolve(), src_root) for r, q in new]
            settings["episode_paths_sha"] = _list_hash(paths)
            manifest = assemble(staging, [Path(t.out) for t in tasks], kind="pool",
                                settings=settings, inputs={},
                                source_root=base.manifest.get("source_root", ""), base=base)
            manifest["grown_from"] = {"sha256": store_checksum(base),
                                      "n_samples": base.n_samples,
                                      "n_episodes": base.n_episodes}
            write_sealed(staging / "manifest.json", manifest)
            fingerprint = {**built, **{_stored_path((r / q).resolve(), src_root):
                                       file_stat(r / q) for r, q in new}}
            atomic_write_json(staging / "build.json", {"fingerprint": fingerprint})
            shutil.rmtree(shard_root, ignore_errors=True)
            del base
            swap_into_place(staging, pool, keep=("indexes",))
        grown = cls.open(pool)
        report["added"] = paths[report["episodes_before"]:]
        return grown, report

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
            "indexes": _index_sets(self.path / "indexes"),
            "grown_from": self.manifest.get("grown_from"),
            "errors": [dict(path=p, reason=r) for p, r in zip(
                self.errors.column("path").to_pylist(), self.errors.column("reason").to_pylist(),
                strict=True)],
        }


def require_a_sample(tasks, where: str) -> None:
    """Refuse to assemble a pool without a single sample: every episode read is shorter than
    one window (an empty pool is an error, not a result)."""
    lengths = [m["n_frames"] for t in tasks for m in read_json(Path(t.out) / "episodes.json")]
    if lengths and max(lengths) < WINDOW:
        raise InputError(where, f"no sample: the {len(lengths)} episode(s) read are all shorter "
                                f"than one {WINDOW}-frame window (longest {max(lengths)} frames), "
                                "so the pool would be empty (stopped; nothing was replaced)")


def _stored_path(absolute: Path, src_root: Path) -> str:
    """How a pool records an episode's file: relative to its source root when under it, else
    absolute (an episode added from another root)."""
    try:
        return absolute.relative_to(src_root).as_posix()
    except ValueError:
        return absolute.as_posix()


def _check_unchanged(absolute: Path, stored: str, built: dict, inputs: dict) -> None:
    """An episode already in the pool must still be the file it was: an error naming it if
    its bytes changed (size and mtime first; the sha256 only when those moved)."""
    from simdex.build import file_stat

    if built.get(stored) == file_stat(absolute):
        return
    want = inputs.get(stored)
    if want is not None and sha256_file(absolute) == want:
        return
    raise SimdexError(f"{absolute}: already in the pool, but its bytes changed since it was "
                      "added (stopped; rebuild the pool with simdex pool build to take the new "
                      "file)")


def _rebase_shard(shard: Path, root: Path, src_root: Path) -> None:
    """Rewrite a shard's paths (episodes, videos, errors, inputs), relative to ``root``, as the
    pool records them (:func:`_stored_path`)."""
    if (shard / "_REBASED").exists():  # a resumed add: this shard's paths are final already
        return

    def fix(rel: str) -> str:
        return _stored_path((root / rel).resolve(), src_root) if rel else rel

    metas = read_json(shard / "episodes.json")
    for m in metas:
        m["path"], m["video"] = fix(m["path"]), fix(m["video"])
    atomic_write_json(shard / "episodes.json", metas)
    atomic_write_json(shard / "errors.json", [[fix(p), r] for p, r in
                                              read_json(shard / "errors.json")])
    atomic_write_json(shard / "inputs.json", {fix(p): h for p, h in
                                              read_json(shard / "inputs.json").items()})
    (shard / "_REBASED").write_text("")


def _index_sets(root: Path) -> list[dict]:
    """The persisted pose index sets beside a pool (:mod:`simdex.cascade.index_cache`)."""
    from simdex.cascade.index_cache import sets_of

    return [{"dir": d.name, "parts": {n: p.get("kind") for n, p in info.get("parts", {}).items()},
             "bytes": sum(int(f.get("bytes", 0)) for f in info.get("files", {}).values())}
            for d, info in sets_of(root)]


def _read_json_or(path: Path, default):
    try:
        return read_json(path)
    except (OSError, ValueError):
        return default


def _weighted(frac: np.ndarray, w: np.ndarray) -> float:
    return float((frac * w).sum() / max(w.sum(), 1))


def _list_hash(paths: list[str]) -> str:
    import hashlib

    return hashlib.sha256("\n".join(paths).encode()).hexdigest()
