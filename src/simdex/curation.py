"""Curation: human samples a researcher rejects from a mined run, and the run's refilled subset.

    >>> from simdex.curation import Rejection, curate                       # doctest: +SKIP
    >>> curate("out/run", [Rejection(episode=7, reason="the camera looks away")])

A rejection names a pool episode (every window of it), one window of an episode (the sample
starting at that frame), or a task (every episode of it). The rejections live beside the run in
``curation.json``::

    {"format": "simdex-curation", "version": 1,
     "rejections": [{"episode": 7, "frame": null, "task": null, "reason": "..."}, ...]}

Curating rewrites ``mined.parquet`` only: the rejected rows of each anchor's final-stage list
are dropped from ``candidates.parquet``'s rows (the file itself never changes) and the mined
subset is chosen again by :func:`simdex.cascade.run.select_mined`, the rule ``mine`` applied, so
an anchor that lost a sample takes its next candidate, as under the hub cap. ``run.json``
records ``curation.json`` (size and sha256, so ``simdex verify`` checks it), the new
``mined.parquet``, and a ``curation`` summary: rejections, mined samples rejected, samples
refilled, and the sha256 of the mined subset without curation. With no rejections the subset is
the one ``mine`` wrote, byte for byte. Readers of ``mined.parquet`` (``export``, ``train``,
``report``, ``view``) therefore read the curated subset; :func:`curation_note` says what was
rejected.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from simdex.errors import InputError, SimdexError, StoreError
from simdex.io import atomic_write_json, atomic_write_parquet, read_json, sha256_file

log = logging.getLogger(__name__)

FORMAT = "simdex-curation"
VERSION = 1
FILE = "curation.json"


@dataclass(frozen=True)
class Rejection:
    """One rejection: a pool ``episode`` (with ``frame``: only the window starting there), or
    every episode of a ``task``; ``reason`` is free text kept for the record."""

    episode: int | None = None
    frame: int | None = None
    task: str | None = None
    reason: str | None = None

    def __post_init__(self):
        if (self.episode is None) == (self.task is None):
            raise SimdexError("a rejection names an episode or a task (one of them)")
        if self.frame is not None and self.episode is None:
            raise SimdexError("a rejected frame needs its episode")

    def key(self) -> tuple:
        """What is rejected, without the reason (two rejections of one place are one)."""
        return (self.episode, self.frame, self.task)

    def label(self) -> str:
        if self.task is not None:
            return f"task {self.task!r}"
        return f"episode {self.episode}" + ("" if self.frame is None else f" frame {self.frame}")

    @classmethod
    def parse(cls, spec: str, reason: str | None = None) -> Rejection:
        """``EPISODE`` or ``EPISODE:FRAME`` (pool episode id, window start frame)."""
        m = re.fullmatch(r"\s*(\d+)\s*(?::\s*(\d+)\s*)?", spec)
        if not m:
            raise SimdexError(f"{spec!r}: expected EPISODE or EPISODE:FRAME (pool episode id, "
                              "window start frame), e.g. 7 or 7:120")
        return cls(episode=int(m[1]), frame=None if m[2] is None else int(m[2]), reason=reason)


@dataclass(frozen=True)
class Curation:
    """The rejections of a run (``curation.json``), in the order they were made."""

    rejections: tuple[Rejection, ...] = ()

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION,
                "rejections": [asdict(r) for r in self.rejections]}

    def added(self, new: Iterable[Rejection]) -> Curation:
        """These rejections and ``new`` (a place rejected again keeps its first entry, with
        the newer reason if one is given)."""
        out = {r.key(): r for r in self.rejections}
        for r in new:
            old = out.get(r.key())
            out[r.key()] = r if old is None or r.reason else old
        return Curation(tuple(out.values()))

    def removed(self, keys: Iterable[tuple]) -> Curation:
        keys = set(keys)
        return Curation(tuple(r for r in self.rejections if r.key() not in keys))


def _field_error(path: Path, field: str, problem: str) -> StoreError:
    return StoreError(f"{path}: {field} {problem} (fix or delete the file, then run "
                      "simdex curate again)")


def read_curation(path: str | Path) -> Curation:
    """Read and validate a ``curation.json`` (a run directory or the file); an empty curation
    if there is none. A file that is not one raises :class:`StoreError` naming the field."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE
    if not path.exists():
        return Curation()
    try:
        doc = read_json(path)
    except (OSError, ValueError) as e:
        raise StoreError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict):
        raise _field_error(path, "the document", "is not a JSON object")
    if doc.get("format") != FORMAT:
        raise _field_error(path, "'format'", f"is {doc.get('format')!r}, not {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise _field_error(path, "'version'", f"is {doc.get('version')!r}, not {VERSION}")
    items = doc.get("rejections")
    if not isinstance(items, list):
        raise _field_error(path, "'rejections'", "is not a list")
    out = []
    for i, item in enumerate(items):
        where = f"rejections[{i}]"
        if not isinstance(item, dict):
            raise _field_error(path, where, "is not an object")
        unknown = sorted(set(item) - {"episode", "frame", "task", "reason"})
        if unknown:
            raise _field_error(path, f"{where}.{unknown[0]}", "is not a field of a rejection")
        for name in ("episode", "frame"):
            v = item.get(name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise _field_error(path, f"{where}.{name}", f"is {v!r}, not an integer >= 0")
        for name in ("task", "reason"):
            v = item.get(name)
            if v is not None and not isinstance(v, str):
                raise _field_error(path, f"{where}.{name}", f"is {v!r}, not a string")
        if (item.get("episode") is None) == (item.get("task") is None):
            raise _field_error(path, where, "names neither an episode nor a task, or both")
        if item.get("frame") is not None and item.get("episode") is None:
            raise _field_error(path, f"{where}.frame", "is set without an episode")
        out.append(Rejection(item.get("episode"), item.get("frame"), item.get("task"),
                             item.get("reason")))
    return Curation(tuple(out))


def read_reject_file(path: str | Path) -> list[Rejection]:
    """Rejections from a text file: one ``EPISODE[:FRAME] [reason …]`` per line; ``task: TEXT``
    for a task; ``#`` starts a comment, blank lines are skipped."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(str(path), f"unreadable ({type(e).__name__}: {e})") from None
    out = []
    for n, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if line.lower().startswith("task:"):
            task = line[5:].strip()
            if not task:
                raise InputError(f"{path}:{n}", "'task:' without a task")
            out.append(Rejection(task=task))
            continue
        spec, _, reason = line.partition(" ")
        try:
            out.append(Rejection.parse(spec, reason.strip() or None))
        except SimdexError as e:
            raise InputError(f"{path}:{n}", str(e)) from None
    return out


# ---------------------------------------------------------------------------------------------
# The curated subset.


@dataclass
class _Final:
    """The final-stage rows of a run's ``candidates.parquet``, as arrays ``(m,)``."""

    row: np.ndarray           # row index in candidates.parquet
    anchor: np.ndarray        # int64 key, in the robot store's (episode, frame) order
    episode: np.ndarray
    frame: np.ndarray
    sample: np.ndarray        # pool sample id
    task: np.ndarray          # object: the pool episode's task
    rank: np.ndarray


def _final_rows(run, pool) -> _Final:
    cand = run.candidates
    if cand is None:
        raise SimdexError(f"{run.path}: a random run has no candidates to refill from; only "
                          "mined runs (simdex mine) can be curated")
    stages = run.info.get("config", {}).get("stages") or ["rerank"]
    col = {c: cand.column(c).to_numpy(zero_copy_only=False)
           for c in ("anchor_episode", "anchor_frame", "episode", "start_frame", "stage",
                     "rank")}
    row = np.flatnonzero(col["stage"] == stages[-1])
    a_ep, a_fr = (col[c][row].astype(np.int64) for c in ("anchor_episode", "anchor_frame"))
    ep, fr = col["episode"][row].astype(np.int64), col["start_frame"][row].astype(np.int64)
    tasks = pool.column("task")
    return _Final(row=row, anchor=(a_ep << 32) | a_fr, episode=ep, frame=fr,
                  sample=pool.sample_id(ep, fr).astype(np.int64), task=tasks[ep],
                  rank=col["rank"][row].astype(np.int64))


def _rejected(final: _Final, curation: Curation) -> np.ndarray:
    """bool (m,): the row's sample is rejected."""
    out = np.zeros(len(final.row), bool)
    for r in curation.rejections:
        if r.task is not None:
            out |= final.task == r.task
        elif r.frame is None:
            out |= final.episode == r.episode
        else:
            out |= (final.episode == r.episode) & (final.frame == r.frame)
    return out


def check_in_run(final: _Final, rejections: Sequence[Rejection], run_path: Path) -> None:
    """Each rejection names something among the run's candidates, or one line says what the
    run holds."""
    eps = np.unique(final.episode)
    for r in rejections:
        if r.task is not None:
            if not (final.task == r.task).any():
                tasks = sorted(set(final.task.tolist()))
                raise SimdexError(f"task {r.task!r} is not in the run {run_path}: its "
                                  f"candidates come from {len(tasks)} tasks ("
                                  + ", ".join(map(repr, tasks[:5]))
                                  + (", …" if len(tasks) > 5 else "") + ")")
        elif not (final.episode == r.episode).any():
            raise SimdexError(f"episode {r.episode} is not in the run {run_path}: its "
                              f"candidates come from {len(eps)} pool episodes "
                              f"({_ranges(eps)})")
        elif r.frame is not None and not ((final.episode == r.episode)
                                          & (final.frame == r.frame)).any():
            frames = np.unique(final.frame[final.episode == r.episode])
            raise SimdexError(f"episode {r.episode} frame {r.frame} is not a candidate window "
                              f"of the run {run_path}: episode {r.episode} has {len(frames)} "
                              f"(start frames {_ranges(frames)})")


def _ranges(ids: np.ndarray, most: int = 6) -> str:
    """``0-3, 7, 9-12`` for sorted distinct ints."""
    ids = [int(i) for i in ids]
    parts, start = [], 0
    for i in range(1, len(ids) + 1):
        if i == len(ids) or ids[i] != ids[i - 1] + 1:
            a, b = ids[start], ids[i - 1]
            parts.append(f"{a}" if a == b else f"{a}-{b}")
            start = i
    return ", ".join(parts[:most]) + (", …" if len(parts) > most else "")


@dataclass
class Curated:
    """The mined subset of a run under a curation.

    Attributes
    ----------
    mined : pyarrow table in the ``mined.parquet`` schema
    flags : bool (n_candidates,): the candidates.parquet rows that made the subset (final stage)
    rejected_rows : bool (n_candidates,): final-stage rows whose sample is rejected
    hubness : :func:`simdex.cascade.hubs.hubness` of the subset (``run.json``'s
        ``hubness.after``)
    """

    mined: pa.Table
    flags: np.ndarray
    rejected_rows: np.ndarray
    hubness: dict


def curated_subset(run, pool, curation: Curation) -> Curated:
    """The run's mined subset with ``curation``'s samples left out and each anchor refilled from
    its next candidates (:func:`simdex.cascade.run.select_mined`, with the caps ``run.json``
    records)."""
    from simdex.cascade.run import mined_table, select_mined

    final = _final_rows(run, pool)
    rejected = _rejected(final, curation)
    keep = ~rejected
    info = run.info
    per_anchor = int(info["config"]["per_anchor"])
    cap = info.get("hubness", {}).get("cap")
    n_anchors = len(np.unique(final.anchor))
    if cap is None and rejected.any():
        cap = max(n_anchors, 1)  # no hub cap: refilling still takes the next candidates
    subset_cap = info.get("subset", {}).get("cap")
    chosen = np.zeros(len(final.row), bool)
    chosen[keep], _ = select_mined(final.anchor[keep], final.sample[keep], final.rank[keep],
                                   per_anchor, cap, subset_cap)
    stage = (info.get("config", {}).get("stages") or ["rerank"])[-1]
    wide = pa.table({"sample": pa.array(final.sample, pa.int64()),
                     f"{stage}_rank": pa.array(final.rank.astype(np.int32), pa.int32()),
                     "mined": pa.array(chosen, pa.bool_())})
    n = run.candidates.num_rows
    flags, rej = np.zeros(n, bool), np.zeros(n, bool)
    flags[final.row], rej[final.row] = chosen, rejected
    from simdex.cascade.hubs import hubness

    n_items = int(info.get("counts", {}).get("pool_indexed", pool.n_samples))
    return Curated(mined_table(wide, pool, None), flags, rej,
                   hubness(final.sample[chosen], n_items, n_anchors))


def _summary(curation: Curation, original: Curated, curated: Curated, sha: str,
             original_sha: str) -> dict:
    was = set(original.mined.column("sample").to_pylist())
    now = set(curated.mined.column("sample").to_pylist())
    return {"file": FILE, "sha256": sha, "rejections": len(curation.rejections),
            "rejected_samples": len(was - now), "new_samples": len(now - was),
            "rejected_places": int((original.flags & curated.rejected_rows).sum()),
            "refilled_places": int((curated.flags & ~original.flags).sum()),
            "mined": curated.mined.num_rows, "uncurated_mined": original.mined.num_rows,
            "uncurated_mined_sha256": original_sha}


def curate(run_dir: str | Path, reject: Sequence[Rejection] = (), *,
           unreject: Sequence[Rejection] = (), clear: bool = False) -> dict:
    """Add ``reject`` to the run's ``curation.json`` (and drop ``unreject``, or all with
    ``clear``), then write the curated ``mined.parquet`` and ``run.json``; returns the
    ``curation`` summary recorded in ``run.json`` (None-free; see the module docstring).

    Raises :class:`SimdexError` when a rejection names nothing among the run's candidates (the
    run is left as it was), :class:`StoreError` for a damaged run or ``curation.json``.
    """
    from simdex.outdir import Lock
    from simdex.pool import Pool

    run_dir = Path(run_dir)
    lock = Lock(run_dir)
    lock.acquire()
    try:
        current = Curation() if clear else read_curation(run_dir)  # its fields, first
        run = _open_run(run_dir)
        pool = Pool.open(run.pool_path)
        final = _final_rows(run, pool)
        check_in_run(final, reject, run_dir)
        new = current.removed(r.key() for r in unreject).added(reject)
        info = dict(run.info)
        original_sha = info.get("curation", {}).get("uncurated_mined_sha256") or \
            info["files"]["mined.parquet"]["sha256"]
        original = curated_subset(run, pool, Curation())
        cur = curated_subset(run, pool, new)
        # the counts run.json keeps of the subset describe the curated one
        info["counts"] = {**info["counts"], "mined": cur.mined.num_rows}
        if "subset" in info:
            info["subset"] = {**info["subset"], "kept": cur.mined.num_rows,
                              "pool_share": cur.mined.num_rows / max(pool.n_samples, 1)}
        if "hubness" in info:
            info["hubness"] = {**info["hubness"], "after": cur.hubness}
        _publish(run_dir, info, new, cur, original, original_sha)
        return info.get("curation") or {"rejections": 0, "mined": cur.mined.num_rows}
    finally:
        lock.release()


def _open_run(run_dir: Path):
    """The run, its tables checked against ``run.json``; ``curation.json`` is left out of the
    check, since a researcher may edit it by hand before applying it (its fields are checked
    by :func:`read_curation`)."""
    from simdex.cascade.run import Run
    from simdex.store import check_files, check_seal

    path = run_dir / "run.json"
    if not path.exists() or not (run_dir / "mined.parquet").exists():
        raise StoreError(f"{run_dir}: not a finished simdex run (no run.json / mined.parquet)")
    try:
        info = read_json(path)
    except (OSError, ValueError) as e:
        raise StoreError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(info, dict) or info.get("format") != "simdex-run" \
            or not isinstance(info.get("files"), dict):
        raise StoreError(f"{path}: not a simdex run description")
    check_seal(path, info, remedy="mine it again")
    files = {k: v for k, v in info["files"].items() if k != FILE}
    check_files(run_dir, files, checksums=True, remedy="mine it again")
    return Run(run_dir, info)


def _publish(run_dir: Path, info: dict, curation: Curation, curated: Curated,
             original: Curated, original_sha: str) -> None:
    """``curation.json``, ``mined.parquet`` and ``run.json`` in the order
    :func:`simdex.cascade.mine.publish_run` keeps: a reader sees the old run or the new one
    (``run.json``, sealed, last)."""
    from simdex.store import write_sealed

    work = run_dir / "_work"
    work.mkdir(exist_ok=True)
    atomic_write_parquet(work / "mined.parquet", curated.mined)
    files = dict(info["files"])
    files["mined.parquet"] = {"bytes": (work / "mined.parquet").stat().st_size,
                              "sha256": sha256_file(work / "mined.parquet")}
    cpath = run_dir / FILE
    if curation.rejections:
        atomic_write_json(work / FILE, curation.to_dict())
        sha = sha256_file(work / FILE)
        files[FILE] = {"bytes": (work / FILE).stat().st_size, "sha256": sha}
        info["curation"] = _summary(curation, original, curated, sha, original_sha)
    else:
        files.pop(FILE, None)
        info.pop("curation", None)
        if files["mined.parquet"]["sha256"] != original_sha:
            raise StoreError(f"{run_dir / 'mined.parquet'}: the subset chosen again without "
                             "rejections differs from the one mined (the run changed since; "
                             "mine it again)")
    (run_dir / "run.json").unlink(missing_ok=True)
    (work / "mined.parquet").replace(run_dir / "mined.parquet")
    if curation.rejections:
        (work / FILE).replace(cpath)
    else:
        cpath.unlink(missing_ok=True)
    info["files"] = files
    write_sealed(run_dir / "run.json", info)
    work.rmdir()


def curation_note(run_dir: str | Path) -> str | None:
    """One line on a run's curation for a verb to print (None for an uncurated run), after
    checking it: a ``curation.json`` that is not one, or that changed since it was applied,
    raises :class:`StoreError` naming the file (and the field); one the run does not record (it
    was mined again since) is named in the line as not applied."""
    run_dir = Path(run_dir)
    try:
        info = read_json(run_dir / "run.json")
    except (OSError, ValueError):
        return None  # not a run: the reader says so
    c = info.get("curation") if isinstance(info, dict) else None
    cpath = run_dir / FILE
    if not c:
        if cpath.exists():
            read_curation(cpath)
            return (f"{cpath}: not applied to this run (mined again since?); "
                    f"simdex curate {run_dir} applies it")
        return None
    if not cpath.exists():
        raise StoreError(f"{cpath}: missing, but run.json records a curation (restore it, or "
                         f"simdex curate {run_dir} --clear)")
    read_curation(cpath)
    if sha256_file(cpath) != c.get("sha256"):
        raise StoreError(f"{cpath}: changed since it was applied (simdex curate {run_dir} "
                         "applies it)")
    return (f"{run_dir}: curated: {c['rejected_samples']} of {c['uncurated_mined']} mined "
            f"samples rejected ({c['rejections']} rejection"
            f"{'' if c['rejections'] == 1 else 's'} in {FILE}); {c['rejected_places']} anchor "
            f"places lost, {c['refilled_places']} taken by the anchors' next candidates "
            f"({c['new_samples']} samples new to the subset): {c['mined']} samples")


def list_rejections(run_dir: str | Path) -> list[dict]:
    """The run's rejections, each with what it covers: ``candidates`` (final-stage candidate
    windows, over all anchors), ``mined`` (samples of the uncurated mined subset)."""
    from simdex.pool import Pool

    run_dir = Path(run_dir)
    curation = read_curation(run_dir)
    if not curation.rejections:
        return []
    run = _open_run(run_dir)
    final = _final_rows(run, Pool.open(run.pool_path))
    was = run.candidates.column("mined").to_numpy(zero_copy_only=False)[final.row]
    out = []
    for r in curation.rejections:
        hit = _rejected(final, Curation((r,)))
        out.append({**asdict(r), "label": r.label(),
                    "candidates": int(len(np.unique(final.sample[hit]))),
                    "mined": int(len(np.unique(final.sample[hit & was])))})
    return out
