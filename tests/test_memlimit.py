"""The memory cgroup the scale benchmark runs under (``simdex bench mine --memory-limit``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simdex.bench.memlimit import MemoryLimit, available, drop_cached

pytestmark = pytest.mark.skipif(not available(), reason="no writable memory cgroup here")


def _my_cgroups() -> str:
    return Path("/proc/self/cgroup").read_text()


def test_usage_inside_the_limit_is_measured_and_the_process_returns(tmp_path):
    before = _my_cgroups()
    f = tmp_path / "data.bin"
    f.write_bytes(np.arange(4 << 20, dtype=np.int64).tobytes())  # 32 MiB
    with MemoryLimit(256 << 20, evict=[tmp_path]) as lim:
        assert lim.path.name in _my_cgroups()
        x = np.ones(64 << 17)  # 64 MiB, touched
        x += 1.0
        # a read of the evicted file is charged here, as page cache
        assert np.frombuffer(f.read_bytes(), np.int64)[-1] == (4 << 20) - 1
        del x
    assert 64 << 20 <= lim.peak_bytes <= 256 << 20
    assert lim.oom_kills == 0
    assert _my_cgroups() == before and not lim.path.exists()


def test_drop_cached_counts_the_files_it_advised(tmp_path):
    (tmp_path / "a").write_bytes(b"x" * 1000)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b").write_bytes(b"y" * 24)
    assert drop_cached(tmp_path) == 1024
    assert drop_cached(tmp_path / "a") == 1000
