"""LeRobot datasets on local disk (v2.1 and v3.0), read with pyarrow from the published layout.

The layout follows LeRobot's own reader (``lerobot/datasets/utils.py``,
``lerobot_dataset.py``):

v2.1 (``codebase_version`` "v2.0" / "v2.1")::

    meta/info.json         fps, features, chunks_size, data_path, video_path templates
    meta/episodes.jsonl    {"episode_index", "tasks": [str, ...], "length"} per line
    meta/tasks.jsonl       {"task_index", "task"} per line
    data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet
    videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4

    with ``episode_chunk = episode_index // chunks_size``.

v3.0::

    meta/info.json
    meta/tasks.parquet                            task strings (index "task") and task_index
    meta/episodes/chunk-XXX/file-YYY.parquet      one row per episode: episode_index, tasks,
                                                  length, data/chunk_index, data/file_index,
                                                  dataset_from_index, dataset_to_index,
                                                  videos/{key}/chunk_index, …/file_index,
                                                  …/from_timestamp, …/to_timestamp
    data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet      many episodes per file
    videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4

The task string of each episode is its instruction. A missing video file means "no video for that
episode", never a broken dataset; a missing data file makes that episode's table an
:class:`~simdex.errors.InputError` naming the dataset, the episode and the file.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from simdex.errors import InputError

log = logging.getLogger(__name__)

V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode as the dataset's metadata describes it.

    Attributes
    ----------
    index : int                 the dataset's ``episode_index``
    task : str                  the episode's (first) task string: its instruction
    length : int                frames, as the metadata says
    data_file : str             parquet file holding the episode, relative to the dataset root
    videos : dict               video key -> (relative path, from_timestamp s, to_timestamp s);
                                only the videos whose file exists
    """

    index: int
    task: str
    length: int
    data_file: str
    videos: dict[str, tuple[str, float, float]] = field(default_factory=dict)


TIMESTAMP_TOL = 0.25
"""A step between two frames' ``timestamp`` that differs from ``1 / fps`` by more than this
fraction of it contradicts ``fps`` (a dropped or repeated frame, another rate)."""


def _read_jsonl(path: Path) -> list[dict]:
    """The JSON objects of a JSON-lines file, each with its line number under ``"__line__"``."""
    with open(path) as f:
        rows = [(k, json.loads(line)) for k, line in enumerate(f, 1) if line.strip()]
    for k, r in rows:
        if not isinstance(r, dict):
            raise InputError(str(path), f"line {k}: expected a JSON object, found a "
                                        f"{type(r).__name__}")
    return [{**r, "__line__": k} for k, r in rows]


def _unique_episodes(rows: list[dict], where: str, unit: str, notes: list) -> list[dict]:
    """``rows`` without repeated ``episode_index`` values. An exact repeat (a line pasted twice)
    is dropped and noted in ``notes`` as (where, reason); a repeat that differs is an error."""
    first: dict[int, dict] = {}
    repeats: dict[int, list[int]] = {}
    for r in rows:
        i = int(r["episode_index"])
        if i not in first:
            first[i] = r
            continue
        a, b = ({k: v for k, v in x.items() if k != "__line__"} for x in (first[i], r))
        # as JSON text: NaN statistics (v3.0 rows) compare equal to themselves
        if json.dumps(a, sort_keys=True, default=str) != json.dumps(b, sort_keys=True,
                                                                    default=str):
            raise InputError(where, f"episode_index {i} is listed twice, differently "
                                    f"({unit}s {first[i]['__line__']} and {r['__line__']})")
        repeats.setdefault(i, [first[i]["__line__"]]).append(r["__line__"])
    for i, at in repeats.items():
        notes.append((where, f"episode_index {i} is listed {len(at)} times ({unit}s "
                             f"{', '.join(map(str, at))}); imported once"))
    if repeats:
        log.warning("%s: %d episodes listed more than once; each imported once", where,
                    len(repeats))
    return list(first.values())


class LeRobotDataset:
    """A LeRobot v2.1 or v3.0 dataset on local disk. Use :meth:`open`.

    Attributes
    ----------
    root : Path
    info : dict                 ``meta/info.json``
    version : str               ``codebase_version`` ("v2.1", "v3.0", ...)
    fps : float
    episodes : list of EpisodeInfo, in ``episode_index`` order
    notes : list of (path, reason)  metadata flagged but usable (an episode listed twice)
    """

    def __init__(self, root: Path, info: dict, episodes: list[EpisodeInfo],
                 notes: list[tuple[str, str]] | None = None):
        self.root = Path(root)
        self.info = info
        self.version = str(info.get("codebase_version", ""))
        self.fps = float(info.get("fps", 0))
        self.episodes = episodes
        self.notes = list(notes or [])

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def features(self) -> dict[str, dict]:
        return self.info.get("features", {})

    @property
    def video_keys(self) -> list[str]:
        """Video features in ``info.json`` order."""
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @classmethod
    def open(cls, root: str | Path) -> LeRobotDataset:
        """Read a dataset's metadata (not its frames).

        Raises
        ------
        InputError
            When ``meta/info.json`` or the episode/task metadata is missing or unreadable, or
            the version is not one of v2.0, v2.1, v3.0.
        """
        root = Path(root)
        info_path = root / "meta" / "info.json"
        if not info_path.exists():
            raise InputError(str(root), "not a LeRobot dataset: meta/info.json is missing")
        try:
            with open(info_path, encoding="utf-8") as f:
                info = json.load(f)
        except (OSError, ValueError) as e:
            raise InputError(str(info_path), f"unreadable: {e}") from None
        if not isinstance(info, dict):
            raise InputError(str(info_path), f"expected a JSON object, found a "
                                             f"{type(info).__name__}")
        version = str(info.get("codebase_version", ""))
        if "fps" not in info:
            raise InputError(str(info_path), "'fps' is missing (the frame rate, a number in "
                                             "(0, 10000])")
        fps = info.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) \
                or not 0 < fps <= 10000:
            raise InputError(str(info_path), f"fps = {fps!r}: expected a number in (0, 10000]")
        if not isinstance(info.get("features", {}), dict):
            raise InputError(str(info_path), "'features' is not a JSON object")
        chunks = info.get("chunks_size", 1000)
        if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
            raise InputError(str(info_path), f"chunks_size = {chunks!r}: expected a positive "
                                             "integer (episodes per chunk directory)")
        notes: list[tuple[str, str]] = []
        try:
            if version in ("v2.0", "v2.1"):
                episodes = _episodes_v21(root, info, notes)
            elif version.startswith("v3."):
                episodes = _episodes_v30(root, info, notes)
            else:
                raise InputError(str(info_path),
                                 f"codebase_version {version!r} is not supported (v2.1 or v3.0)")
        except InputError:
            raise
        except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError,
                pa.ArrowException) as e:
            raise InputError(str(root / "meta"), f"malformed episode metadata "
                                                 f"({type(e).__name__}: {e})") from None
        episodes.sort(key=lambda e: e.index)
        return cls(root, info, episodes, notes)

    def check_widths(self, table: pa.Table, names, where: str, file: str = "") -> None:
        """Raise :class:`InputError` when a column ``names`` reads holds another number of
        values per frame than its ``shape`` in ``meta/info.json`` declares."""
        for name in sorted(names):
            shape = self.features.get(name, {}).get("shape")
            if name not in table.column_names or not isinstance(shape, list) or not shape or \
                    not all(isinstance(x, int) and not isinstance(x, bool) for x in shape):
                continue
            width = _width(table.column(name))
            if width is not None and width != math.prod(shape):
                in_file = f"data file {file}: " if file else ""
                raise InputError(where, f"{in_file}field {name!r} has {width} values per "
                                        f"frame, meta/info.json declares shape {shape}")

    def timestamp_problem(self, table: pa.Table) -> str | None:
        """How an episode's ``timestamp`` column contradicts ``fps``, or None (also when there
        is no such column)."""
        if "timestamp" not in table.column_names or table.num_rows < 2:
            return None
        try:
            ts = feature_array(table, "timestamp")[:, 0]
        except InputError:
            return None
        step = 1.0 / self.fps
        steps = np.diff(ts)
        off = ~(np.abs(steps - step) <= TIMESTAMP_TOL * step)
        if not off.any():
            return None
        med = float(np.median(steps))
        rate = f", {1 / med:.3g} Hz" if med > 0 else ""
        return (f"timestamps contradict fps {self.fps:g} (meta/info.json): {int(off.sum())} of "
                f"{len(steps)} steps differ from 1/fps = {step:.4g} s by more than "
                f"{TIMESTAMP_TOL:.0%} (median step {med:.4g} s{rate})")

    def episode(self, index: int) -> EpisodeInfo:
        """The episode whose ``episode_index`` is ``index``."""
        for e in self.episodes:
            if e.index == index:
                return e
        raise InputError(str(self.root), f"episode {index}: not in the dataset's metadata")

    def episode_table(self, index: int) -> pa.Table:
        """The frames of one episode, sorted by ``frame_index``.

        Raises
        ------
        InputError
            When the data file is missing or unreadable, or holds a different number of frames
            than the metadata says.
        """
        ep = self.episode(index)
        where = f"{self.root}: episode {index}"
        path = self.root / ep.data_file
        if not path.exists():
            raise InputError(where, f"data file {ep.data_file} is missing")
        try:
            st = path.stat()
            table = _read_parquet(str(path), st.st_mtime_ns, st.st_size)
        except (OSError, pa.ArrowException) as e:
            raise InputError(where, f"data file {ep.data_file} is unreadable: {e}") from e
        if "episode_index" in table.column_names:
            table = table.filter(pc.equal(table.column("episode_index"), index))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        if table.num_rows != ep.length:
            raise InputError(where, f"data file {ep.data_file} holds {table.num_rows} frames, "
                                    f"meta says length {ep.length}")
        return table

    def video(self, index: int, key: str | None = None) -> tuple[str, float, float]:
        """(relative path, from s, to s) of an episode's video, or ("", 0, 0) when it has none."""
        ep = self.episode(index)
        keys = [key] if key else self.video_keys
        for k in keys:
            if k in ep.videos:
                return ep.videos[k]
        return "", 0.0, 0.0


@functools.lru_cache(maxsize=2)
def _read_parquet(path: str, mtime_ns: int, size: int) -> pa.Table:
    # v3.0 files hold many episodes: keep the last file read for the next episode (keyed by
    # mtime and size too, so a rewritten file is read again).
    return pq.read_table(path)


def _width(col: pa.ChunkedArray) -> int | None:
    """Values per row of a column: 1 for scalars, the list length for lists (None when the
    rows differ, which :func:`feature_array` reports)."""
    if pa.types.is_fixed_size_list(col.type):
        return col.type.list_size
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lens = pc.list_value_length(col.combine_chunks()).to_numpy(zero_copy_only=False)
        return int(lens[0]) if len(lens) and (lens == lens[0]).all() else None
    return 1


def _episodes_v21(root: Path, info: dict, notes: list) -> list[EpisodeInfo]:
    ep_path, task_path = root / "meta" / "episodes.jsonl", root / "meta" / "tasks.jsonl"
    for p in (ep_path, task_path):
        if not p.exists():
            raise InputError(str(root), f"v2.1 layout: {p.relative_to(root)} is missing")
    rows = _unique_episodes(_read_jsonl(ep_path), str(ep_path), "line", notes)
    tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(task_path)}
    chunks = int(info.get("chunks_size", 1000))
    data_t = info.get("data_path") or V21_DATA
    video_t = info.get("video_path") or V21_VIDEO
    vkeys = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    out = []
    for r in rows:
        i = int(r["episode_index"])
        ep_tasks = r.get("tasks") or [tasks.get(int(r.get("task_index", -1)), "")]
        fmt = dict(episode_chunk=i // chunks, episode_index=i)
        videos = {}
        for k in vkeys:
            rel = video_t.format(video_key=k, **fmt)
            if (root / rel).exists():
                videos[k] = (rel, 0.0, float(r["length"]) / float(info.get("fps", 30)))
        out.append(EpisodeInfo(i, str(ep_tasks[0]), int(r["length"]), data_t.format(**fmt),
                               videos))
    return out


def _tasks_v30(root: Path) -> dict[int, str]:
    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        raise InputError(str(root), "v3.0 layout: meta/tasks.parquet is missing")
    t = pq.read_table(path)
    # pandas writes the task strings as the index: a "task" column, or "__index_level_0__".
    names = [n for n in ("task", "__index_level_0__") if n in t.column_names]
    names += [n for n in t.column_names if pa.types.is_string(t.schema.field(n).type)]
    if not names or "task_index" not in t.column_names:
        raise InputError(str(path), "needs a task string column and a task_index column")
    return dict(zip(t.column("task_index").to_pylist(), t.column(names[0]).to_pylist(),
                    strict=True))


def _episodes_v30(root: Path, info: dict, notes: list) -> list[EpisodeInfo]:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise InputError(str(root), "v3.0 layout: no meta/episodes/chunk-*/file-*.parquet")
    tasks = _tasks_v30(root)
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    need = ("episode_index", "length", "data/chunk_index", "data/file_index")
    missing = [c for c in need if c not in table.column_names]
    if missing:
        raise InputError(str(files[0]), f"episode metadata lacks columns {missing}")
    data_t = info.get("data_path") or V30_DATA
    video_t = info.get("video_path") or V30_VIDEO
    vkeys = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    rows = [{**r, "__line__": k} for k, r in enumerate(table.to_pylist(), 1)]
    out = []
    for r in _unique_episodes(rows, str(root / "meta" / "episodes"), "row", notes):
        ep_tasks = r.get("tasks") or [tasks.get(r.get("task_index", -1), "")]
        videos = {}
        for k in vkeys:
            c = f"videos/{k}/"
            if r.get(c + "chunk_index") is None:
                continue
            rel = video_t.format(video_key=k, chunk_index=int(r[c + "chunk_index"]),
                                 file_index=int(r[c + "file_index"]))
            if (root / rel).exists():
                videos[k] = (rel, float(r.get(c + "from_timestamp") or 0.0),
                             float(r.get(c + "to_timestamp") or 0.0))
        data = data_t.format(chunk_index=int(r["data/chunk_index"]),
                             file_index=int(r["data/file_index"]))
        out.append(EpisodeInfo(int(r["episode_index"]), str(ep_tasks[0]), int(r["length"]),
                               data, videos))
    return out


def feature_array(table: pa.Table, name: str, where: str = "") -> np.ndarray:
    """A numeric feature column as a float64 array of shape (n_frames, dim).

    Scalar columns give dim 1; list and fixed-size-list columns give their length.

    Raises
    ------
    InputError
        When the column is missing or not numeric, or its rows differ in length.
    """
    if name not in table.column_names:
        raise InputError(where or "table", f"field {name!r}: no such column "
                                           f"(columns: {', '.join(table.column_names)})")
    col = table.column(name).combine_chunks()
    n = len(col)
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) \
            or pa.types.is_large_list(col.type):
        values = col.flatten()
        if n and len(values) % n:
            raise InputError(where, f"field {name!r}: rows of unequal length")
        dim = len(values) // n if n else 0
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
            lens = pc.list_value_length(col).to_numpy(zero_copy_only=False)
            if n and (lens != dim).any():
                raise InputError(where, f"field {name!r}: rows of unequal length")
        arr, shape = values, (n, dim)
    else:
        arr, shape = col, (n, 1)
    if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type)
            or pa.types.is_boolean(arr.type)):
        raise InputError(where, f"field {name!r}: type {col.type} is not numeric")
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(shape)
