"""Write LeRobot **v3.0** datasets with pyarrow (no ``lerobot`` / ``datasets`` install needed).

The layout and metadata follow LeRobot's own writer (``lerobot/datasets/utils.py``,
``dataset_metadata.py``, ``dataset_writer.py``, ``compute_stats.py``, codebase version v3.0)::

    meta/info.json                               codebase_version, robot_type, totals, fps,
                                                 chunks_size, file size limits, splits,
                                                 data_path / video_path templates, features
    meta/tasks.parquet                           task_index, with the task strings as the
                                                 (pandas) index "task"
    meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks,
                                                 length, data/chunk_index, data/file_index,
                                                 dataset_from_index, dataset_to_index,
                                                 videos/{key}/{chunk_index,file_index,
                                                 from_timestamp,to_timestamp},
                                                 meta/episodes/{chunk_index,file_index},
                                                 stats/{feature}/{min,max,mean,std,count,q..}
    meta/stats.json                              the same statistics over the whole dataset
    data/chunk-000/file-000.parquet              every frame: the features, then timestamp,
                                                 frame_index, episode_index, index, task_index
    videos/{key}/chunk-000/file-000.mp4          optional: every episode's frames, concatenated

Everything goes in one chunk and one file per kind (LeRobot splits files at 100 MB of data /
500 MB of video; a reader must accept any split, and simdex's reader does). The dataset is
written into a temporary folder beside ``root`` and moved into place last, so a killed job never
leaves a half-written dataset under the final name.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from simdex.errors import SimdexError
from simdex.io import atomic_write_bytes, atomic_write_json, atomic_write_parquet

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_DTYPES = {"float32", "float64", "int64", "int32", "int16", "int8", "uint8", "bool"}


def feature_stats(x: np.ndarray, valid: np.ndarray | None = None) -> dict[str, list]:
    """LeRobot statistics of one numeric feature.

    Parameters
    ----------
    x : array of shape (n_frames,) or (n_frames, dim)
    valid : bool array of the same shape, optional: only those entries count; a dim with none
        gets min = max = mean = quantiles = 0 and std = 1 (normalising leaves it as is)

    Returns
    -------
    dict with ``min``, ``max``, ``mean``, ``std`` (lists of length dim, or 1 for scalars),
    ``count`` ([n_frames]) and the quantiles ``q01``, ``q10``, ``q50``, ``q90``, ``q99``.
    """
    a = np.asarray(x, dtype=np.float64)
    a = a.reshape(len(a), -1)
    if valid is None:
        out = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0)}
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = np.quantile(a, q, axis=0)
    else:
        v = np.asarray(valid, bool).reshape(a.shape)
        keys = ["min", "max", "mean", "std"] + [f"q{round(q * 100):02d}" for q in QUANTILES]
        out = {k: np.zeros(a.shape[1]) for k in keys}
        out["std"][:] = 1.0
        for d in range(a.shape[1]):
            col = a[v[:, d], d]
            if len(col):
                out["min"][d], out["max"][d] = col.min(), col.max()
                out["mean"][d], out["std"][d] = col.mean(), col.std()
                for q in QUANTILES:
                    out[f"q{round(q * 100):02d}"][d] = np.quantile(col, q)
    stats = {k: v.tolist() for k, v in out.items()}
    stats["count"] = [int(len(a))]
    return stats


def _video_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel statistics of (n, H, W, 3) uint8 frames in [0, 1], shaped (3, 1, 1)."""
    step = max(1, len(frames) // 100)  # LeRobot samples frames too
    x = frames[::step].astype(np.float64) / 255.0
    out = {"min": x.min((0, 1, 2)), "max": x.max((0, 1, 2)), "mean": x.mean((0, 1, 2)),
           "std": x.std((0, 1, 2))}
    px = x.reshape(-1, 3)
    px = px[:: max(1, len(px) // 10_000)]  # quantiles of ~10k pixels: exact ones cost seconds
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(px, q, axis=0)
    stats = {k: v.reshape(3, 1, 1).tolist() for k, v in out.items()}
    stats["count"] = [int(len(frames))]
    return stats


def _check(episodes: Sequence[Mapping[str, np.ndarray]], features: Mapping[str, dict],
           tasks: Sequence[str], videos: Mapping[str, Sequence[Any]] | None) -> list[int]:
    """Validate the inputs; returns the episode lengths."""
    if not episodes:
        raise SimdexError("write_lerobot_v30: no episodes to write")
    if len(tasks) != len(episodes):
        raise SimdexError(f"write_lerobot_v30: {len(tasks)} tasks for {len(episodes)} episodes")
    for name, ft in features.items():
        if "/" in name:
            raise SimdexError(f"feature {name!r}: names may not contain '/' (LeRobot rule)")
        if name in DEFAULT_FEATURES:
            raise SimdexError(f"feature {name!r} is written by the writer itself")
        if ft.get("dtype") != "video" and ft.get("dtype") not in _DTYPES:
            raise SimdexError(f"feature {name!r}: dtype {ft.get('dtype')!r} is not supported")
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    if sorted(video_keys) != sorted((videos or {}).keys()):
        raise SimdexError(f"video features {video_keys} and videos {sorted(videos or {})} differ")
    lengths = []
    for e, ep in enumerate(episodes):
        cols = [k for k in features if features[k]["dtype"] != "video"]
        missing = [k for k in cols if k not in ep]
        if missing:
            raise SimdexError(f"episode {e}: missing feature(s) {missing}")
        n = {len(ep[k]) for k in cols}
        if len(n) != 1:
            raise SimdexError(f"episode {e}: features have different lengths {sorted(n)}")
        n_e = n.pop()
        for k in cols:
            shape = tuple(features[k]["shape"])
            got = tuple(np.shape(ep[k])[1:]) or (1,)
            if got != shape:
                raise SimdexError(f"episode {e}, feature {k!r}: shape {got}, expected {shape}")
            if not np.isfinite(np.asarray(ep[k], dtype=np.float64)).all():
                raise SimdexError(f"episode {e}, feature {k!r}: NaN or inf values")
        lengths.append(n_e)
    return lengths


def _column(values: np.ndarray, ft: dict) -> pa.Array:
    """An arrow column: scalars for shape (1,), fixed-size lists for (k,)."""
    dtype = np.dtype(ft["dtype"])
    arr = np.asarray(values).astype(dtype)
    shape = tuple(ft["shape"])
    if shape == (1,):
        return pa.array(arr.reshape(-1))
    if len(shape) != 1:
        raise SimdexError(f"feature shape {shape}: only 1-D numeric features are supported")
    flat = pa.array(arr.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, shape[0])


def _tasks_table(task_list: list[str]) -> pa.Table:
    """``meta/tasks.parquet`` as pandas writes a frame indexed by "task" (what LeRobot reads)."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(task_list)), pa.int64()),
                      "task": pa.array(task_list, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


# ---------------------------------------------------------------------------------------------
# Videos.


def _frames_of(item: Any, where: str):
    """Yield RGB uint8 frames (H, W, 3) of an array (n, H, W, 3) or an mp4 file."""
    if isinstance(item, np.ndarray):
        if item.ndim != 4 or item.shape[-1] != 3 or item.dtype != np.uint8:
            raise SimdexError(f"{where}: frames must be uint8 (n, H, W, 3), got {item.dtype} "
                              f"{item.shape}")
        yield from item
        return
    from simdex.errors import InputError
    from simdex.video import _Video

    try:
        v = _Video(item)
    except InputError as e:
        raise SimdexError(f"{where}: cannot open video {item} ({e.reason})") from None
    try:
        for _, rgb in v.frames(0):
            yield rgb
    finally:
        v.close()


def _write_video(path: Path, items: Sequence[Any], lengths: list[int], fps: int, key: str,
                 progress=None) -> tuple[dict, list[dict]]:
    """Encode every episode's frames into one mp4; returns (video info, per-episode stats)."""
    import cv2

    writer, size, stats = None, None, []
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        for e, (item, n) in enumerate(zip(items, lengths, strict=True)):
            count, sample = 0, []
            step = max(1, n // 100)
            for frame in _frames_of(item, f"videos[{key!r}][{e}]"):
                if writer is None:
                    size = (frame.shape[1], frame.shape[0])
                    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
                    if not writer.isOpened():
                        raise SimdexError(f"{path}: cannot open an mp4v video writer")
                if (frame.shape[1], frame.shape[0]) != size:
                    frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
                writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
                if count % step == 0:
                    s = max(1, max(size) // 150)
                    sample.append(frame[::s, ::s])
                count += 1
            if count != n:
                raise SimdexError(f"videos[{key!r}][{e}]: {count} frames, the episode has {n}")
            stats.append(_video_stats(np.stack(sample)))
            if progress:
                progress(e + 1, len(lengths))
    finally:
        if writer is not None:
            writer.release()
    w, h = size
    info = {"video.height": h, "video.width": w, "video.codec": "mpeg4",
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
            "video.channels": 3, "has_audio": False}
    return info, stats


# ---------------------------------------------------------------------------------------------
# The writer.


def _merge_stats(parts: list[dict]) -> dict:
    """Dataset statistics from per-episode ones weighted by their ``count`` (frames; for a video
    the sampled frames), as LeRobot's ``aggregate_stats`` does: exact min/max/mean/std of the
    counted values, weighted quantiles."""
    w = np.asarray([p["count"][0] for p in parts], dtype=np.float64)
    arr = {k: np.asarray([p[k] for p in parts], dtype=np.float64) for k in parts[0]}
    wb = w.reshape((-1,) + (1,) * (arr["mean"].ndim - 1))
    mean = (arr["mean"] * wb).sum(0) / w.sum()
    var = ((arr["std"] ** 2 + (arr["mean"] - mean) ** 2) * wb).sum(0) / w.sum()
    out = {"min": arr["min"].min(0), "max": arr["max"].max(0), "mean": mean, "std": np.sqrt(var)}
    for k in arr:
        if k.startswith("q"):
            out[k] = (arr[k] * wb).sum(0) / w.sum()  # LeRobot aggregates quantiles this way too
    res = {k: v.tolist() for k, v in out.items()}
    res["count"] = [int(w.sum())]
    return res


def _fill_masked(ep_stats: list[dict], frames: list[dict], masks: Mapping[str, str],
                 stats: dict, seen: list[bool] | None, video_keys: list[str]) -> None:
    """Episode statistics that LeRobot's merging turns back into the valid-only ones.

    LeRobot recomputes ``stats.json`` after ``split``, ``merge`` and ``delete_episodes`` by
    weighting each episode's mean and variance by its frame ``count`` (which must be one number
    per feature). So an episode's statistics of a masked feature count its masked entries as
    draws from the dataset's valid-only distribution (mean ``M``, variance ``V``): with ``v``
    valid of ``n`` entries, mean ``(v·m + (n−v)·M) / n`` and the matching pooled variance.
    Merging every episode then gives back exactly ``M`` and ``V``; a subset gets its own valid
    entries' statistics pulled toward the dataset's by its masked share, never toward the
    placeholder zeros. min / max are the valid entries' (the dataset's where none is valid);
    quantiles mix like means. A placeholder video episode (``seen`` False) takes the dataset's
    video statistics. Modifies ``ep_stats`` in place (counts unchanged).
    """
    for k, mk in masks.items():
        if k not in stats or mk not in frames[0] or k in video_keys:
            continue
        ds = {q: np.asarray(v, np.float64) for q, v in stats[k].items() if q != "count"}
        for fr, es in zip(frames, ep_stats, strict=True):
            n = len(fr[k])
            valid = np.asarray(fr[mk], bool).reshape(n, -1).sum(0).astype(np.float64)  # (dim,)
            if valid.min() == n:
                continue
            e = {q: np.asarray(v, np.float64) for q, v in es[k].items() if q != "count"}
            u = n - valid
            mean = (valid * e["mean"] + u * ds["mean"]) / n
            var = (valid * (e["std"] ** 2 + (e["mean"] - mean) ** 2)
                   + u * (ds["std"] ** 2 + (ds["mean"] - mean) ** 2)) / n
            none = valid == 0
            out = {"mean": mean, "std": np.sqrt(var),
                   "min": np.where(none, ds["min"], e["min"]),
                   "max": np.where(none, ds["max"], e["max"])}
            for q in e:
                if q.startswith("q"):
                    out[q] = (valid * e[q] + u * ds[q]) / n
            es[k].update({q: v.tolist() for q, v in out.items()})
    for key in video_keys if seen is not None else ():
        for ok, es in zip(seen, ep_stats, strict=True):
            if not ok and key in es:
                es[key].update({q: v for q, v in stats[key].items() if q != "count"})


def _frame_columns(ep: Mapping[str, np.ndarray], features: Mapping[str, dict], e: int, n: int,
                   start: int, task_index: int, fps: int) -> dict[str, np.ndarray]:
    cols = {k: np.asarray(ep[k]) for k, f in features.items() if f["dtype"] != "video"}
    frame = np.arange(n, dtype=np.int64)
    cols["timestamp"] = (frame / fps).astype(np.float32)
    cols["frame_index"] = frame
    cols["episode_index"] = np.full(n, e, dtype=np.int64)
    cols["index"] = start + frame
    cols["task_index"] = np.full(n, task_index, dtype=np.int64)
    return cols


def write_lerobot_v30(root: str | Path, episodes: Sequence[Mapping[str, np.ndarray]],
                      features: Mapping[str, dict], fps: int, tasks: Sequence[str],
                      videos: Mapping[str, Sequence[Any]] | None = None,
                      robot_type: str | None = None,
                      extra_files: Mapping[str, bytes] | None = None,
                      overwrite: bool = False, progress=None,
                      masks: Mapping[str, str] | None = None) -> dict:
    """Write a LeRobot v3.0 dataset.

    Parameters
    ----------
    root : the dataset folder to create
    episodes : per episode, feature name -> array of shape (n_frames,) or (n_frames, dim), for
        every non-video feature in ``features`` (``timestamp``, ``frame_index``,
        ``episode_index``, ``index`` and ``task_index`` are written by the writer)
    features : feature name -> ``{"dtype": "float32" | ... | "video", "shape": [dim] or
        [H, W, 3], "names": [...] or None}`` in LeRobot's ``info.json`` form (a video's shape is
        taken from its frames)
    fps : frames per second
    tasks : the task string (instruction) of each episode
    videos : video feature -> per episode an RGB uint8 array (n_frames, H, W, 3) or an mp4 path
    robot_type : ``info.json`` robot_type
    extra_files : relative path -> bytes, written inside the dataset (e.g. an embodiment file)
    overwrite : replace an existing dataset at ``root``
    progress : called as ``progress(episodes_done, episodes)`` while the video is encoded
    masks : feature -> the bool feature saying where it is valid; statistics count only valid
        entries (a numeric feature per dim; ``"video"``: every video key, per episode by the
        mask's first frame)

    Returns
    -------
    dict : the ``info.json`` written

    Raises
    ------
    SimdexError
        On inconsistent inputs (missing features, shape mismatches, NaN values, counts) or when
        ``root`` exists and ``overwrite`` is False.
    """
    root = Path(root)
    if root.exists() and not overwrite:
        raise SimdexError(f"{root}: already exists (pass overwrite to replace it)")
    lengths = _check(episodes, features, tasks, videos)
    tmp = root.with_name(f".{root.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        info = _write_all(tmp, episodes, dict(features), fps, list(tasks), lengths,
                          dict(videos or {}), robot_type, progress, dict(masks or {}))
        for rel, data in (extra_files or {}).items():
            atomic_write_bytes(tmp / rel, data)
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote LeRobot v3.0 dataset %s: %d episodes, %d frames", root, len(lengths),
             sum(lengths))
    return info


def _write_all(out: Path, episodes, features: dict, fps: int, tasks: list[str],
               lengths: list[int], videos: dict, robot_type: str | None, progress=None,
               masks: dict | None = None) -> dict:
    task_list = list(dict.fromkeys(tasks))  # first-seen order, like LeRobot
    task_id = {t: i for i, t in enumerate(task_list)}
    all_ft = {**features, **DEFAULT_FEATURES}
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    frames = [_frame_columns(ep, features, e, n, int(s), task_id[tasks[e]], fps)
              for e, (ep, n, s) in enumerate(zip(episodes, lengths, starts, strict=True))]
    numeric = [k for k, f in all_ft.items() if f["dtype"] != "video"]
    data = {k: pa.concat_arrays([_column(fr[k], all_ft[k]) for fr in frames]) for k in numeric}
    atomic_write_parquet(out / DATA_PATH.format(chunk_index=0, file_index=0), pa.table(data))

    masks = masks or {}
    ep_stats = [{k: feature_stats(fr[k], fr[masks[k]] if k in masks else None) for k in numeric}
                for fr in frames]
    rows: dict[str, list] = {
        "episode_index": list(range(len(lengths))), "tasks": [[t] for t in tasks],
        "length": lengths, "data/chunk_index": [0] * len(lengths),
        "data/file_index": [0] * len(lengths), "dataset_from_index": starts.tolist(),
        "dataset_to_index": (starts + np.asarray(lengths)).tolist()}
    for key in [k for k, f in features.items() if f["dtype"] == "video"]:
        path = out / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        vinfo, vstats = _write_video(path, videos[key], lengths, fps, key, progress)
        h, w = vinfo["video.height"], vinfo["video.width"]
        all_ft[key] = {**features[key], "shape": [h, w, 3],
                       "names": features[key].get("names") or ["height", "width", "channels"],
                       "info": vinfo}
        t0 = (starts / fps).tolist()
        rows[f"videos/{key}/chunk_index"] = [0] * len(lengths)
        rows[f"videos/{key}/file_index"] = [0] * len(lengths)
        rows[f"videos/{key}/from_timestamp"] = t0
        rows[f"videos/{key}/to_timestamp"] = [a + n / fps for a, n in zip(t0, lengths,
                                                                          strict=True)]
        for s, vs in zip(ep_stats, vstats, strict=True):
            s[key] = vs
    # valid-only dataset statistics: masked numeric features straight from the valid entries
    # (per-episode merging would weight a dim by rows where it is masked); the rest merged
    stats = {k: feature_stats(np.concatenate([fr[k] for fr in frames]),
                              np.concatenate([fr[masks[k]] for fr in frames]))
             if k in masks and k in data else _merge_stats([s[k] for s in ep_stats])
             for k in ep_stats[0]}
    video_mask = masks.get("video")
    seen = None
    if video_mask and video_mask in frames[0]:
        seen = [bool(np.asarray(fr[video_mask]).reshape(-1)[0]) for fr in frames]
        for key in [k for k, f in features.items() if f["dtype"] == "video"]:
            keep = [i for i, ok in enumerate(seen) if ok]
            if keep:
                stats[key] = _merge_stats([ep_stats[i][key] for i in keep])
    _fill_masked(ep_stats, frames, masks, stats, seen,
                 [k for k, f in features.items() if f["dtype"] == "video"])
    rows["meta/episodes/chunk_index"] = [0] * len(lengths)
    rows["meta/episodes/file_index"] = [0] * len(lengths)
    for k in ep_stats[0]:
        for stat in ep_stats[0][k]:
            rows[f"stats/{k}/{stat}"] = [s[k][stat] for s in ep_stats]
    atomic_write_parquet(out / EPISODES_PATH.format(chunk_index=0, file_index=0), pa.table(rows))
    atomic_write_parquet(out / "meta" / "tasks.parquet", _tasks_table(task_list))
    atomic_write_json(out / "meta" / "stats.json", stats)
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": len(lengths), "total_frames": int(sum(lengths)),
        "total_tasks": len(task_list), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps, "splits": {"train": f"0:{len(lengths)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": {k: {**f, "shape": list(f["shape"])} for k, f in all_ft.items()},
    }
    atomic_write_json(out / "meta" / "info.json", info)
    return info
