"""Atomic, deterministic file writing and checksums shared by every store and run directory.

Every output is written to a temporary name beside its target and moved into place with
``os.replace``, so a killed job leaves either the old file or the new one, never half of one.
Beside them :func:`thread_map`, the one way a stage spreads numpy work over threads.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from simdex.errors import DiskFullError


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def is_disk_full(e: OSError) -> bool:
    """Whether a failed write ran out of room: ENOSPC / EDQUOT / EFBIG (RLIMIT_FSIZE), or numpy's
    short write ("N requested and M written"), which carries no errno."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    return e.errno is None and re.search(r"\d+ requested and \d+ written", str(e)) is not None


def _write_atomic(path: Path, needed: Callable[[], int], write: Callable[[Any], None]) -> None:
    """Write ``path`` through a temporary file beside it, moved into place when complete. On
    any failure the temporary file is removed; a full disk (or file-size limit) becomes a
    :class:`~simdex.errors.DiskFullError` naming the file and the bytes ``needed()``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and is_disk_full(e):
            raise disk_full(path, needed(), e) from None
        raise


def disk_full(path: str | Path, needed: int, error: OSError | None = None) -> DiskFullError:
    """The error to raise when writing ``needed`` bytes to ``path`` ran out of room (free space
    measured now, after the partial file is gone)."""
    try:
        free = shutil.disk_usage(Path(path).parent).free
    except OSError:
        free = None
    limit = (free is None or free >= needed) and (
        (error is not None and error.errno == errno.EFBIG) or _fsize_limited())
    return DiskFullError(str(path), int(needed), free, limit=limit)


def _fsize_limited() -> bool:
    try:
        import resource
    except ImportError:  # not on this platform
        return False
    return resource.getrlimit(resource.RLIMIT_FSIZE)[0] != resource.RLIM_INFINITY


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    _write_atomic(Path(path), lambda: len(data), lambda f: f.write(data))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """JSON with sorted keys and a trailing newline, so equal content gives equal bytes."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_json(path: str | Path) -> Any:
    with open(path) as f:
        return json.load(f)


def _npy_size(array: np.ndarray) -> int:
    """Bytes of ``array`` as an ``.npy`` file (header and data)."""
    buf = io.BytesIO()
    d = np.lib.format.header_data_from_array_1_0(array)
    try:
        np.lib.format.write_array_header_1_0(buf, d)
    except ValueError:  # a header too long for format 1.0
        np.lib.format.write_array_header_2_0(buf, d)
    return buf.tell() + array.nbytes


def save_npy(path: str | Path, array: np.ndarray) -> None:
    """An ``.npy`` written in place (inside a temporary folder of its own); a full disk is a
    :class:`~simdex.errors.DiskFullError` naming it, and the partial file is removed."""
    path, array = Path(path), np.ascontiguousarray(array)
    try:
        with open(path, "wb") as f:
            np.lib.format.write_array(f, array, allow_pickle=False)
    except BaseException as e:
        path.unlink(missing_ok=True)
        if isinstance(e, OSError) and is_disk_full(e):
            raise disk_full(path, _npy_size(array), e) from None
        raise


def atomic_save_npy(path: str | Path, array: np.ndarray) -> None:
    array = np.ascontiguousarray(array)
    _write_atomic(Path(path), lambda: _npy_size(array),
                  lambda f: np.lib.format.write_array(f, array, allow_pickle=False))


def open_memmap_reserved(path: str | Path, dtype, shape: tuple[int, ...]) -> np.memmap:
    """A new ``.npy`` memory map (``np.lib.format.open_memmap(path, "w+", ...)``) with its
    blocks allocated now, so a full disk is a :class:`~simdex.errors.DiskFullError` here
    instead of a SIGBUS at the first write into an unbacked page (the file is removed)."""
    path = Path(path)
    size = -1
    try:
        mm = np.lib.format.open_memmap(path, "w+", dtype, shape)
        size = path.stat().st_size
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as e:
            if is_disk_full(e) or e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                del mm
                raise
        finally:
            os.close(fd)
    except OSError as e:
        path.unlink(missing_ok=True)
        if is_disk_full(e):
            needed = size if size >= 0 else _npy_size(np.empty((0,), dtype)) + int(
                np.prod(shape)) * np.dtype(dtype).itemsize
            raise disk_full(path, needed, e) from None
        raise
    return mm


def load_npy(path: str | Path, mmap: bool = True) -> np.ndarray:
    """Load an ``.npy`` without ever unpickling; memory-mapped by default."""
    return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)


def atomic_write_parquet(path: str | Path, table: pa.Table) -> None:
    # Serialised in memory first (the tables are metadata-sized), so a full disk can say how
    # many bytes the file needs. No statistics timestamps or created_by variation: identical
    # tables give identical bytes.
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", write_statistics=False)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())


def atomic_write_parquet_parts(path: str | Path, parts: Iterable[pa.Table]) -> None:
    """One parquet file from ``parts`` (tables of one schema, written in order, each its own
    row groups), streamed to disk: neither the whole table nor the whole file is ever in
    memory (a 1.33M-anchor run's candidates: 53M rows). Written like
    :func:`atomic_write_parquet` (zstd, no statistics; equal parts give equal bytes) through a
    temporary file; a full disk names the file and the bytes of the parts written so far."""
    written = [0]

    def write(f) -> None:
        writer = None
        for t in parts:
            if writer is None:
                writer = pq.ParquetWriter(f, t.schema, compression="zstd",
                                          write_statistics=False)
            writer.write_table(t)
            written[0] += t.nbytes
        if writer is None:
            raise ValueError(f"{path}: no table to write")
        writer.close()

    _write_atomic(Path(path), lambda: written[0], write)


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def thread_map(fn: Callable[[Any], Any], items: Iterable[Any], threads: int) -> list[Any]:
    """``[fn(x) for x in items]``, on ``threads`` threads of this process when more than one
    (for numpy work that releases the GIL); results in item order either way."""
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(threads, len(items))) as ex:
        return list(ex.map(fn, items))
