"""The memory cgroup the scale benchmark runs under (``simdex bench mine --memory-limit``)."""

from __future__ import annotations

import mmap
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
        # fresh anonymous pages (a numpy array could reuse heap pages charged elsewhere)
        x = mmap.mmap(-1, 64 << 20)
        for off in range(0, 64 << 20, 4096):
            x[off] = 1
        # a read of the evicted file is charged here, as page cache
        assert np.frombuffer(f.read_bytes(), np.int64)[-1] == (4 << 20) - 1
        x.close()
    assert 64 << 20 <= lim.peak_bytes <= 256 << 20
    assert lim.oom_kills == 0
    assert _my_cgroups() == before and not lim.path.exists()


def test_a_command_alone_runs_inside_and_the_caller_stays_out():
    import subprocess
    import sys

    before = _my_cgroups()
    script = ("import mmap, pathlib\n"
              "x = mmap.mmap(-1, 96 << 20)\n"
              "for off in range(0, 96 << 20, 4096): x[off] = 1\n"
              "print(pathlib.Path('/proc/self/cgroup').read_text())")
    with MemoryLimit(512 << 20, join=False) as lim:
        assert _my_cgroups() == before  # the caller never joined
        out = subprocess.run(lim.command([sys.executable, "-c", script]), check=True,
                             capture_output=True, text=True).stdout
        assert lim.path.name in out  # the command ran inside
    assert 96 << 20 <= lim.peak_bytes <= 512 << 20 and lim.oom_kills == 0
    assert _my_cgroups() == before and not lim.path.exists()


def test_drop_cached_counts_the_files_it_advised(tmp_path):
    (tmp_path / "a").write_bytes(b"x" * 1000)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b").write_bytes(b"y" * 24)
    assert drop_cached(tmp_path) == 1024
    assert drop_cached(tmp_path / "a") == 1000


def test_the_limited_run_is_a_fresh_process_charged_to_the_cgroup(tmp_path, real_pool, g1_store):
    """``bench mine --memory-limit``: the run in the cgroup mines what the same run outside
    does, and the cgroup saw the pool's pages it read."""
    from simdex.bench.mine import limited_run
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig

    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=50, batch=256,
                     recall=RecallConfig(recall_k=100))
    run, lim = limited_run(2.0, g1_store, real_pool, tmp_path / "limited", cfg,
                           tmp_path / "indexes", drop_system_cache=False)
    assert run is not None and lim.oom_kills == 0
    assert 32 << 20 < lim.peak_bytes <= 2 << 30  # a whole Python process with numpy, faiss
    mine(g1_store, real_pool, tmp_path / "free", cfg, index_dir=tmp_path / "indexes")
    assert (tmp_path / "limited" / "mined.parquet").read_bytes() == \
        (tmp_path / "free" / "mined.parquet").read_bytes()
