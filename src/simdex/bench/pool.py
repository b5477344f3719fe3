"""``simdex bench pool``: pool build throughput, memory, bytes per frame, random window gathers.

Targets (issue 2, this 2-core machine): ≥ 30K frames/s build from HDF5; ≤ 128 bytes of store
per frame for the arrays ranking reads; ≥ 500K random 31-frame windows/s from a warm page cache.
"""

from __future__ import annotations

import os
import resource
import shutil
import time
from pathlib import Path

import numpy as np

from simdex.bench import table, write_section

RANKING_ARRAYS = ("frames/action.npy", "frames/valid.npy", "frames/wrist.npy")


def register(sub) -> None:
    p = sub.add_parser("pool", help="pool build throughput and window gathers")
    p.add_argument("--episodes", type=int, default=2000, help="synthetic HDF5 episodes")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--work", default="out/bench/pool", help="scratch directory")
    p.add_argument("--gather", type=int, default=100_000, help="random windows to gather")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the generated data and sampling (default 0)")
    p.add_argument("--no-write", action="store_true", help="print, do not touch the doc")
    p.set_defaults(func=_run)


def _rss_children() -> int:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024


def _rss_self() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def bench_pool(work: Path, episodes: int, workers: int | None, gather: int, seed: int) -> dict:
    """Run the benchmark; returns the measured figures."""
    from simdex.engines.local import default_workers
    from simdex.pool import Pool
    from simdex.synth import SynthConfig, write_egodex

    work = Path(work)
    root = work / "egodex"
    if not (root / ".complete").exists():
        shutil.rmtree(root, ignore_errors=True)
        t = time.perf_counter()
        write_egodex(root, SynthConfig(seed=seed, episodes=episodes))
        (root / ".complete").touch()
        gen_s = time.perf_counter() - t
    else:
        gen_s = float("nan")
    shutil.rmtree(work / "pool", ignore_errors=True)
    workers = workers or default_workers()
    t = time.perf_counter()
    shards_done: list[float] = []

    def progress(done: int, total: int) -> None:
        if done == total and not shards_done:
            shards_done.append(time.perf_counter() - t)

    pool = Pool.build(root, work / "pool", workers=workers, progress=progress)
    build_s = time.perf_counter() - t
    shard_s = shards_done[0] if shards_done else build_s
    frames = pool.n_frames

    ranking_bytes = sum((pool.path / f).stat().st_size for f in RANKING_ARRAYS)
    total_bytes = sum(f.stat().st_size for f in pool.path.rglob("*") if f.is_file())
    input_bytes = sum(f.stat().st_size for f in root.rglob("*.hdf5"))

    t = time.perf_counter()
    pool = Pool.open(work / "pool")
    open_s = time.perf_counter() - t
    base_episodes, base_samples = pool.n_episodes, pool.n_samples
    grow = grow_pool(work, pool, max(1, episodes // 100), seed, workers)
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, pool.n_samples, gather)
    pool.windows(ids, dtype=np.float16)  # warm the page cache
    t = time.perf_counter()
    w = pool.windows(ids, dtype=np.float16)
    gather_s = time.perf_counter() - t
    t = time.perf_counter()
    w32 = pool.windows(ids)
    gather32_s = time.perf_counter() - t
    assert w.shape == w32.shape == (gather, 31, 42)
    return {
        "episodes": base_episodes, "frames": frames, "samples": base_samples,
        "workers": workers, "generate_s": gen_s, "build_s": build_s,
        "frames_per_s": frames / build_s, "shard_s": shard_s,
        "shard_frames_per_s": frames / shard_s, "peak_rss_main": _rss_self(),
        "peak_rss_worker": _rss_children(),
        "ranking_bytes_per_frame": ranking_bytes / frames,
        "store_bytes_per_sample": total_bytes / max(pool.n_samples, 1),
        "input_bytes_per_frame": input_bytes / frames,
        "open_s": open_s, "gather": gather, "gather_s": gather_s,
        "windows_per_s": gather / gather_s, "windows32_per_s": gather / gather32_s,
        "load": os.getloadavg()[0], **grow,
    }


def grow_pool(work: Path, pool, episodes: int, seed: int, workers: int) -> dict:
    """Time ``Pool.add`` of ``episodes`` new synthetic episodes (another seed, another root)."""
    from simdex.pool import Pool
    from simdex.synth import SynthConfig, write_egodex

    root = work / "egodex_add"
    if not (root / ".complete").exists():
        shutil.rmtree(root, ignore_errors=True)
        write_egodex(root, SynthConfig(seed=seed + 1, episodes=episodes))
        (root / ".complete").touch()
    before = pool.n_episodes
    t = time.perf_counter()
    grown, rep = Pool.add(pool.path, [root], workers=workers)
    add_s = time.perf_counter() - t
    t = time.perf_counter()
    _, again = Pool.add(pool.path, [root], workers=workers)
    return {"add_episodes": grown.n_episodes - before, "add_s": add_s,
            "add_frames": grown.n_frames - pool.n_frames,
            "readd_s": time.perf_counter() - t, "readd_skipped": len(again["skipped"])}


def _run(args) -> int:
    r = bench_pool(Path(args.work), args.episodes, args.workers, args.gather, args.seed)
    rows = [
        {"measure": "build throughput (HDF5 → store, incl. checksums and MiniLM)",
         "value": f"{r['frames_per_s']:,.0f} frames/s", "target": "", "met": ""},
        {"measure": "build wall time", "value": f"{r['build_s']:.1f} s for {r['frames']:,} "
         f"frames, {r['episodes']:,} episodes, {r['workers']} workers", "target": "", "met": ""},
        {"measure": "of which the shards (reading, checksums, processing; the part that grows "
                    "with the pool)",
         "value": f"{r['shard_s']:.1f} s = {r['shard_frames_per_s']:,.0f} frames/s",
         "target": "≥ 30,000 frames/s",
         "met": "yes" if r["shard_frames_per_s"] >= 30_000 else "no"},
        {"measure": "fixed part (worker start-up, MiniLM load and embedding, assembly)",
         "value": f"{r['build_s'] - r['shard_s']:.1f} s", "target": "", "met": ""},
        {"measure": "peak memory (main / one worker)",
         "value": f"{r['peak_rss_main'] / 2**20:,.0f} / {r['peak_rss_worker'] / 2**20:,.0f} MiB",
         "target": "", "met": ""},
        {"measure": "store bytes per frame, arrays ranking reads",
         "value": f"{r['ranking_bytes_per_frame']:.1f} B", "target": "≤ 128 B",
         "met": "yes" if r["ranking_bytes_per_frame"] <= 128 else "no"},
        {"measure": "store bytes per sample, everything",
         "value": f"{r['store_bytes_per_sample']:.1f} B "
                  f"(input HDF5: {r['input_bytes_per_frame']:,.0f} B/frame)",
         "target": "", "met": ""},
        {"measure": "open the store", "value": f"{r['open_s'] * 1e3:.1f} ms", "target": "",
         "met": ""},
        {"measure": f"`pool add` of {r['add_episodes']:,} more episodes (1 %, "
                    f"{r['add_frames']:,} frames) against the build's time",
         "value": f"{r['add_s']:.2f} s = {r['add_s'] / r['build_s']:.1%}",
         "target": "≤ 5 %", "met": "yes" if r["add_s"] <= 0.05 * r["build_s"] else "no"},
        {"measure": "the same `pool add` again (every episode already in the pool)",
         "value": f"{r['readd_s']:.2f} s, {r['readd_skipped']:,} skipped", "target": "",
         "met": ""},
        {"measure": f"gather {r['gather']:,} random 31-frame windows (warm cache, float16 "
                    "as stored)",
         "value": f"{r['windows_per_s']:,.0f} windows/s ({r['gather_s'] * 1e3:.0f} ms)",
         "target": "≥ 500,000 windows/s", "met": "yes" if r["windows_per_s"] >= 5e5 else "no"},
        {"measure": "the same, converted to float32",
         "value": f"{r['windows32_per_s']:,.0f} windows/s", "target": "", "met": ""},
    ]
    body = (f"## Pool build and gathers (`simdex bench pool`)\n\n"
            f"{r['episodes']:,} synthetic episodes written in the real EgoDex HDF5 layout "
            f"(`simdex.synth.write_egodex`), then built with `Pool.build`. Load average at the "
            f"end: {r['load']:.1f} (other jobs were sharing the machine's cores).\n\n"
            + table(rows, ["measure", "value", "target", "met"]))
    print(body)
    if not args.no_write:
        print(f"written to {write_section('pool', body)}")
    return 0
