"""The Ray engine and sharded mining on a real local Ray cluster (``ray start --head``).

One cluster per module: a head on 127.0.0.1 with 2 CPUs, joined by ``address``, stopped by
killing the process group this module started.
"""

from __future__ import annotations

import filecmp
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

# a loopback test cluster without token auth; Ray reads this when it is imported
os.environ["RAY_AUTH_MODE"] = "disabled"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
import ray  # noqa: E402  (the optional extra simdex[ray]: these tests need it installed)
from conftest import EGODEX, G1, copy_episodes

RAY_BIN = Path(sys.executable).with_name("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``host:port`` of a fresh head node; this process is connected to it."""
    port = _free_port()
    log_path = tmp_path_factory.mktemp("ray") / "head.log"
    log = open(log_path, "w")
    head = subprocess.Popen(
        [str(RAY_BIN), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
         "--num-cpus=2", "--include-dashboard=false", "--block"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        for _ in range(120):  # joined only once the head says it is up (a failed join sticks)
            if "block forever" in log_path.read_text():
                break
            assert head.poll() is None, log_path.read_text()
            time.sleep(0.5)
        ray.init(address=address, log_to_driver=False)
        assert ray.is_initialized()
        yield address
    finally:
        ray.shutdown()
        os.killpg(head.pid, signal.SIGKILL)  # our own process group: head and its workers
        head.wait(30)
        log.close()


def _same_tree(a: Path, b: Path) -> list[str]:
    """Relative paths whose bytes differ (or exist on one side only)."""
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    bad = sorted(str(p) for p in fa ^ fb)
    return bad + [str(p) for p in sorted(fa & fb) if not filecmp.cmp(a / p, b / p, shallow=False)]


def test_pool_build_on_ray_is_byte_identical(cluster, tmp_path):
    from simdex.engines.local import LocalEngine
    from simdex.engines.ray import RayEngine
    from simdex.pool import Pool

    rels = sorted(p.relative_to(EGODEX).as_posix() for p in EGODEX.rglob("*.hdf5"))[:6]
    root = copy_episodes(tmp_path / "root", rels)
    local = Pool.build(root, tmp_path / "local", engine=LocalEngine(1), shard_episodes=2)
    ticks = []
    dist = Pool.build(root, tmp_path / "ray", engine=RayEngine(address=cluster),
                      shard_episodes=2, progress=lambda d, t: ticks.append((d, t)))
    assert dist.n_samples == local.n_samples > 0
    assert ticks[-1] == (3, 3)
    assert _same_tree(tmp_path / "local", tmp_path / "ray") == []


def test_robot_import_on_ray_is_byte_identical(cluster, g1_store, tmp_path):
    from simdex.engines.ray import RayEngine
    from simdex.robot import RobotStore

    store = RobotStore.import_dataset(G1, "g1_inspire", tmp_path / "robot",
                                      engine=RayEngine(address=cluster, workers=2))
    assert store.n_episodes == g1_store.n_episodes == 100
    assert _same_tree(g1_store.path, tmp_path / "robot") == []


def _die_once(item: tuple[str, int]) -> int:
    """Square ``n``; the first attempt at item 2 kills its own worker process."""
    marker, n = item
    if n == 2 and not os.path.exists(marker):
        Path(marker).write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    if n < 0:
        from simdex.errors import InputError

        raise InputError(f"item{n}", "negative")
    return n * n


def test_engine_map_keeps_order_and_retries_a_dead_worker(cluster, tmp_path):
    from ray import cloudpickle

    from simdex.engines.local import LocalEngine
    from simdex.engines.ray import RayEngine
    from simdex.errors import InputError

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers lack tests/ on path
    marker = str(tmp_path / "died")
    items = [(marker, n) for n in range(7)]
    seen = []
    got = RayEngine(address=cluster, workers=3).map(_die_once, items, progress=seen.append)
    assert Path(marker).read_text() == "died"  # the worker really died once
    assert got == [n * n for n in range(7)]
    assert got == LocalEngine(1).map(_die_once, items)
    assert sum(seen) == 7
    with pytest.raises(InputError, match="negative"):
        RayEngine(address=cluster).map(_die_once, [(marker, 1), (marker, -1)])


def _cfg(**recall):
    from simdex.cascade.mine import MineConfig
    from simdex.cascade.recall import RecallConfig

    return MineConfig(stages=("recall", "rank"), anchor_stride=200, batch=64,
                      recall=RecallConfig(recall_k=200, **recall))


def _same_run(a: Path, b: Path) -> bool:
    return all(filecmp.cmp(a / f, b / f, shallow=False)
               for f in ("candidates.parquet", "mined.parquet"))


@pytest.mark.parametrize("recall", [{}, {"exact_max": 500, "nlist": 8, "nprobe": 3}],
                         ids=["flat", "ivf"])
def test_sharded_mining_equals_one_index(cluster, real_pool, g1_store, tmp_path, recall):
    """3 shards (each its own index, shared IVF quantiser) give the one-index run's bytes."""
    from simdex.cascade.mine_ray import mine_distributed

    cfg = _cfg(**recall)
    one = mine_distributed(g1_store, real_pool, tmp_path / "one", cfg, cluster, shards=1,
                           cpus_per_shard=0.5)
    three = mine_distributed(g1_store, real_pool, tmp_path / "three", cfg, cluster, shards=3,
                             cpus_per_shard=0.5)
    assert three["recall_index"] == ("flat" if not recall else
                                    "both=ivf8,left=ivf8,right=ivf8,nprobe=3")
    assert [s["indexed"] for s in three["engine"]["shard_stats"]] and sum(
        s["indexed"] for s in three["engine"]["shard_stats"]) == one["counts"]["pool_indexed"]
    assert three["counts"]["mined"] > 0
    assert _same_run(tmp_path / "one", tmp_path / "three")


def test_sharded_mining_equals_local_mine(cluster, real_pool, g1_store, tmp_path):
    """Pose and language recall, Stage II in the shards: the same bytes as
    ``simdex.cascade.mine.mine``."""
    from simdex.cascade.mine import mine
    from simdex.cascade.mine_ray import mine_distributed

    cfg = _cfg()
    mine(g1_store, real_pool, tmp_path / "local", cfg)
    run = mine_distributed(g1_store, real_pool, tmp_path / "ray", cfg, cluster, shards=3,
                           cpus_per_shard=0.5)
    assert run["engine"]["shards"] == 3 and run["counts"]["candidate_rows"] > 0
    assert _same_run(tmp_path / "local", tmp_path / "ray")


def test_sharded_mining_equals_local_with_time_scales_and_four_fingers(cluster, real_pool,
                                                                        g1_store, tmp_path):
    """Rates compared in the shards and a hand without its little fingertip (descriptors over
    four fingers in every shard's index): still the local run's bytes."""
    from dataclasses import replace

    from simdex.bench.robustness import Corruption, corrupt_store
    from simdex.cascade.mine import mine, robot_fingers
    from simdex.cascade.mine_ray import mine_distributed

    four = corrupt_store(g1_store, tmp_path / "four", Corruption("f", "finger", 1,
                                                                 drop_little=True))
    assert robot_fingers(four) is not None
    cfg = replace(_cfg(), time_scales=(1.0, 2.0))
    mine(four, real_pool, tmp_path / "local", cfg)
    run = mine_distributed(four, real_pool, tmp_path / "ray", cfg, cluster, shards=2,
                           cpus_per_shard=0.5)
    assert run["time_scales"] == [1.0, 2.0]
    assert _same_run(tmp_path / "local", tmp_path / "ray")


def test_sharded_mining_with_the_hub_correction_equals_local(cluster, real_pool, g1_store,
                                                            tmp_path):
    """The hub pass (issue 43) over the shards' Stage I and II: the local run's bytes and its
    hubness record."""
    from dataclasses import replace

    from simdex.cascade.mine import mine
    from simdex.cascade.mine_ray import mine_distributed

    cfg = replace(_cfg(), hub="mp")
    local = mine(g1_store, real_pool, tmp_path / "local", cfg)
    run = mine_distributed(g1_store, real_pool, tmp_path / "ray", cfg, cluster, shards=2,
                           cpus_per_shard=0.5)
    assert run["hubness"]["correction"] == local["hubness"]["correction"]
    assert run["hubness"]["correction"]["method"] == "mp"
    assert _same_run(tmp_path / "local", tmp_path / "ray")


def test_mining_survives_a_killed_shard_worker(cluster, real_pool, g1_store, tmp_path):
    from simdex.cascade.mine_ray import mine_distributed

    cfg = _cfg()
    mine_distributed(g1_store, real_pool, tmp_path / "calm", cfg, cluster, shards=2,
                     cpus_per_shard=0.5)
    killed: list[int] = []

    def kill_after_first(stage: str, done: int, total: int) -> None:
        if done == 1 and not killed:  # mid-run: batches remain
            name = sorted(n["name"] if isinstance(n, dict) else n
                          for n in ray.util.list_named_actors())[0]
            pid = ray.get(ray.get_actor(name).stats.remote())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    run = mine_distributed(g1_store, real_pool, tmp_path / "killed", cfg, cluster, shards=2,
                           cpus_per_shard=0.5, progress=kill_after_first)
    assert killed and run["counts"]["anchors"] > cfg.batch  # the kill left batches to do
    assert killed[0] not in [s["pid"] for s in run["engine"]["shard_stats"]]  # restarted
    assert _same_run(tmp_path / "calm", tmp_path / "killed")


def test_stage3_on_ray_equals_local_and_shares_the_cache(cluster, real_pool, g1_store,
                                                           tmp_path):
    """Stage III's descriptors as Ray tasks: the local run's bytes; a run pointed at the same
    on-disk cache decodes nothing."""
    from dataclasses import replace

    from simdex.bench.runs import share_flow_cache
    from simdex.cascade.mine import mine
    from simdex.cascade.mine_ray import mine_distributed

    cfg = replace(_cfg(), stages=("recall", "rank", "rerank"), rerank_k=10, per_anchor=3,
                  flow={"width": 64, "preset": "ultrafast"})
    run = mine_distributed(g1_store, real_pool, tmp_path / "ray", cfg, cluster, shards=2,
                           cpus_per_shard=0.5)
    fc = run["flow_cache"]
    assert fc["videos_decoded"] >= 2 and fc["hit_rate"] == 0 and fc["pairs_computed"] > 0
    local = mine(g1_store, real_pool, tmp_path / "local", cfg)
    assert local["flow_cache"]["pairs_computed"] == fc["pairs_computed"]
    assert _same_run(tmp_path / "local", tmp_path / "ray")
    share_flow_cache(tmp_path / "shared", tmp_path / "ray" / "flow_cache")
    again = mine(g1_store, real_pool, tmp_path / "shared", cfg)["flow_cache"]
    assert again["videos_decoded"] == 0 and again["hit_rate"] == 1.0
    assert _same_run(tmp_path / "local", tmp_path / "shared")
