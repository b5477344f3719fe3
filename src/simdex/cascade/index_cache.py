"""Stage I's pose indexes persisted beside the pool: built once, memory-mapped by later runs.

    >>> rec = Recall(cfg).build(pool, index_dir=pool.path / "indexes")   # doctest: +SKIP
    >>> rec.index_status              # "built", later "loaded"  # doctest: +SKIP

This module stores, checks and extends index sets; :meth:`simdex.cascade.recall.Recall.build`
decides which to load, extend or build (``cached_pose_indexes``).

An index set lives in ``<pool>/indexes/pose-<key>/`` (layout in ``docs/formats.md``)::

    index.json                  key, settings, per index its kind and size, file checksums
    <name>.centroids.npy        float32 (nlist, dim)   only for an IVF index
    <name>.offsets.npy          int64 (nlist + 1,)
    <name>.ids.npy              int64 (n,)             list order, each list sorted by id
    <name>.vectors.npy          float16 | float32 (n · dim,)  each list dimension-major

``<name>`` is each of :data:`simdex.cascade.recall.PARTS` (both, left, right). The key is the
sha256 of everything that changes an index: the pool's checksum, which samples are indexed (the
idle rule), the fingers, the codes and the IVF settings. Nothing else is trusted: an index whose
``index.json`` is unreadable, whose key or settings differ, or whose files are missing,
truncated or changed is reported and rebuilt, never used. Files up to
:data:`VERIFY_BYTES` in all are checked against their sha256 on every load; larger ones by size
and by the sha256 of :data:`PROBES` blocks spread over each file (the full check would cost
about 6 s per 3.5 GB here).

**Growth.** When the pool was grown by ``simdex pool add`` (its manifest's ``grown_from``), the
index of the pool it grew from is *extended*: its centroids are kept, the new samples are
assigned to their lists, and the result equals an index built over the grown pool with those
centroids (:func:`extend`; tested). Training new centroids is left to a rebuild
(``--rebuild-index``), which a lab would run when the pool has grown by much.

Index sets of earlier versions of the pool are removed once a newer one is written.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np

from simdex.cascade.pose_index import PoseIndex
from simdex.errors import StoreError
from simdex.io import (
    atomic_write_json,
    load_npy,
    open_memmap_reserved,
    read_json,
    save_npy,
    sha256_file,
)

log = logging.getLogger(__name__)

FORMAT = "simdex-pose-index"
VERSION = 2
"""2: each list's vectors dimension-major (``PoseIndex.packed``); a version-1 set is rebuilt."""
VERIFY_BYTES = 256 << 20
"""Index sets up to this size are checked against their full sha256 on every load."""
PROBES = 64
"""Blocks of :data:`PROBE_BYTES` hashed per large file on load (evenly spread, the last
included): a truncated, rewritten or foreign file is caught without reading all of it."""
PROBE_BYTES = 1 << 16


def settings_key(settings: dict) -> str:
    """sha256 of the JSON of ``settings`` (sorted keys): an index set's identity."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def indexed_digest(indexed: np.ndarray, n_samples: int) -> str:
    """sha256 of which of ``n_samples`` sample ids are in ``indexed (m,)`` (as a bit mask)."""
    mask = np.zeros(n_samples, bool)
    mask[np.asarray(indexed, np.int64)] = True
    return hashlib.sha256(np.packbits(mask).tobytes()).hexdigest()


def probe_sha256(path: Path) -> str:
    """sha256 of :data:`PROBES` blocks of ``path`` at fixed, evenly spread offsets."""
    size = path.stat().st_size
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for off in np.unique(np.linspace(0, max(0, size - PROBE_BYTES), PROBES).astype(np.int64)):
            f.seek(int(off))
            h.update(f.read(PROBE_BYTES))
    return h.hexdigest()


def _file_record(path: Path) -> dict:
    return {"bytes": path.stat().st_size, "sha256": sha256_file(path),
            "probe_sha256": probe_sha256(path)}


def check(d: Path, info: dict, full: bool | None = None) -> None:
    """Raise :class:`StoreError` naming the first file of index set ``d`` that is missing,
    truncated or changed. ``full`` None: full sha256 when the set is at most
    :data:`VERIFY_BYTES`, else sizes and probes."""
    files = info.get("files")
    if not isinstance(files, dict) or not files:
        raise StoreError(f"{d / 'index.json'}: no file checksums")
    total = sum(int(f.get("bytes", 0)) for f in files.values())
    full = total <= VERIFY_BYTES if full is None else full
    for rel, want in files.items():
        p = d / rel
        if not p.is_file():
            raise StoreError(f"{p}: missing")
        if p.stat().st_size != want.get("bytes"):
            raise StoreError(f"{p}: {p.stat().st_size:,} bytes, index.json says "
                             f"{want.get('bytes'):,} (truncated or replaced)")
        got = sha256_file(p) if full else probe_sha256(p)
        if got != want.get("sha256" if full else "probe_sha256"):
            raise StoreError(f"{p}: checksum mismatch (changed after it was written)")


def save(indexes: dict[str, PoseIndex], d: Path, settings: dict, key: str) -> None:
    """Write in-memory ``indexes`` as the set ``d`` (atomically: a temporary directory renamed)."""
    tmp = tmp_dir(d)
    try:
        for name, ix in indexes.items():
            arrays = {"offsets": ix.offsets, "ids": ix.ids, "vectors": ix.packed}
            if ix.centroids is not None:
                arrays["centroids"] = ix.centroids
            for what, arr in arrays.items():
                save_npy(tmp / f"{name}.{what}.npy", arr)
        publish(tmp, d, indexes, settings, key)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk, an interrupt: nothing half-written
        raise


def tmp_dir(d: Path) -> Path:
    tmp = Path(d).with_name(f".{Path(d).name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def publish(tmp: Path, d: Path, indexes: dict[str, PoseIndex], settings: dict, key: str
             ) -> None:
    """Checksum the files written in ``tmp``, write ``index.json`` last, rename to ``d``."""
    for p in tmp.glob("*.npy"):
        with open(p, "rb+") as f:
            os.fsync(f.fileno())
    parts = {name: {"dim": ix.dim, "kind": ix.kind, "ntotal": ix.ntotal, "codes": ix.codes}
             for name, ix in indexes.items()}
    info = {"format": FORMAT, "version": VERSION, "key": key, "settings": settings,
            "parts": parts,
            "files": {p.name: _file_record(p) for p in sorted(tmp.glob("*.npy"))}}
    atomic_write_json(tmp / "index.json", info)
    try:
        tmp.rename(d)
    except OSError:
        if not d.exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another run wrote the same set meanwhile


def load(d: Path, key: str, full: bool | None = None) -> dict[str, PoseIndex]:
    """The index set ``d``, memory-mapped; :class:`StoreError` (one line) if it is not the
    set of ``key`` or fails :func:`check`."""
    d = Path(d)
    try:
        info = read_json(d / "index.json")
    except (OSError, ValueError) as e:
        raise StoreError(f"{d / 'index.json'}: unreadable ({type(e).__name__})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT \
            or info.get("version") != VERSION:
        raise StoreError(f"{d / 'index.json'}: not a {FORMAT} {VERSION} index")
    if info.get("key") != key or settings_key(info.get("settings", {})) != key:
        raise StoreError(f"{d}: built for other inputs or settings")
    check(d, info, full)
    out = {}
    for name, part in info["parts"].items():
        cent = (load_npy(d / f"{name}.centroids.npy", mmap=False)
                if (d / f"{name}.centroids.npy").exists() else None)
        ix = PoseIndex(int(part["dim"]), cent, part["codes"])
        ix.offsets = load_npy(d / f"{name}.offsets.npy", mmap=False)
        ix.ids = load_npy(d / f"{name}.ids.npy")
        ix.packed = load_npy(d / f"{name}.vectors.npy")
        n = int(part["ntotal"])
        if (len(ix.ids) != n or ix.packed.shape != (n * ix.dim,) or ix.offsets[-1] != n
                or len(ix.offsets) != ix.nlist + 1 or ix.packed.dtype != np.dtype(ix.codes)):
            raise StoreError(f"{d}: {name} index arrays disagree with index.json")
        out[name] = ix
    return out


def extend(old: PoseIndex, ids: np.ndarray, vectors: np.ndarray, out: Path | None = None,
           name: str = "") -> PoseIndex:
    """``old`` with new vectors ``(m, dim)`` of ids ``(m,)`` (increasing, all larger than old's)
    added to their lists with old's centroids: the index that building over the union with
    those centroids gives.

    In memory (``out`` None), or streamed into ``out/<name>.*.npy`` (memory-mapped, the layout
    :func:`load` reads): each list is its old part copied from ``old``'s (memory-mapped) files
    followed by its new vectors, so only the new vectors are ever held in memory, never a second
    copy of the old index.
    """
    vectors = np.asarray(vectors, old.codes)
    ids = np.asarray(ids, np.int64)
    lists = old.assign(vectors) if len(ids) else np.zeros(0, np.int64)
    if out is None:
        new = PoseIndex(old.dim, old.centroids, old.codes)
        old_lists = np.repeat(np.arange(old.nlist), np.diff(old.offsets))
        return new.add(np.concatenate([np.asarray(old.ids), ids]),
                       np.concatenate([old.rows(np.arange(old.ntotal)), vectors]),
                       np.concatenate([old_lists, lists]))
    order = np.argsort(lists, kind="stable")  # by list; ids stay increasing within a list
    ids, vectors, lists = ids[order], vectors[order], lists[order]
    per_new = np.bincount(lists, minlength=old.nlist)
    new_start = np.concatenate([[0], np.cumsum(per_new)])
    offsets = old.offsets + new_start
    n = int(offsets[-1])
    out = Path(out)
    save_npy(out / f"{name}.offsets.npy", offsets)
    if old.centroids is not None:
        save_npy(out / f"{name}.centroids.npy", old.centroids)
    f_ids = open_memmap_reserved(out / f"{name}.ids.npy", np.int64, (n,))
    d = old.dim
    f_vec = open_memmap_reserved(out / f"{name}.vectors.npy", old.codes, (n * d,))
    for lst in range(old.nlist):
        lo, hi, at = int(old.offsets[lst]), int(old.offsets[lst + 1]), int(offsets[lst])
        a, b = int(new_start[lst]), int(new_start[lst + 1])
        f_ids[at:at + hi - lo] = old.ids[lo:hi]
        f_ids[at + hi - lo:at + hi - lo + b - a] = ids[a:b]
        # the grown list, dimension-major: each row its old part, then its new vectors
        block = f_vec[at * d:(at + hi - lo + b - a) * d].reshape(d, hi - lo + b - a)
        block[:, :hi - lo] = old.list_block(lst)
        block[:, hi - lo:] = vectors[a:b].T
    f_ids.flush()
    f_vec.flush()
    grown = PoseIndex(old.dim, old.centroids, old.codes)
    grown.ids, grown.packed, grown.offsets = f_ids, f_vec, offsets
    return grown


def find_set(root: Path, key: str) -> Path:
    return Path(root) / f"pose-{key[:24]}"


def sets_of(root: Path) -> list[tuple[Path, dict]]:
    """Every readable index set under ``root`` with its ``index.json``."""
    out = []
    for d in sorted(Path(root).glob("pose-*")) if Path(root).is_dir() else []:
        try:
            out.append((d, read_json(d / "index.json")))
        except (OSError, ValueError):
            continue
    return out


def prune(root: Path, keep: Path, pool_sha: str) -> None:
    """Remove index sets of other versions of the pool (they can never be loaded again)."""
    for d, info in sets_of(root):
        if d != keep and info.get("settings", {}).get("pool_sha256") != pool_sha:
            log.info("%s: removing the index of an earlier version of the pool", d)
            shutil.rmtree(d, ignore_errors=True)


def index_settings(pool, indexed: np.ndarray, cfg, fingers: np.ndarray | None) -> dict:
    """Everything that changes a pool's pose indexes (hashed into the set's key)."""
    from simdex.store import store_checksum

    return {"pool_sha256": store_checksum(pool), "n_samples": int(pool.n_samples),
            "indexed_sha256": indexed_digest(indexed, pool.n_samples),
            "n_indexed": int(len(indexed)),
            "fingers": None if fingers is None else np.asarray(fingers, bool).tolist(),
            "codes": cfg.codes, "exact_max": cfg.exact_max, "nlist": cfg.nlist,
            "train_size": cfg.train_size, "seed": cfg.seed}
