"""The robot store: LeRobot demonstrations → the 88-D action (SiMDex §3.1, "Sources").

    >>> robot = RobotStore.import_dataset("demos/", "g1_inspire", "out/robot")   # doctest: +SKIP

Per episode: read the embodiment's columns, check them (present, in range, finite), resample to
30 Hz, forward kinematics (or poses from the data), then :func:`simdex.representation.retarget`,
the one code path shared with the human pool. Per frame the 88-D mask says which dims are real:
the shared dims of each hand the robot has (deltas but the episode's last, one fingertip per finger
the hand has) and the first ``len(robot_dims.indices)`` robot dims.

The import is cut into shards of episodes (fixed size, in ``episode_index`` order) built by
:func:`import_shard` and assembled like the pool: byte-identical for any worker count, resumable
(done shards are skipped), and the manifest is written last.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError, check_int
from simdex.io import read_json, sha256_file
from simdex.layout import (
    ACTION_DIM,
    FINGERS,
    FPS,
    HANDS,
    ROBOT,
    SHARED_DIM,
    WINDOW,
    delta_slice,
    finger_slice,
)
from simdex.representation import retarget
from simdex.robot.embodiment import Embodiment
from simdex.robot.kinematics import (
    ForwardKinematics,
    poses_from_columns,
    resample_linear,
    resample_poses,
    resample_times,
)
from simdex.robot.limits import invalidate_frames, joint_limit_violations, resampled_flags
from simdex.sources.lerobot import LeRobotDataset, feature_array
from simdex.store import LEFT, RIGHT, EpisodeRecord, Store, shard_done, write_shard

log = logging.getLogger(__name__)

SHARD_EPISODES = 8
"""Episodes per shard (the unit of work)."""


JOINT_BOUND = 1e4
"""Largest |value| accepted in a feature the embodiment reads (radians, metres or the dataset's
own units); beyond it the episode is rejected, naming the field, index, frame and value."""


@dataclass(frozen=True)
class ImportTask:
    """One unit of work: episodes ``episodes`` of the dataset at ``root`` → shard ``out``;
    ``key`` (settings and the input files' size and mtime) decides whether a finished shard is
    reused."""

    root: str
    embodiment: str
    episodes: tuple[int, ...]
    out: str
    key: str = ""


@functools.lru_cache(maxsize=2)
def _dataset(root: str) -> LeRobotDataset:
    return LeRobotDataset.open(root)


@functools.lru_cache(maxsize=2)
def _kinematics(path: str) -> tuple[Embodiment, ForwardKinematics | None]:
    emb = Embodiment.load(path)
    return emb, (ForwardKinematics(emb) if emb.kinematics == "mujoco" else None)


def _columns(emb: Embodiment, table, where: str) -> dict[str, np.ndarray]:
    """The embodiment's features as float64 (n, dim) arrays, checked for range and NaNs."""
    cols = {f: feature_array(table, f, where) for f in sorted(emb.features())}
    used: dict[str, set[int]] = {f: set() for f in cols}
    used[emb.robot_feature] |= set(emb.robot_indices)
    used[emb.state_feature or emb.robot_feature] |= set(emb.state_indices or emb.robot_indices)
    for hand in emb.hands.values():
        for j in hand.joints:
            used[j.feature].add(j.index)
        refs = [hand.wrist, hand.wrist_rotation, *hand.tips.values(), *hand.knuckles.values()]
        for r in refs:
            if r is not None and r.kind == "feature":
                k = {"quat_wxyz": 4, "quat_xyzw": 4, "rotvec": 3, "matrix": 9}.get(r.format, 3)
                used[r.name] |= set(range(r.index, r.index + k))
    for f, idx in used.items():
        dim = cols[f].shape[1]
        if idx and max(idx) >= dim:
            raise InputError(where, f"field {f!r}: index {max(idx)} out of range (dim {dim})")
        sub = cols[f][:, sorted(idx)]
        bad = ~np.isfinite(sub)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            cols_bad = sorted({sorted(idx)[c] for c in np.flatnonzero(bad.any(axis=0))})
            raise InputError(where, f"field {f!r}: non-finite values (NaN/inf) in "
                                    f"{len(rows)} frames (first {rows[0]}), indices {cols_bad}")
        big = np.abs(sub) > JOINT_BOUND
        if big.any():
            r, c = np.argwhere(big)[0]
            raise InputError(where, f"field {f!r}[{sorted(idx)[c]}] = {sub[r, c]:g} in frame "
                                    f"{r}: beyond ±{JOINT_BOUND:g} (not a joint value)")
    return cols


def _mask(emb: Embodiment, n: int, tip_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame validity bits (n,) uint8 and the 88-D mask (n, 88) bool."""
    mask = np.zeros((n, ACTION_DIM), dtype=bool)
    valid = np.zeros(n, dtype=np.uint8)
    for h, side in enumerate(HANDS):
        if side not in emb.hands:
            continue
        valid |= (LEFT, RIGHT)[h]
        mask[:-1, delta_slice(h)] = True  # the last frame's delta is not valid (simdex.layout)
        for k in range(len(FINGERS)):
            if tip_mask[h, k]:
                mask[:, finger_slice(h, k)] = True
    mask[:, ROBOT.start:ROBOT.start + len(emb.robot_indices)] = True
    return valid, mask


@functools.lru_cache(maxsize=64)
def _video_info(path: str):
    """(n_frames, fps) of a video, or the reason it cannot be read (one open per file, however
    many episodes share it)."""
    from simdex.video import video_info

    try:
        info = video_info(path)
    except InputError as e:
        return e.reason
    return info.n_frames, info.fps


def _video_problem(path: str, v_from: float, v_to: float) -> str | None:
    """Why an episode's clip ``[v_from, v_to)`` s of ``path`` cannot be used, or None."""
    info = _video_info(path)
    if isinstance(info, str):
        return f"video cannot be read ({info})"
    n, fps = info
    if fps <= 0 or n <= 0:
        return f"video reports {n} frames at {fps:g} fps"
    if v_to * fps > n + 1:  # one frame of rounding
        return (f"video has {n} frames ({n / fps:.2f} s), the episode's clip ends at "
                f"{v_to:.2f} s")
    return None


def episode_record(ds: LeRobotDataset, emb: Embodiment, fk: ForwardKinematics | None,
                   index: int, notes: list | None = None) -> EpisodeRecord:
    """One episode → its record with the 42-D shared action, robot dims and 88-D mask.
    ``notes`` collects (path, reason) of inputs flagged but kept (a video that does not fit).

    Raises
    ------
    InputError
        Naming the dataset, the episode and the field for any bad input.
    """
    info = ds.episode(index)
    notes = [] if notes is None else notes
    where = f"{ds.root}: episode {index}"
    table = ds.episode_table(index)
    ds.check_widths(table, emb.features(), where, info.data_file)
    cols = _columns(emb, table, where)
    n_in = len(next(iter(cols.values())))
    at = resample_times(n_in, ds.fps, where)
    beyond = _beyond_limits(emb, fk, cols, where, notes)
    if problem := ds.timestamp_problem(table):
        notes.append((where, f"{problem}; resampled by fps, in frame_index order"))
    if len(at) < WINDOW:
        raise InputError(where, f"field length: {len(at)} frames at 30 Hz, shorter than one "
                                f"{WINDOW}-frame window")
    if fk is not None:
        adr, q = fk.joint_values(cols)
        wrist, tips = fk.run(adr, resample_linear(q, at))  # joints interpolated, then FK
        axes, tip_mask = fk.axes, fk.tip_mask
    else:
        wrist, tips, axes, tip_mask = poses_from_columns(emb, cols)
        wrist = np.stack([resample_poses(wrist[:, h], at) for h in range(2)], axis=1)
        tips = resample_linear(tips, at)
    n = len(at)
    ret = retarget(wrist, tips, axes)
    action = ret.action.copy()
    valid, mask = _mask(emb, n, tip_mask)
    action[~mask[:, :SHARED_DIM]] = 0.0
    robot = np.zeros((n, ACTION_DIM - SHARED_DIM), dtype=np.float32)
    robot[:, :len(emb.robot_indices)] = resample_linear(
        cols[emb.robot_feature][:, list(emb.robot_indices)], at)  # commanded: the target
    state = np.zeros_like(robot)
    s_idx = list(emb.state_indices or emb.robot_indices)
    state[:, :len(s_idx)] = resample_linear(cols[emb.state_feature or emb.robot_feature][:, s_idx],
                                            at)  # measured: the input
    video, v_from, v_to = ds.video(index)
    if video:
        reason = _video_problem(str(ds.root / video), v_from, v_to)
        if reason:
            notes.append((f"{ds.root / video}", f"{reason}; episode {index} is kept without "
                                                "video"))
            video, v_from, v_to = "", 0.0, 0.0
    meta = {"episode_index": index, "data_file": info.data_file, "fps_source": ds.fps,
            "n_frames_source": n_in, "video_from": v_from, "video_to": v_to,
            "embodiment": emb.name}
    rec = EpisodeRecord(path=f"episode_{index:06d}", task=info.task, instruction=info.task,
                        session=ds.name, action=action, valid=valid, wrist=ret.wrist,
                        video=video, confidence_known=False, metadata=meta, robot=robot,
                        mask=mask, robot_state=state)
    if beyond.any():
        invalidate_frames(rec, resampled_flags(beyond, at))
    return rec


def _beyond_limits(emb: Embodiment, fk: ForwardKinematics | None, cols: dict[str, np.ndarray],
                   where: str, notes: list) -> np.ndarray:
    """Source frames (n,) bool with a joint value beyond its limits by more than the margin
    (:mod:`simdex.robot.limits`), noted in ``notes``; every frame beyond is an error."""
    n = len(next(iter(cols.values())))
    if fk is None:
        return np.zeros(n, dtype=bool)
    found, beyond = joint_limit_violations(emb, cols, fk.model)
    if not found:
        return beyond
    said = found[0].describe(n)
    if len(found) > 1:
        said += "; also " + ", ".join(f"{v.feature!r}[{v.index}] ({v.joint}, {v.n_frames})"
                                      for v in found[1:4])
        said += f" and {len(found) - 4} more columns" if len(found) > 4 else ""
    if beyond.all():
        raise InputError(where, f"every frame is beyond the joint limits: {said}")
    notes.append((where, f"{int(beyond.sum())} of {n} frames beyond the joint limits made "
                         f"invalid: {said}"))
    return beyond


def import_shard(task: ImportTask) -> str:
    """Import one shard of episodes and write it (skipped when already complete)."""
    out = Path(task.out)
    if shard_done(out, task.key):
        return task.out
    ds = _dataset(task.root)
    emb, fk = _kinematics(task.embodiment)
    records, errors = [], []
    for i in task.episodes:
        try:
            records.append(episode_record(ds, emb, fk, i, notes=errors))
        except InputError as e:
            log.warning("skipped: %s", e)
            errors.append((e.path, e.reason))
        except MemoryError:
            raise
        except Exception as e:  # one bad episode never costs the rest of the import
            log.warning("skipped: episode %d: unexpected %s: %s", i, type(e).__name__, e)
            errors.append((f"{ds.root}: episode {i}",
                           f"unreadable episode ({type(e).__name__}: {e}); skipped"))
    write_shard(out, records, errors, robot=True, key=task.key)
    return task.out


def resampling(fps: float | None) -> str:
    """How a store's frames relate to its dataset's, in words: "" when the rates match."""
    if fps is None or float(fps) == FPS:
        return ""
    return (f"{float(fps):g} fps resampled to {FPS} Hz (joint values interpolated linearly, "
            "then forward kinematics; poses slerped)")


def _flat_names(names) -> list | None:
    """A feature's ``names`` in ``info.json`` as one list of strings: a list, a list holding one
    list (``[["a", "b"]]``), or a dict with one list (``{"motors": [...]}``); None otherwise."""
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    return None


def robot_dim_names(ds: LeRobotDataset, emb: Embodiment) -> dict[str, list[str]]:
    """Names of the robot dims, ``{"action": [...], "state": [...]}``: the dataset's own name of
    each column where ``info.json`` gives one, else the model joint the embodiment maps to it
    (``hands.*.joints``), else ``robot.NN``."""
    joint_of = {(j.feature, j.index): j.joint for h in emb.hands.values() for j in h.joints}
    s_feat = emb.state_feature or emb.robot_feature
    s_idx = emb.state_indices or emb.robot_indices
    out = {}
    for key, feat, idx in (("action", emb.robot_feature, emb.robot_indices),
                           ("state", s_feat, s_idx)):
        given = _flat_names(ds.features.get(feat, {}).get("names")) or []
        names = []
        for k, i in enumerate(idx):
            name = given[i] if i < len(given) else (
                joint_of.get((feat, i)) or joint_of.get((s_feat, s_idx[k])) or f"robot.{k:02d}")
            names.append(name)
        out[key] = names
    return out


def _inputs(ds: LeRobotDataset, emb: Embodiment) -> dict[str, str]:
    """sha256 of the dataset's metadata and data files and of the embodiment's files."""
    root = ds.root
    files = sorted(p for p in (root / "meta").rglob("*") if p.is_file())
    files += sorted({root / e.data_file for e in ds.episodes if (root / e.data_file).exists()})
    out = {p.relative_to(root).as_posix(): sha256_file(p) for p in files}
    for p in emb.files():
        out[f"embodiment/{p.name}"] = sha256_file(p)
    return out


class RobotStore(Store):
    """A robot store: the pool's arrays plus ``robot`` (n, 46) float32 (the commanded joints,
    the target's robot dims), ``robot_state`` (n, 46) float32 (the same joints as measured, the
    policy's input) and ``mask`` (n, 88) bool.

    Attributes
    ----------
    import_stats : dict        after :meth:`import_dataset`: episodes, frames, seconds, frames/s
    """

    kind = "robot"
    import_stats: dict | None = None

    @classmethod
    def import_dataset(cls, dataset: str | Path, embodiment: str | Path | Embodiment,
                       out: str | Path, workers: int | None = None,
                       progress: Callable[[int, int], None] | None = None, engine=None,
                       shard_episodes: int = SHARD_EPISODES,
                       overwrite: bool = False) -> RobotStore:
        """Import (or resume importing) a LeRobot dataset into a robot store.

        Parameters
        ----------
        dataset : LeRobot v2.1 / v3.0 dataset root
        embodiment : built-in name, TOML path, or a loaded :class:`Embodiment`
        out : the store directory to write
        workers : processes for the local engine (default: all cores)
        progress : called as ``progress(done, total)`` in shards
        engine : an engine from :func:`simdex.engines.local.get_engine` (default local)
        shard_episodes : episodes per shard (the unit of work; part of the settings)
        overwrite : replace whatever ``out`` holds (otherwise a directory holding anything but a
            robot store is refused); the new store replaces the old one only once complete

        Raises
        ------
        InputError
            When the dataset's metadata, the embodiment file or its model is unusable (bad
            episodes are recorded in ``errors.parquet`` and skipped instead).
        """
        import time

        from simdex.build import build_store, digest, file_stat, require_an_episode

        t0 = time.perf_counter()
        _dataset.cache_clear()  # in-process units must see the files as they are now
        _kinematics.cache_clear()
        _video_info.cache_clear()
        ds = LeRobotDataset.open(Path(dataset).resolve())
        emb = embodiment if isinstance(embodiment, Embodiment) else Embodiment.load(embodiment)
        if emb.kinematics == "mujoco":
            _kinematics(str(emb.path))  # compile and check names once, before any work
        emb.check_widths(ds.features, str(ds.root))  # every index within its feature, once
        out = Path(out)
        if not ds.episodes:
            raise SimdexError(f"{ds.root}: the dataset has no episodes")
        check_int("shard_episodes", shard_episodes)
        settings = {"embodiment": emb.name, "embodiment_sha256": emb.checksum(),
                    "dataset_version": ds.version, "fps_source": ds.fps,
                    "shard_episodes": shard_episodes, "robot_names": robot_dim_names(ds, emb)}
        if ds.fps != FPS:  # said once per import, not per episode
            log.warning("%s: %g fps, resampled to %d Hz (joint values interpolated linearly, "
                        "then forward kinematics)", ds.root, ds.fps, FPS)
        root = ds.root
        meta_files = sorted(p for p in (root / "meta").rglob("*") if p.is_file())
        fingerprint = {p.relative_to(root).as_posix(): file_stat(p) for p in meta_files}
        for e in ds.episodes:
            fingerprint.setdefault(e.data_file, file_stat(root / e.data_file))
        meta_fp = {k: v for k, v in fingerprint.items() if k.startswith("meta/")}
        idx = [e.index for e in ds.episodes]
        data_of = {e.index: e.data_file for e in ds.episodes}

        def make_tasks(shard_root: Path) -> list[ImportTask]:
            tasks = []
            for k, i in enumerate(range(0, len(idx), shard_episodes)):
                part = tuple(idx[i:i + shard_episodes])
                files = {data_of[j]: fingerprint[data_of[j]] for j in part}
                tasks.append(ImportTask(str(ds.root), str(emb.path), part,
                                        str(shard_root / f"{k:06d}"),
                                        key=digest([settings, meta_fp, files])))
            return tasks

        log.info("robot import: %d episodes", len(idx))
        old_alignment = None
        if (out / "manifest.json").exists():
            try:
                old_alignment = read_json(out / "manifest.json").get("alignment")
            except (OSError, ValueError, AttributeError):
                pass
        manifest = build_store(out, "robot", settings, fingerprint, make_tasks, import_shard,
                               "robot import", source_root=str(ds.root),
                               inputs=lambda: _inputs(ds, emb), engine=engine, workers=workers,
                               progress=progress, overwrite=overwrite, errors=ds.notes,
                               check=lambda ts: require_an_episode(ts, str(ds.root), "imported"))
        if manifest is None:
            return cls.open(out)
        if old_alignment:
            log.warning("%s: rebuilt, so its alignment to %s no longer applies and was dropped "
                        "(fit it again: simdex robot align)", out,
                        old_alignment.get("pool", {}).get("path", "?"))
        dt = time.perf_counter() - t0
        store = cls.open(out)
        store.import_stats = {"episodes": manifest["n_episodes"], "frames": manifest["n_frames"],
                              "errors": manifest["n_errors"], "seconds": dt,
                              "frames_per_s": manifest["n_frames"] / dt if dt > 0 else 0.0}
        log.info("robot import: %(frames)d frames in %(seconds).1f s (%(frames_per_s).0f "
                 "frames/s)", store.import_stats)
        return store

    # -- alignment (simdex.robot.align) --------------------------------------------------
    @property
    def alignment(self):
        """The :class:`simdex.robot.align.Alignment` fitted to this store, or None."""
        from simdex.robot.align import Alignment

        d = self.manifest.get("alignment")
        return Alignment.from_dict(d) if d else None

    def set_alignment(self, alignment) -> None:
        """Record ``alignment`` in the manifest (None removes it), replacing an earlier one and
        saying so. The stored arrays are not touched: the raw action stays what export and
        training read; the cascade reads :meth:`aligned`."""
        from simdex.outdir import claim
        from simdex.store import check_seal, write_sealed

        with claim(self.path, "robot"):
            manifest = read_json(self.path / "manifest.json")
            # an edit since the open is refused, not sealed in with the new alignment
            check_seal(self.path / "manifest.json", manifest, remedy="rebuild the store")
            old = manifest.get("alignment")
            if old is not None and alignment is not None:
                log.warning("%s: replacing the alignment fitted to %s", self.path,
                            old.get("pool", {}).get("path", "?"))
            if alignment is None:
                manifest.pop("alignment", None)
            else:
                manifest["alignment"] = alignment.to_dict()
            manifest = write_sealed(self.path / "manifest.json", manifest)
        self.manifest = manifest

    def aligned(self) -> RobotStore:
        """This store as the cascade reads it: with its alignment applied (itself if none)."""
        from simdex.robot.align import aligned_view

        a = self.alignment
        return self if a is None else aligned_view(self, a)

    def summary(self) -> dict:
        """Counts for ``simdex robot info``."""
        n_frames = self.column("n_frames")
        robot_dims = int(np.asarray(self.mask[:1, ROBOT]).sum()) if self.n_frames else 0
        return {
            "path": str(self.path),
            "source_root": self.manifest.get("source_root", ""),
            "embodiment": self.manifest.get("settings", {}).get("embodiment", ""),
            "episodes": self.n_episodes,
            "frames": self.n_frames,
            "samples": self.n_samples,
            "hours": float(n_frames.sum()) / 30.0 / 3600.0,
            "instructions": self.instructions.column("instruction").to_pylist(),
            "with_video": int(self.column("has_video").sum()),
            "robot_dims": robot_dims,
            "fps_source": self.manifest.get("settings", {}).get("fps_source"),
            "resampled": resampling(self.manifest.get("settings", {}).get("fps_source")),
            "alignment": self.manifest.get("alignment"),
            "errors": [dict(path=p, reason=r) for p, r in zip(
                self.errors.column("path").to_pylist(), self.errors.column("reason").to_pylist(),
                strict=True)],
        }
