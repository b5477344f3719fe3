"""Building a store from shards: the resume rule, staging beside the output, the swap at the end.

One function, :func:`build_store`, is the skeleton of every store build (``pool build``,
``robot import``, ``synth pool``):

1. lock the output and refuse a directory holding something else (:mod:`simdex.outdir`);
2. return at once when the finished store was made from the same settings and the same input
   files (size and modification time of each, recorded in ``build.json``);
3. run the shards into ``.<name>.partial/_shards``. A shard's completion marker holds its *key*, a
   hash of its settings and of its input files' size and mtime: a rerun after a kill reuses a
   shard only when its key matches, and redoes it otherwise (a file added, removed or changed,
   or a setting changed, between the kill and the rerun);
4. assemble the store in the staging directory (free space checked first), then swap it into
   place, so the previous store stays readable until the very end.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from simdex.io import atomic_write_json, read_json
from simdex.outdir import claim, ensure_free_space, swap_into_place
from simdex.store import assemble, shard_done

log = logging.getLogger(__name__)


def digest(obj: Any) -> str:
    """A stable sha256 of JSON-able ``obj`` (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_stat(path: Path) -> list[int]:
    """``[size, mtime_ns]`` of a file, ``[-1, -1]`` if it is missing: its fingerprint."""
    try:
        st = os.stat(path)
    except OSError:
        return [-1, -1]
    return [st.st_size, st.st_mtime_ns]


def run_shards(fn: Callable[[Any], Any], tasks: Sequence[Any], name: str, engine=None,
               workers: int | None = None,
               progress: Callable[[int, int], None] | None = None) -> dict[str, int]:
    """Run the shard tasks not yet complete with their key (each task has ``out`` and ``key``).

    A shard whose marker holds the task's key is reused; any other (missing, half-written, or
    made from other inputs or settings) is redone. ``progress(done, total)`` counts shards,
    the reused ones included. Returns ``{"reused": r, "redone": s, "new": n}``.
    """
    from simdex.engines.local import LocalEngine

    todo, stale = [], 0
    for t in tasks:
        if shard_done(Path(t.out), t.key):
            continue
        stale += (Path(t.out) / "_DONE").exists()
        todo.append(t)
    counts = {"reused": len(tasks) - len(todo), "redone": stale, "new": len(todo) - stale}
    if stale:
        log.warning("%s: %d finished shard(s) were made from other inputs or settings; redoing "
                    "them", name, stale)
    log.info("%s: %d shards (%d reused)", name, len(tasks), counts["reused"])
    done = [counts["reused"]]
    if progress:
        progress(done[0], len(tasks))

    def tick(k: int) -> None:
        done[0] += k
        if progress:
            progress(done[0], len(tasks))

    (engine or LocalEngine(workers)).map(fn, todo, progress=tick)
    return counts


def changed_inputs(old: dict[str, list[int]], new: dict[str, list[int]]) -> dict[str, list[str]]:
    """Input files ``added``, ``removed`` and ``changed`` between two fingerprint maps."""
    return {"added": sorted(set(new) - set(old)), "removed": sorted(set(old) - set(new)),
            "changed": sorted(k for k in set(old) & set(new) if old[k] != new[k])}


def _recorded(path: Path, key: str) -> Any:
    """``key`` of the JSON object in ``path``; None when the file is missing or unreadable."""
    try:
        return read_json(path).get(key)
    except (OSError, ValueError, AttributeError):
        return None


def require_an_episode(tasks: Sequence[Any], where: str, verb: str) -> None:
    """Refuse to assemble a store without a single episode, naming the first error (a shard's
    ``errors.json``); ``verb`` says what failed ("read", "imported")."""
    from simdex.errors import InputError

    if any(read_json(Path(t.out) / "episodes.json") for t in tasks):
        return
    errors = [e for t in tasks for e in read_json(Path(t.out) / "errors.json")]
    first = f"; first: {errors[0][0]}: {errors[0][1]}" if errors else ""
    raise InputError(where, f"no episode could be {verb} ({len(errors)} skipped){first} "
                            "(stopped; nothing was replaced)")


def _say_changes(out: Path, what: str, old: dict | None, new: dict[str, list[int]]) -> None:
    """Log which input files changed since ``what`` (nothing when ``old`` is unknown)."""
    if old is None:
        return
    ch = changed_inputs(old, new)
    parts = [f"{len(v)} {k}" for k, v in ch.items() if v]
    if parts:
        first = next(v[0] for v in ch.values() if v)
        log.warning("%s: since the %s, input files were %s (first: %s); only what they touch is "
                    "redone", out, what, ", ".join(parts), first)


def build_store(out: str | Path, kind: str, settings: dict, fingerprint: dict[str, list[int]],
                make_tasks: Callable[[Path], list[Any]], fn: Callable[[Any], Any], name: str,
                source_root: str, inputs: Callable[[], dict[str, str]] | None = None,
                engine=None, workers: int | None = None,
                progress: Callable[[int, int], None] | None = None,
                check: Callable[[list[Any]], None] | None = None,
                errors: list[tuple[str, str]] | None = None,
                overwrite: bool = False) -> dict | None:
    """Build (or resume, or skip) the store at ``out``; returns the new manifest, or None when
    the store there is already up to date.

    Parameters
    ----------
    kind : "pool" or "robot"
    settings : everything that changes the result; recorded in the manifest
    fingerprint : input file -> ``[size, mtime_ns]`` (:func:`file_stat`)
    make_tasks : ``make_tasks(shard_root) -> tasks``, each with ``out`` under ``shard_root`` and a
        ``key`` covering its settings and input files
    fn : the unit of work, ``fn(task)`` writes shard ``task.out``
    inputs : called once before assembly: input path -> sha256 for the manifest
    check : called with the tasks after the shards, before assembly (may raise)
    errors : inputs rejected before any shard (path, reason), added to ``errors.parquet``
    overwrite : replace whatever ``out`` holds, even another kind of store
    """
    out = Path(out)
    with claim(out, kind, overwrite) as staging:
        built = _recorded(out / "build.json", "fingerprint")
        if not overwrite and built is not None:
            if (built == fingerprint
                    and _recorded(out / "manifest.json", "settings") == settings):
                log.info("%s is already built from these inputs and settings", out)
                shutil.rmtree(staging, ignore_errors=True)
                return None
            _say_changes(out, "last build", built, fingerprint)
        shard_root = staging / "_shards"
        plan = staging / "_plan.json"
        _say_changes(out, "interrupted build", _recorded(plan, "fingerprint"), fingerprint)
        (staging / "manifest.json").unlink(missing_ok=True)
        atomic_write_json(plan, {"fingerprint": fingerprint})
        tasks = make_tasks(shard_root)
        run_shards(fn, tasks, name, engine, workers, progress)
        keep = {Path(t.out).name for t in tasks}
        for d in shard_root.iterdir():
            if d.name not in keep:
                shutil.rmtree(d, ignore_errors=True)  # shards of an earlier, larger plan
        if check is not None:
            check(tasks)
        need = sum(f.stat().st_size for t in tasks for f in Path(t.out).glob("*.npy"))
        ensure_free_space(staging, 2 * need, f"assembling the {kind} store")
        manifest = assemble(staging, [Path(t.out) for t in tasks], kind=kind, settings=settings,
                            inputs=inputs() if inputs else {}, source_root=source_root,
                            extra_errors=errors or [])
        shutil.rmtree(shard_root, ignore_errors=True)
        plan.unlink(missing_ok=True)
        atomic_write_json(staging / "build.json", {"fingerprint": fingerprint})
        swap_into_place(staging, out)
        return manifest
