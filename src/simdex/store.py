"""The on-disk store shared by the human pool and the robot store (layout in ``docs/formats.md``).

A store is a directory::

    manifest.json          format, kind, version, counts, build settings, input checksums
    episodes.parquet       one row per episode (column list: EPISODE_COLUMNS)
    errors.parquet         inputs that were skipped: path, reason
    instructions.parquet   instruction_id, instruction (distinct, sorted)
    embeddings.npy         (n_instructions, 384) float32, l2-normalised MiniLM embeddings
    frames/action.npy      (n_frames, 42) float16   shared action (simdex.layout)
    frames/valid.npy       (n_frames,)    uint8     bit 0: left hand valid, bit 1: right hand valid
    frames/wrist.npy       (n_frames, 2, 7) float16  canonical wrist pose per hand, body frame:
                           position (m), then the unit quaternion (x, y, z, w) of R·F, where
                           F = diag(1, 1, −1) for the (mirrored, improper) left hand, I for the
                           right; :meth:`Store.wrist_pose` unpacks it
    frames/robot.npy       (n_frames, 46) float32   robot stores only: robot-specific dims
    frames/mask.npy        (n_frames, 88) bool      robot stores only: valid dims of the 88-D action
    samples/episode.npy    (n_samples,) int32   episode id of each window sample
    samples/start.npy      (n_samples,) int64   global frame index of the window's first frame
    samples/valid.npy      (n_samples,) uint8   per-hand validity over all 31 frames (same bits)

Frames of episode ``e`` are rows ``first_frame[e] : first_frame[e] + n_frames[e]``; a sample's
window is rows ``start : start + 31`` and its action chunk rows ``start : start + 30``.

Stores are built in shards (:func:`write_shard`), one shard of episodes to one shard of the
store, then put together by :func:`assemble`; the unit of work is the same for every engine.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from simdex.errors import StoreError
from simdex.io import (
    atomic_save_npy,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_parquet,
    load_npy,
    open_memmap_reserved,
    read_json,
)
from simdex.layout import (
    ACTION_DIM,
    FPS,
    HORIZON,
    ROBOT_DIM,
    SHARED_DIM,
    WINDOW,
    delta_slice,
    tips_slice,
)

log = logging.getLogger(__name__)

FORMAT = "simdex-store"
VERSION = 1
LEFT, RIGHT = 1, 2  # validity bits (a source may add its own flags in higher bits)

EPISODE_COLUMNS = (
    "episode", "path", "task", "instruction", "instruction_id", "n_frames", "first_frame",
    "n_samples", "first_sample", "session", "valid_left", "valid_right", "has_video", "video",
    "confidence_known", "metadata",
)


@dataclass
class EpisodeRecord:
    """One episode after its source and :func:`simdex.representation.retarget`.

    Attributes
    ----------
    path : str
        Source file or episode key, relative to the source root.
    task, instruction, session : str
    action : float32 array of shape (n, 42)
    valid : uint8 array of shape (n,)     validity bits per frame
    wrist : float32 array of shape (n, 2, 3, 4)
    video : str                           video path relative to the source root, "" if none
    confidence_known : bool               False when the source had no confidences
    metadata : dict                       everything else the source knows (JSON-serialisable)
    robot : float32 array of shape (n, 46), robot stores only: the commanded joints (target)
    mask : bool array of shape (n, 88), robot stores only
    robot_state : float32 array of shape (n, 46), robot stores only: the same joints as measured
        (the policy's input; None: the store was written before it existed)
    """

    path: str
    task: str
    instruction: str
    session: str
    action: np.ndarray
    valid: np.ndarray
    wrist: np.ndarray
    video: str = ""
    confidence_known: bool = True
    metadata: dict[str, Any] = field(default_factory=dict)
    robot: np.ndarray | None = None
    mask: np.ndarray | None = None
    robot_state: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.action)


# ---------------------------------------------------------------------------------------------
# Writing.

_DONE = "_DONE"

POSITION_BOUND = 1000.0
"""Largest finite value accepted in a stored frame's action or wrist position (metres, radians);
a frame beyond it (or one that would overflow float16) is made invalid and counted."""


def shard_done(shard_dir: Path, key: str = "") -> bool:
    """True when the shard is complete and was made with ``key`` (its inputs and settings)."""
    marker = Path(shard_dir) / _DONE
    try:
        return marker.read_text() == key
    except (OSError, UnicodeDecodeError):
        return False


def sanitize_frames(rec: EpisodeRecord) -> int:
    """Make frames with non-finite or out-of-range values invalid (values zeroed), in place, so
    the float16 store never holds ``inf`` on a valid frame. Returns how many frames it changed."""
    a = np.asarray(rec.action, dtype=np.float64).reshape(rec.n_frames, -1)
    w = np.asarray(rec.wrist, dtype=np.float64).reshape(rec.n_frames, -1)
    bad = ~(np.isfinite(a).all(axis=1) & np.isfinite(w).all(axis=1)
            & (np.abs(a).max(axis=1, initial=0.0) <= POSITION_BOUND)
            & (np.abs(w).max(axis=1, initial=0.0) <= POSITION_BOUND))
    for name in ("robot", "robot_state"):
        if getattr(rec, name) is None:
            continue
        r = np.asarray(getattr(rec, name), dtype=np.float64)
        bad_r = ~np.isfinite(r).all(axis=1)
        if bad_r.any():
            setattr(rec, name, np.where(bad_r[:, None], 0.0, r).astype(np.float32))
            if rec.mask is not None:
                rec.mask = rec.mask.copy()
                rec.mask[bad_r, SHARED_DIM:] = False
        bad |= bad_r
    if not bad.any():
        return 0
    rec.action = np.where(bad[:, None], 0.0, a).astype(np.float32)
    wr = np.asarray(rec.wrist, dtype=np.float32).copy()
    wr[bad] = np.eye(3, 4, dtype=np.float32)
    rec.wrist = wr
    rec.valid = np.where(bad, rec.valid & ~np.uint8(LEFT | RIGHT), rec.valid).astype(np.uint8)
    if rec.mask is not None:
        rec.mask = rec.mask.copy()
        rec.mask[bad, :SHARED_DIM] = False
    return int(bad.sum())


def write_shard(shard_dir: Path, records: list[EpisodeRecord], errors: list[tuple[str, str]],
                robot: bool, inputs: dict[str, str] | None = None, key: str = "") -> None:
    """Write one shard's episodes, errors and input checksums; the completion marker is last
    and holds ``key``, so a rerun reuses the shard only if its inputs and settings match."""
    shard_dir = Path(shard_dir)
    if shard_dir.exists():
        shutil.rmtree(shard_dir)  # a half-written shard from a killed run, or a stale one
    shard_dir.mkdir(parents=True)
    errors = list(errors)
    for r in records:
        k = sanitize_frames(r)
        if k:
            errors.append((r.path, f"{k} frame(s) with non-finite or out-of-range values "
                                   f"(beyond {POSITION_BOUND:g}) marked invalid"))
    n = [r.n_frames for r in records]

    def cat(get, shape, dtype):
        return np.concatenate([get(r) for r in records]) if records else np.zeros(shape, dtype)

    atomic_save_npy(shard_dir / "action.npy",
                    cat(lambda r: r.action.astype(np.float16), (0, SHARED_DIM), np.float16))
    atomic_save_npy(shard_dir / "valid.npy",
                    cat(lambda r: r.valid.astype(np.uint8), (0,), np.uint8))
    atomic_save_npy(shard_dir / "wrist.npy", cat(lambda r: pack_wrist(r.wrist), (0, 2, 7),
                                                 np.float16))
    if robot:
        atomic_save_npy(shard_dir / "robot.npy",
                        cat(lambda r: r.robot.astype(np.float32), (0, ROBOT_DIM), np.float32))
        atomic_save_npy(shard_dir / "mask.npy",
                        cat(lambda r: r.mask.astype(bool), (0, ACTION_DIM), bool))
        atomic_save_npy(shard_dir / "robot_state.npy",
                        cat(lambda r: (r.robot if r.robot_state is None else r.robot_state)
                            .astype(np.float32), (0, ROBOT_DIM), np.float32))
    meta = [
        dict(path=r.path, task=r.task, instruction=r.instruction, session=r.session,
             n_frames=n_i, video=r.video, confidence_known=r.confidence_known,
             metadata=r.metadata)
        for r, n_i in zip(records, n, strict=True)
    ]
    atomic_write_json(shard_dir / "episodes.json", meta)
    atomic_write_json(shard_dir / "errors.json", [list(e) for e in errors])
    atomic_write_json(shard_dir / "inputs.json", inputs or {})
    atomic_write_bytes(shard_dir / _DONE, key.encode())


_MIRROR = np.diag([1.0, 1.0, -1.0])


def pack_wrist(wrist: np.ndarray) -> np.ndarray:
    """Canonical wrist poses ``(n, 2, 3, 4)`` → the stored ``(n, 2, 7)`` float16 form."""
    from simdex.representation import quat_from_matrix

    n = len(wrist)
    out = np.zeros((n, 2, 7), dtype=np.float32)
    for h in range(2):
        R = np.asarray(wrist[:, h, :, :3], dtype=np.float64)
        if h == 0:
            R = R @ _MIRROR
        out[:, h, :3] = wrist[:, h, :, 3]
        if n:
            out[:, h, 3:] = quat_from_matrix(R)
    return out.astype(np.float16)


def unpack_wrist(packed: np.ndarray) -> np.ndarray:
    """Stored ``(..., 2, 7)`` → canonical ``[R | o]`` of shape ``(..., 2, 3, 4)`` float32."""
    p = np.asarray(packed, dtype=np.float32)
    q = p[..., 3:] / np.maximum(np.linalg.norm(p[..., 3:], axis=-1, keepdims=True), 1e-12)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))
    R[..., 0, :, 2] *= -1  # the left hand's frame is mirrored: R·F with F = diag(1, 1, −1)
    return np.concatenate([R, p[..., :3, None]], axis=-1)


def window_valid(valid: np.ndarray, n_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    """Sample table from per-frame validity: every start with a full 31-frame window.

    Parameters
    ----------
    valid : uint8 array of shape (total_frames,)
    n_frames : int array of shape (n_episodes,)

    Returns
    -------
    episode : int32 (n_samples,), start : int64 (n_samples,), sample_valid : uint8 (n_samples,)
    """
    n_frames = np.asarray(n_frames, dtype=np.int64)
    first = np.cumsum(n_frames) - n_frames
    n_samp = np.maximum(np.asarray(n_frames, dtype=np.int64) - (WINDOW - 1), 0)
    episode = np.repeat(np.arange(len(n_frames), dtype=np.int32), n_samp)
    offs = np.arange(n_samp.sum()) - np.repeat(np.cumsum(n_samp) - n_samp, n_samp)
    start = np.repeat(first, n_samp) + offs
    out = np.zeros(len(start), dtype=np.uint8)
    for bit in (LEFT, RIGHT):
        ok = ((valid & bit) > 0).astype(np.int64)
        csum = np.concatenate([[0], np.cumsum(ok)])
        full = (csum[start + WINDOW] - csum[start]) == WINDOW
        out |= np.where(full, bit, 0).astype(np.uint8)
    return episode, start.astype(np.int64), out


MOTION = ("wrist_m_s", "rotation_rad_s", "fingertip_m_s")
"""The columns of ``samples/motion.npy``: a window's mean speeds over its 30 steps."""


def window_motion(action: np.ndarray, start: np.ndarray, sample_valid: np.ndarray,
                  block: int = 1 << 18) -> np.ndarray:
    """Motion energy of every window: mean wrist translation speed (m/s), wrist rotation speed
    (rad/s) and fingertip speed in the wrist frame (m/s, the mean over the five fingertips)
    over its 30 steps, the larger of the hands valid in the window.

    Parameters
    ----------
    action : (n_frames, 42) the shared action (float16 as stored)
    start, sample_valid : (n_samples,) each window's first frame and validity bits

    Returns
    -------
    float32 array of shape (n_samples, 3), columns :data:`MOTION`
    """
    start = np.asarray(start, np.int64)
    sample_valid = np.asarray(sample_valid)
    out = np.zeros((len(start), 3), np.float32)
    # samples are sorted by start: each block reads the frames its windows span, once
    for i in range(0, len(start), block):
        st, sv = start[i:i + block], sample_valid[i:i + block]
        lo, hi = int(st[0]), int(st[-1]) + HORIZON + 1
        a = np.asarray(action[lo:hi], np.float32)
        rel = st - lo
        for h, bit in enumerate((LEFT, RIGHT)):
            d = a[:, delta_slice(h)]
            p = a[:, tips_slice(h)].reshape(len(a), 5, 3)
            tip = np.zeros(len(a), np.float32)
            tip[:-1] = np.sqrt(((p[1:] - p[:-1]) ** 2).sum(axis=2)).mean(axis=1)
            speeds = np.stack([np.sqrt((d[:, :3] ** 2).sum(axis=1)),
                               np.sqrt((d[:, 3:] ** 2).sum(axis=1)), tip], axis=1)
            c = np.zeros((len(a) + 1, 3))
            np.cumsum(speeds, axis=0, out=c[1:])
            mean = ((c[rel + HORIZON] - c[rel]) * (FPS / HORIZON)).astype(np.float32)
            mean[(sv & bit) == 0] = 0.0
            np.maximum(out[i:i + block], mean, out=out[i:i + block])
    return out


def _concat_npy(parts: list[Path], out: Path) -> None:
    """Concatenate shard ``.npy`` files into one without holding them all in memory."""
    arrays = [load_npy(p) for p in parts]
    total = sum(len(a) for a in arrays)
    tail, dtype = arrays[0].shape[1:], arrays[0].dtype
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    # blocks allocated up front: a full disk is one DiskFullError naming the file, no SIGBUS
    mm = open_memmap_reserved(tmp, dtype, (total,) + tail)
    try:
        i = 0
        for a in arrays:
            mm[i:i + len(a)] = a
            i += len(a)
        mm.flush()
        del mm
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def file_checksums(root: Path) -> dict[str, dict]:
    """``{relative path: {"bytes": n, "sha256": hex}}`` of every file of a store but the
    manifest and the build record, sorted by path."""
    from simdex.io import sha256_file

    root = Path(root)
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if (not p.is_file() or rel in ("manifest.json", "build.json") or rel.startswith("_")
                or p.name.startswith(".")):
            continue
        out[rel] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    return out


def base_metas(store: Store) -> list[dict]:
    """A store's episodes as the ``episodes.json`` records of a shard (for :func:`assemble`)."""
    e = store.episodes
    cols = {c: e.column(c).to_pylist() for c in (
        "path", "task", "instruction", "session", "n_frames", "video", "confidence_known",
        "metadata")}
    return [dict(path=cols["path"][i], task=cols["task"][i], instruction=cols["instruction"][i],
                 session=cols["session"][i], n_frames=int(cols["n_frames"][i]),
                 video=cols["video"][i], confidence_known=bool(cols["confidence_known"][i]),
                 metadata=json.loads(cols["metadata"][i] or "{}"))
            for i in range(store.n_episodes)]


def assemble(out: Path, shard_dirs: list[Path], kind: str, settings: dict, inputs: dict[str, str],
             source_root: str, extra_errors: list[tuple[str, str]] = (),
             base: Store | None = None) -> dict:
    """Put shards together into the store at ``out``; the manifest is written last.

    The result depends only on the shards' contents and order, never on how many workers wrote
    them. ``inputs`` (path -> sha256) is merged with the shards' own; ``extra_errors`` are
    inputs rejected before any shard (listed first in ``errors.parquet``). With ``base``, a
    store whose episodes come first (``simdex pool add``): its arrays are copied, its samples,
    motion and embeddings reused, and the result is the store that assembling its shards and
    these would give. Returns the manifest.
    """
    from simdex.embed import embed_texts

    out = Path(out)
    robot = kind == "robot"
    metas: list[dict] = base_metas(base) if base is not None else []
    errors: list[list[str]] = ([[p, r] for p, r in zip(
        base.errors.column("path").to_pylist(), base.errors.column("reason").to_pylist(),
        strict=True)] if base is not None else [])
    errors += [list(e) for e in extra_errors]
    if base is not None:
        inputs = {**base.manifest.get("inputs", {}), **inputs}
    for d in shard_dirs:
        metas += read_json(d / "episodes.json")
        errors += read_json(d / "errors.json")
        inputs = {**inputs, **read_json(d / "inputs.json")}
    names = ["action", "valid", "wrist"] + (["robot", "mask", "robot_state"] if robot else [])
    for name in names:
        first = [base.path / "frames" / f"{name}.npy"] if base is not None else []
        _concat_npy(first + [d / f"{name}.npy" for d in shard_dirs],
                    out / "frames" / f"{name}.npy")

    n_frames = np.array([m["n_frames"] for m in metas], dtype=np.int64)
    e0, f0 = (base.n_episodes, base.n_frames) if base is not None else (0, 0)
    valid = load_npy(out / "frames" / "valid.npy", mmap=False)
    s_ep, s_start, s_valid = window_valid(valid[f0:], n_frames[e0:])
    s_ep, s_start = (s_ep + e0).astype(np.int32), s_start + f0
    motion = window_motion(load_npy(out / "frames" / "action.npy"), s_start, s_valid)
    if base is not None:  # windows never cross episodes: the base's samples stay as they are
        s_ep = np.concatenate([np.asarray(base.sample_episode), s_ep])
        s_start = np.concatenate([np.asarray(base.sample_start), s_start])
        s_valid = np.concatenate([np.asarray(base.sample_valid), s_valid])
        motion = np.concatenate([np.asarray(base.motion), motion])
    atomic_save_npy(out / "samples" / "episode.npy", s_ep)
    atomic_save_npy(out / "samples" / "start.npy", s_start)
    atomic_save_npy(out / "samples" / "valid.npy", s_valid)
    atomic_save_npy(out / "samples" / "motion.npy", motion)

    instructions = sorted({m["instruction"] for m in metas})
    instr_id = {s: i for i, s in enumerate(instructions)}
    atomic_write_parquet(out / "instructions.parquet", pa.table({
        "instruction_id": pa.array(range(len(instructions)), pa.int32()),
        "instruction": pa.array(instructions, pa.string())}))
    known = {}
    if base is not None:  # the model is loaded only for instructions the base lacks
        known = dict(zip(base.instructions.column("instruction").to_pylist(),
                         np.asarray(base.embeddings), strict=True))
    new = [t for t in instructions if t not in known]
    if new or not instructions:
        known.update(zip(new, embed_texts(new), strict=True))
    atomic_save_npy(out / "embeddings.npy",
                    np.stack([known[t] for t in instructions]).astype(np.float32)
                    if instructions else embed_texts([]))

    first_frame = np.cumsum(n_frames) - n_frames
    n_samples = np.bincount(s_ep, minlength=len(metas)).astype(np.int64)
    first_sample = np.cumsum(n_samples) - n_samples
    vfrac = [np.zeros(len(metas), np.float32), np.zeros(len(metas), np.float32)]
    for e in range(len(metas)):
        v = valid[first_frame[e]:first_frame[e] + n_frames[e]]
        for h, bit in enumerate((LEFT, RIGHT)):
            vfrac[h][e] = float(((v & bit) > 0).mean()) if len(v) else 0.0
    episodes = pa.table({
        "episode": pa.array(range(len(metas)), pa.int32()),
        "path": [m["path"] for m in metas],
        "task": [m["task"] for m in metas],
        "instruction": [m["instruction"] for m in metas],
        "instruction_id": pa.array([instr_id[m["instruction"]] for m in metas], pa.int32()),
        "n_frames": pa.array(n_frames, pa.int64()),
        "first_frame": pa.array(first_frame, pa.int64()),
        "n_samples": pa.array(n_samples, pa.int64()),
        "first_sample": pa.array(first_sample, pa.int64()),
        "session": [m["session"] for m in metas],
        "valid_left": pa.array(vfrac[0], pa.float32()),
        "valid_right": pa.array(vfrac[1], pa.float32()),
        "has_video": pa.array([bool(m["video"]) for m in metas], pa.bool_()),
        "video": [m["video"] for m in metas],
        "confidence_known": pa.array([m["confidence_known"] for m in metas], pa.bool_()),
        "metadata": [json.dumps(m["metadata"], sort_keys=True) for m in metas],
    })
    atomic_write_parquet(out / "episodes.parquet", episodes)
    atomic_write_parquet(out / "errors.parquet", pa.table({
        "path": pa.array([e[0] for e in errors], pa.string()),
        "reason": pa.array([e[1] for e in errors], pa.string())}))
    manifest = {
        "format": FORMAT, "version": VERSION, "kind": kind,
        "n_episodes": len(metas), "n_frames": int(n_frames.sum()), "n_samples": int(len(s_ep)),
        "n_errors": len(errors), "n_short_episodes": int((n_frames < WINDOW).sum()),
        "n_instructions": len(instructions), "source_root": source_root,
        "settings": settings, "inputs": dict(sorted(inputs.items())),
        "files": file_checksums(out),
    }
    return write_sealed(out / "manifest.json", manifest)


# ---------------------------------------------------------------------------------------------
# Self-checksums of manifests and run records.

SEAL = "self_sha256"
"""The key under which ``manifest.json`` and ``run.json`` carry the sha256 of their own
canonical content (:func:`canonical_sha256`): a hand edit of any field is caught on open."""


def canonical_sha256(record: dict) -> str:
    """sha256 of ``record`` without its :data:`SEAL` key, as compact JSON with sorted keys (the
    content, not the bytes: re-indenting the file keeps it)."""
    import hashlib

    body = {k: v for k, v in record.items() if k != SEAL}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


def seal(record: dict) -> dict:
    """``record`` (JSON-able) with its :data:`SEAL` set to its canonical checksum."""
    plain = json.loads(json.dumps(record))  # tuples to lists etc.: what a reader will parse
    return {**plain, SEAL: canonical_sha256(plain)}


def write_sealed(path: Path, record: dict) -> dict:
    """Write ``record`` sealed (:func:`seal`) to ``path`` atomically; returns what was written.
    Every writer of a ``manifest.json`` or ``run.json`` goes through here."""
    sealed = seal(record)
    atomic_write_json(path, sealed)
    return sealed


_UNSEALED_WARNED: set[str] = set()


def check_seal(path: Path, record: dict, remedy: str) -> bool:
    """Check ``record`` (read from ``path``) against its :data:`SEAL`: True when it matches,
    False when it has none (written by a simdex before self-checksums: opened, with a warning
    once per file and process, its counts still checked against the arrays by the caller);
    :class:`StoreError` when it differs (the file was edited after it was written)."""
    want = record.get(SEAL)
    if want is None:
        if str(path) not in _UNSEALED_WARNED:
            _UNSEALED_WARNED.add(str(path))
            log.warning("%s: no self-checksum (written by an earlier simdex); its counts are "
                        "checked against the data, its other fields cannot be (%s to record "
                        "one)", path, remedy)
        return False
    if want != canonical_sha256(record):
        raise StoreError(f"{path}: its content does not match its self-checksum (edited after "
                         f"it was written; {remedy})")
    return True


def unknown_files(root: Path, listed, known: tuple[str, ...] = ()) -> list[str]:
    """Files under ``root`` that are neither in ``listed`` (relative paths) nor under one of the
    ``known`` top-level entries (the record itself, caches with their own checks), sorted:
    what a store or run holds that is not part of it (never read; ``simdex verify`` names them
    and ``--strict`` fails on them)."""
    import os

    root = Path(root)
    listed = set(listed)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        if rel_dir == Path("."):
            dirnames[:] = [d for d in dirnames if d not in known]
        for name in filenames:
            rel = (rel_dir / name).as_posix()
            if rel not in listed and not (rel_dir == Path(".") and name in known):
                out.append(rel)
    return sorted(out)


# ---------------------------------------------------------------------------------------------
# Reading.


def check_listed(root: Path, listing: Path, files, verify: bool | None, limit: int,
                 remedy: str) -> None:
    """:func:`check_files` for the ``files`` table of ``listing`` (a manifest or ``run.json``):
    checksums when ``verify``, or, when ``verify`` is None, when the files total at most
    ``limit`` bytes; sizes otherwise."""
    if not isinstance(files, dict):
        raise StoreError(f"{listing}: no file checksums (written before checksums; {remedy})")
    total = sum(int(f.get("bytes", 0)) for f in files.values())
    check_files(root, files, verify if verify is not None else total <= limit, remedy)


def check_files(root: Path, files: dict[str, dict], checksums: bool,
                remedy: str = "rebuild the store") -> None:
    """Every file listed exists with its size (and, if ``checksums``, its sha256); raises
    :class:`StoreError` naming the first file that does not, and what is wrong with it."""
    from simdex.io import sha256_file

    root = Path(root)
    for rel, want in files.items():
        p = root / rel
        if not p.is_file():
            raise StoreError(f"{p}: missing (incomplete; {remedy})")
        size = p.stat().st_size
        if size != want.get("bytes"):
            raise StoreError(f"{p}: {size:,} bytes, the manifest says {want.get('bytes'):,} "
                             f"(truncated or replaced; {remedy})")
    if checksums:
        for rel, want in files.items():
            if sha256_file(root / rel) != want.get("sha256"):
                raise StoreError(f"{root / rel}: checksum mismatch (changed after it was "
                                 f"written; {remedy})")


class Store:
    """A read-only, memory-mapped view of a pool or robot store.

    Use :meth:`open`; arrays are memory-mapped, so opening a 32M-sample store is instant and
    gathers touch only the pages they read.
    """

    kind: str | None = None

    VERIFY_ON_OPEN_BYTES = 256 << 20
    """Stores up to this size are checked against their checksums on every open (sha256 runs at
    about 1.1 GB/s here, so 0.25 s at most); larger ones check sizes only unless ``verify``."""

    REQUIRED = ("episodes.parquet", "errors.parquet", "instructions.parquet", "embeddings.npy",
                "frames/action.npy", "frames/valid.npy", "frames/wrist.npy",
                "samples/episode.npy", "samples/start.npy", "samples/valid.npy")
    """Files every store's manifest lists (a robot store's adds :attr:`ROBOT_FILES`)."""
    ROBOT_FILES = ("frames/robot.npy", "frames/mask.npy")
    KNOWN = ("manifest.json", "build.json", "indexes")
    """Entries of a store directory that its ``files`` table does not list but that are its own:
    the manifest, the build record and the persisted pose indexes (which check themselves,
    :mod:`simdex.cascade.index_cache`). Anything else unlisted is unknown and never read."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest
        listed = manifest.get("files", {})

        def optional(rel: str) -> np.ndarray | None:
            # only files the manifest lists are read: a stray copy is never loaded
            return load_npy(self.path / rel) if rel in listed else None

        f, s = self.path / "frames", self.path / "samples"
        self.action = load_npy(f / "action.npy")          # (n_frames, 42) float16
        self.valid = load_npy(f / "valid.npy")            # (n_frames,) uint8
        self.wrist = load_npy(f / "wrist.npy")            # (n_frames, 2, 7) float16, packed
        self.sample_episode = load_npy(s / "episode.npy")  # (n_samples,) int32
        self.sample_start = load_npy(s / "start.npy")      # (n_samples,) int64
        self.sample_valid = load_npy(s / "valid.npy")      # (n_samples,) uint8
        self.embeddings = load_npy(self.path / "embeddings.npy", mmap=False)
        self.episodes = pq.read_table(self.path / "episodes.parquet")
        self.errors = pq.read_table(self.path / "errors.parquet")
        self.instructions = pq.read_table(self.path / "instructions.parquet")
        self.robot = optional("frames/robot.npy")
        self.mask = optional("frames/mask.npy")
        self.robot_state = optional("frames/robot_state.npy")
        self._motion: np.ndarray | None = optional("samples/motion.npy")
        self.sealed = SEAL in manifest

    @classmethod
    def open(cls, path: str | Path, verify: bool | None = None) -> Store:
        """Open a store. ``verify`` True checks every file's sha256, False only sizes; None
        (default) checks checksums for stores up to :attr:`VERIFY_ON_OPEN_BYTES`. Always: the
        manifest against its self-checksum, every listed file's size, and the manifest's counts
        against the arrays. Only listed files are read; others are logged by name.

        Raises :class:`StoreError` (one line naming the file) for a missing, truncated,
        tampered or foreign store."""
        path = Path(path)
        mpath = path / "manifest.json"
        if not path.is_dir():
            raise StoreError(f"{path}: no such store directory")
        if not mpath.exists():
            raise StoreError(f"{path}: not a simdex store (no manifest.json; unfinished build?)")
        try:
            manifest = read_json(mpath)
        except (OSError, ValueError) as e:
            raise StoreError(f"{mpath}: unreadable manifest ({type(e).__name__}: {e})") from None
        if not isinstance(manifest, dict):
            raise StoreError(f"{mpath}: not a simdex manifest (a JSON {type(manifest).__name__})")
        if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
            raise StoreError(f"{path}: format {manifest.get('format')!r} version "
                             f"{manifest.get('version')!r}, expected {FORMAT!r} {VERSION}")
        check_seal(mpath, manifest, remedy="rebuild the store")
        if cls.kind is not None and manifest.get("kind") != cls.kind:
            raise StoreError(f"{path}: a {manifest.get('kind')} store, expected a {cls.kind} "
                             "store")
        check_listed(path, mpath, manifest.get("files"), verify, cls.VERIFY_ON_OPEN_BYTES,
                     remedy="rebuild the store")
        need = cls.REQUIRED + (cls.ROBOT_FILES if manifest.get("kind") == "robot" else ())
        missing = [f for f in need if f not in manifest["files"]]
        if missing:
            raise StoreError(f"{mpath}: does not list {missing[0]} (incomplete or edited "
                             "manifest; rebuild the store)")
        try:
            store = cls(path, manifest)
        except (OSError, ValueError, KeyError) as e:
            raise StoreError(f"{path}: unreadable store ({type(e).__name__}: {e})") from None
        store.check_counts()
        extra = store.unknown_files()
        if extra:
            log.warning("%s: %d file(s) the manifest does not list, not read: %s", path,
                        len(extra), ", ".join(extra[:5]) + (" …" if len(extra) > 5 else ""))
        return store

    def unknown_files(self) -> list[str]:
        """Files in the store directory that its manifest does not list (never read)."""
        return unknown_files(self.path, self.manifest.get("files", {}), self.KNOWN)

    def check_counts(self) -> None:
        """The manifest's counts and the episode table against the arrays' shapes:
        :class:`StoreError` naming the count and the file on any disagreement."""
        m, mpath = self.manifest, self.path / "manifest.json"
        e = self.episodes
        n_frames, n_samples = len(self.action), len(self.sample_episode)

        def bad(what: str) -> StoreError:
            return StoreError(f"{mpath}: {what} (edited or damaged; rebuild the store)")

        for name, got, where in (
                ("n_episodes", e.num_rows, "episodes.parquet"),
                ("n_frames", n_frames, "frames/action.npy"),
                ("n_samples", n_samples, "samples/episode.npy"),
                ("n_errors", self.errors.num_rows, "errors.parquet"),
                ("n_instructions", self.instructions.num_rows, "instructions.parquet")):
            if name in m and m[name] != got:
                raise bad(f"{name} says {m[name]!r}, {where} holds {got:,}")
        frame_arrays = {"frames/valid.npy": self.valid, "frames/wrist.npy": self.wrist,
                        "frames/robot.npy": self.robot, "frames/mask.npy": self.mask,
                        "frames/robot_state.npy": self.robot_state}
        sample_arrays = {"samples/start.npy": self.sample_start,
                         "samples/valid.npy": self.sample_valid, "samples/motion.npy": self._motion}
        for arrays, n, ref in ((frame_arrays, n_frames, "frames/action.npy"),
                               (sample_arrays, n_samples, "samples/episode.npy")):
            for rel, a in arrays.items():
                if a is not None and len(a) != n:
                    raise bad(f"{rel} has {len(a):,} rows, {ref} has {n:,}")
        if len(self.embeddings) != self.instructions.num_rows:
            raise bad(f"embeddings.npy has {len(self.embeddings):,} rows for "
                      f"{self.instructions.num_rows:,} instructions")
        if e.num_rows and "n_frames" in e.column_names and "n_samples" in e.column_names:
            ef, es = (int(np.asarray(e.column(c).to_numpy()).sum()) for c in ("n_frames",
                                                                              "n_samples"))
            if (ef, es) != (n_frames, n_samples):
                raise bad(f"episodes.parquet sums to {ef:,} frames and {es:,} samples, the "
                          f"arrays hold {n_frames:,} and {n_samples:,}")
            short = int((np.asarray(e.column("n_frames").to_numpy()) < WINDOW).sum())
            if m.get("n_short_episodes", short) != short:
                raise bad(f"n_short_episodes says {m['n_short_episodes']!r}, episodes.parquet "
                          f"has {short:,}")

    def verify(self) -> None:
        """Check every file against the sha256 written at assembly (:class:`StoreError` if not)."""
        check_files(self.path, self.manifest["files"], checksums=True)

    # -- sizes ----------------------------------------------------------------------------
    # counts come from the data (the manifest's are checked against them on open)
    @property
    def n_episodes(self) -> int:
        return self.episodes.num_rows

    @property
    def n_frames(self) -> int:
        return len(self.action)

    @property
    def n_samples(self) -> int:
        return len(self.sample_episode)

    @property
    def motion(self) -> np.ndarray:
        """``(n_samples, 3)`` float32 motion energy of each window (:func:`window_motion`):
        ``samples/motion.npy``, or computed once for a store written before it existed."""
        if self._motion is None:
            self._motion = window_motion(self.action, self.sample_start, self.sample_valid)
        return self._motion

    def column(self, name: str) -> np.ndarray:
        """A column of ``episodes.parquet`` as a numpy array."""
        return self.episodes.column(name).to_numpy(zero_copy_only=False)

    def sample_instruction(self, samples: np.ndarray) -> np.ndarray:
        """Instruction id ``(k,)`` of each sample id in ``samples`` ``(k,)``."""
        return self.column("instruction_id")[self.sample_episode[samples]]

    def sample_frame(self, samples: np.ndarray) -> np.ndarray:
        """Start frame within its episode ``(k,)`` of each sample."""
        ep = self.sample_episode[samples]
        return self.sample_start[samples] - self.column("first_frame")[ep]

    def sample_id(self, episode: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Sample id of (episode id, start frame within the episode); the inverse of the above."""
        return self.column("first_sample")[episode] + np.asarray(frame, dtype=np.int64)

    # -- gathers --------------------------------------------------------------------------
    def windows(self, samples: np.ndarray, length: int = WINDOW, dtype=np.float32,
                block: int = 65536) -> np.ndarray:
        """Shared action of whole windows.

        Parameters
        ----------
        samples : int array of shape (k,)
        length : frames per window (31 for a whole window, 30 for an action chunk)
        dtype : output dtype; ``np.float16`` returns the stored values without conversion

        Returns
        -------
        array of shape (k, length, 42)
        """
        samples = np.asarray(samples, dtype=np.int64)
        a = self.action
        # every window is a contiguous block of rows: index a strided view of all windows,
        # so each gather is one block copy instead of length x 42 scattered reads
        view = np.lib.stride_tricks.as_strided(
            a, shape=(max(a.shape[0] - length + 1, 0), length, SHARED_DIM),
            strides=(a.strides[0], a.strides[0], a.strides[1]), writeable=False)
        out = np.empty((len(samples), length, SHARED_DIM), dtype=dtype)
        for i in range(0, len(samples), block):
            out[i:i + block] = view[self.sample_start[samples[i:i + block]]]
        return out

    def wrist_pose(self, frames: np.ndarray) -> np.ndarray:
        """Canonical wrist poses ``[R | o]`` ``(..., 2, 3, 4)`` float32 of frames ``(...)``."""
        return unpack_wrist(self.wrist[frames])

    def shared_mask(self, frames: np.ndarray) -> np.ndarray:
        """The 42-D validity mask ``(..., 42)`` of frames ``(...)`` from the per-hand bits."""
        if self.mask is not None:
            return np.asarray(self.mask[frames][..., :SHARED_DIM])
        v = np.asarray(self.valid[frames])
        m = np.zeros(v.shape + (SHARED_DIM,), dtype=bool)
        for h, bit in enumerate((LEFT, RIGHT)):
            ok = (v & bit) > 0
            m[..., delta_slice(h)] = ok[..., None]
            m[..., tips_slice(h)] = ok[..., None]
        return m

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}: {self.n_episodes} episodes, "
                f"{self.n_frames} frames, {self.n_samples} samples)")


def store_checksum(store: Store) -> str:
    """sha256 of a store's manifest and episode table: its identity in ``run.json`` and in the
    persisted indexes' keys."""
    import hashlib

    from simdex.io import sha256_file

    h = hashlib.sha256()
    for f in ("manifest.json", "episodes.parquet"):
        h.update(sha256_file(store.path / f).encode())
    return h.hexdigest()
