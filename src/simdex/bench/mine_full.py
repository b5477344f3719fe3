"""``simdex bench mine --full``: the whole run, measured end to end, in a fresh process.

Every moving sample of the anchor store (stride 1) is mined against the pool, Stage I + II, by
one ``mine`` call in a child process of its own, inside a memory cgroup when ``--memory-limit``
is given (:mod:`simdex.bench.memlimit`; the page cache of the pool and index dropped first, so
every page the run reads is charged to it). Nothing is projected: the section reports the
child's wall time, its peak memory (the cgroup's, and the largest resident set), and its page
faults, per stage (``run.json``'s ``page_faults``) and for the whole process tree
(``getrusage``).

The run is resumable: ``mine`` writes each finished batch atomically under ``<run>/_work/``
and a rerun skips them, so a killed ``--full`` run started again goes on where it stopped and
ends with the same ``candidates.parquet`` and ``mined.parquet``, byte for byte
(``tests/test_bench_mine_full.py`` kills the child with SIGKILL and compares).

Before any work, the free disk and available memory are checked against the run's estimate
(:func:`estimate`); a shortfall stops it with one line naming both figures.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError

log = logging.getLogger(__name__)

POOL_BYTES_PER_SAMPLE = 167.4
"""Store bytes per sample, everything (``docs/benchmarks.md``, pool section, measured)."""
INDEX_BYTES_PER_SAMPLE = 122 + 60
"""The three pose indexes (122 B per pool sample, ``docs/scaling.md``, measured by ``bench
shard``) and the build's scratch descriptors (30 float16 values per sample; an estimate)."""
RUN_BYTES_PER_ROW = 2 * 128
"""Run output per kept candidate row: the batch files and the final tables (an estimate,
128 B a row each; the section reports the measured size so this can be corrected)."""
RUN_MEMORY_FLOOR = 2 * 2**30
"""Memory a run needs beyond its index without a memory limit (an estimate)."""


@dataclass(frozen=True)
class FullJob:
    """What the child mines: the stores, the run directory and the settings."""

    robot: str
    pool: str
    out: str
    index_dir: str
    batch: int
    recall_k: int
    nprobe: int
    stride: int = 1
    usage: str = ""  # where the child writes its measures (JSON)
    exact_max: int = 2_000_000  # RecallConfig's: small test pools still get IVF lists
    nlist: int = 0

    def config(self):
        from simdex.cascade.mine import MineConfig
        from simdex.cascade.recall import RecallConfig

        return MineConfig(stages=("recall", "rank"), anchor_stride=self.stride,
                          batch=self.batch,
                          recall=RecallConfig(recall_k=self.recall_k, nprobe=self.nprobe,
                                              exact_max=self.exact_max, nlist=self.nlist))


def _tree_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def estimate(work: Path, samples: int, anchor_frames: int, keep: int,
             memory_limit_gib: float | None) -> tuple[int, int]:
    """Disk bytes the run will still write under ``work`` and memory bytes it needs.

    Disk: the pool and anchor stores not yet built (at :data:`POOL_BYTES_PER_SAMPLE`), the
    index (:data:`INDEX_BYTES_PER_SAMPLE`) and the run's tables (:data:`RUN_BYTES_PER_ROW`
    per kept row), less what is already there. Memory: the cgroup's limit when one is given
    (the run is sized to it), else the index plus :data:`RUN_MEMORY_FLOOR`.
    """
    index = samples * INDEX_BYTES_PER_SAMPLE
    disk = ((samples + anchor_frames) * POOL_BYTES_PER_SAMPLE + index
            + anchor_frames * keep * RUN_BYTES_PER_ROW)
    have = sum(_tree_bytes(work / d) for d in ("pool", "anchors", "indexes", "full"))
    mem = memory_limit_gib * 2**30 if memory_limit_gib else index + RUN_MEMORY_FLOOR
    return int(max(0, disk - have)), int(mem)


def available_memory() -> int:
    """Bytes of memory available now (``MemAvailable`` of ``/proc/meminfo``; 0 if unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def check_room(work: Path, need_disk: int, need_mem: int) -> None:
    """Raise :class:`SimdexError` (one line, both figures) if ``work``'s disk has less free
    space than ``need_disk`` or the machine less available memory than ``need_mem``."""
    probe = Path(work)
    while not probe.exists():
        probe = probe.parent
    free, avail = shutil.disk_usage(probe).free, available_memory()
    if free < need_disk or avail < need_mem:
        g = 2**30
        raise SimdexError(
            f"{work}: the full run needs about {need_disk / g:,.1f} GiB of disk and "
            f"{need_mem / g:,.1f} GiB of memory; {free / g:,.1f} GiB free there and "
            f"{avail / g:,.1f} GiB of memory available (stopped before any work)")


def child_command(job: FullJob) -> list[str]:
    """The command line of the child process that mines ``job``."""
    return [sys.executable, "-c", "from simdex.bench.mine_full import full_child; full_child()",
            json.dumps(asdict(job))]


def full_child() -> None:
    """The child: one ``mine`` call (``argv[1]``: the job as JSON), then its measures written
    to ``job.usage``: wall time, and ``getrusage`` of itself and of its reaped workers."""
    import resource

    from simdex.cascade.mine import mine
    from simdex.store import Store

    job = FullJob(**json.loads(sys.argv[1]))
    t = time.perf_counter()
    # opened as plain stores: the benchmark's anchors are a synthetic pool's samples
    run = mine(Store.open(job.robot), Store.open(job.pool), job.out, job.config(),
               index_dir=job.index_dir)
    wall = time.perf_counter() - t
    usage = {"wall_s": wall, "run": {k: run.get(k) for k in
                                     ("time_s", "peak_rss_bytes", "page_faults", "counts")}}
    for who, flag in (("self", resource.RUSAGE_SELF), ("children", resource.RUSAGE_CHILDREN)):
        ru = resource.getrusage(flag)
        usage[who] = {"maxrss_bytes": ru.ru_maxrss * 1024, "minor_faults": ru.ru_minflt,
                      "major_faults": ru.ru_majflt}
    if job.usage:
        from simdex.io import atomic_write_json

        atomic_write_json(Path(job.usage), usage)


def run_full_job(job: FullJob, memory_limit_gib: float | None = None,
                 evict: tuple[Path, ...] = ()) -> dict:
    """Mine ``job`` in a fresh child process (in a memory cgroup when a limit is given);
    returns the child's measures, with ``batches_before`` (finished batches it found) and,
    under a limit, the cgroup's ``cgroup_peak_bytes`` and ``oom_kills``."""
    from simdex.io import read_json

    work = Path(job.out) / "_work"
    before = len(list(work.glob("batch-*.parquet"))) if work.exists() else 0
    Path(job.usage).unlink(missing_ok=True)
    lim = None
    if memory_limit_gib:
        from simdex.bench.memlimit import MemoryLimit

        # only the child inside: this harness's own memory is not the run's
        with MemoryLimit(int(memory_limit_gib * 2**30), evict=list(evict),
                         drop_system_cache=True, join=False) as lim:
            done = subprocess.run(lim.command(child_command(job)))
    else:
        done = subprocess.run(child_command(job))
    if done.returncode != 0 or not Path(job.usage).exists():
        extra = f" ({lim.oom_kills} OOM kills)" if lim is not None else ""
        raise SimdexError(f"{job.out}: the full run's process failed with exit code "
                          f"{done.returncode}{extra}; run the same command again to resume")
    usage = read_json(Path(job.usage))
    usage["batches_before"] = before
    if lim is not None:
        usage.update(cgroup_peak_bytes=lim.peak_bytes, oom_kills=lim.oom_kills,
                     limit_hits=lim.limit_hits)
    return usage


def full_quality(job: FullJob, n_recall: int = 200, n_overlap: int = 50) -> dict:
    """The full run's Stage I measured against exact search, as ``bench mine`` measures it,
    on the run's own index (loaded from ``job.index_dir``) and anchors spread evenly over the
    whole anchor store: pose recall of ``n_recall`` anchors (top ``recall_k``) and the final
    top-10 overlap of the cascade with IVF Stage I against the same cascade with exact Stage I
    for ``n_overlap``. Measured after the run, outside its memory limit."""
    from simdex.bench.mine import _exact_topk, cascade_vs_exact_stage1
    from simdex.cascade.mine import anchor_samples, robot_fingers
    from simdex.cascade.recall import Recall, pose_descriptors, pose_search
    from simdex.store import Store

    pool, robot = Store.open(job.pool, verify=False), Store.open(job.robot, verify=False)
    cfg = job.config()
    rec = Recall(cfg.recall, fingers=robot_fingers(robot), threads=1).build(
        pool, index_dir=job.index_dir)
    a = anchor_samples(robot, job.stride)

    def spread(n: int) -> np.ndarray:
        return a[np.linspace(0, len(a) - 1, min(n, len(a))).astype(int)]

    q = pose_descriptors(robot, spread(n_recall), fingers=rec.fingers)
    k = cfg.recall.pose_k or cfg.recall.recall_k
    got = pose_search(rec.indexes, q, k, cfg.recall.nprobe)[0]
    exact = _exact_topk(pool, rec.indexed, q, k, codes=cfg.recall.codes)
    recall = float(np.mean([len(np.intersect1d(g, e)) / k for g, e in
                            zip(got, exact, strict=True)]))
    return {"recall": recall, "recall_anchors": len(q), "top_k": k,
            "overlap": cascade_vs_exact_stage1(pool, robot, spread(n_overlap), rec),
            "overlap_anchors": min(n_overlap, len(a)), "index_status": rec.index_status}


def run_full(args) -> int:
    """``simdex bench mine --full``: check room, build (or reuse) the stores, mine, report."""
    from simdex.bench import write_section
    from simdex.bench.mine import PAPER_SAMPLES, _stores
    from simdex.cascade.mine import MineConfig

    work = Path(args.work)
    keep = MineConfig().keep
    need_disk, need_mem = estimate(work, args.samples, args.anchor_frames, keep,
                                   args.memory_limit)
    check_room(work, need_disk, need_mem)
    pool, robot, build_s = _stores(work, args.samples, args.anchor_frames, args.workers)
    released = bool(getattr(args, "release_pages", False))
    if released:  # the child inherits it (simdex.cascade.pages)
        os.environ["SIMDEX_RELEASE_POOL_PAGES"] = "1"
    out = work / ("full-released" if released else "full")
    if (out / "run.json").exists() and not (out / "_work").exists():
        shutil.rmtree(out)  # a finished run is measured again; an unfinished one resumes
    job = FullJob(robot=str(robot.path), pool=str(pool.path), out=str(out),
                  index_dir=str(work / "indexes"), batch=args.batch, recall_k=args.recall_k,
                  nprobe=args.nprobe, stride=args.stride, usage=str(work / "full-usage.json"))
    u = run_full_job(job, args.memory_limit, evict=(pool.path, Path(job.index_dir)))
    u["quality"] = full_quality(job, args.exact_queries, args.overlap_anchors)
    body = full_section(u, pool, robot, args, build_s, need_disk, need_mem,
                        _tree_bytes(Path(job.out)))
    print(body)
    if not args.no_write:  # a pool of another size keeps its own section
        name = ("mine-full" if args.samples == PAPER_SAMPLES else
                f"mine-full-{args.samples / 1e6:g}m") + ("-released" if released else "")
        print(f"written to {write_section(name, body)}")
    return 0


def full_section(u: dict, pool, robot, args, build_s: float, need_disk: int, need_mem: int,
                 run_bytes: int) -> str:
    """The ``mine-full`` section from the child's measures ``u`` (:func:`run_full_job`)."""
    from simdex.bench import table
    from simdex.bench.mine import PAPER_SAMPLES, pool_build

    g = 2**30
    paper = args.samples == PAPER_SAMPLES
    run = u["run"]
    st, peaks, faults = run["time_s"], run["peak_rss_bytes"], run.get("page_faults", {})
    n = run["counts"]["anchors"]
    limited = args.memory_limit is not None
    peak = u.get("cgroup_peak_bytes") if limited else max(u["self"]["maxrss_bytes"],
                                                          u["children"]["maxrss_bytes"])
    rows = [
        {"measure": "pool / anchors (every moving sample of the anchor store, stride "
                    f"{args.stride})", "value": f"{pool.n_samples:,} samples / {n:,} anchors "
                                                f"of {robot.n_samples:,}", "target": "",
         "met": ""},
        {"measure": "synthetic pool build (the uninterrupted call that built it, "
                    "`pool_build.json`; else this call's, 0 when reused): time, rate, store "
                    "bytes per sample",
         "value": f"{build_s:,.0f} s"
                  + (f", {pool.n_samples / build_s:,.0f} samples/s" if build_s >= 1 else "")
                  + f", {_tree_bytes(Path(pool.path)) / max(1, pool.n_samples):.1f} B",
         "target": "", "met": ""},
        {"measure": "finished batches found at the start (a resumed run)",
         "value": f"{u['batches_before']:,}", "target": "", "met": ""},
        {"measure": "wall time of the mining process (fresh process, Stage I + II, index "
                    "build or load included; not projected)",
         "value": f"{u['wall_s'] / 60:,.1f} min", "target": "≤ 60 min" if paper else "",
         "met": "" if not paper else "yes" if u["wall_s"] <= 3600 and not u["batches_before"]
                else "no" if u["wall_s"] > 3600 else "resumed"},
    ]
    if not paper:  # all of EgoDex's size: the pool's build counts, and 16 GiB (issue 44)
        built = pool_build(Path(args.work))
        total = build_s + u["wall_s"]
        rows.append({"measure": "pool built, indexed and mined: the pool's build (one "
                                "uninterrupted call) + the mining process",
                     "value": f"{total / 3600:.2f} h" if built else
                              "the pool's build was resumed or reused unrecorded: not measured",
                     "target": "≤ 3 h",
                     "met": "" if not built else "yes" if total <= 3 * 3600 and not
                            u["batches_before"] else "no" if total > 3 * 3600 else "resumed"})
    cap = 8 if paper else 16
    rows.append(
        {"measure": ("peak memory: the cgroup's (anonymous and page cache), OOM kills"
                     if limited else "peak memory: the largest resident set (no cgroup)"),
         "value": f"{peak / g:.2f} GiB" + (f", {u['oom_kills']} OOM kills" if limited else ""),
         "target": f"≤ {cap} GiB", "met": "yes" if peak <= cap * g and not u.get("oom_kills")
                                           else "no"})
    for stage in ("index", "workers", "hub", "recall", "rank"):
        if stage not in st:
            continue
        f = faults.get(stage, {})
        rows.append({"measure": f"stage {stage}: wall, peak resident set, page faults "
                                "(minor / major)",
                     "value": f"{st[stage]:,.1f} s"
                              + (f" ({st[stage] / max(1, n) * 1e3:.2f} ms per anchor)"
                                 if stage in ("recall", "rank") else "")
                              + f", {peaks.get(stage, 0) / g:.2f} GiB, "
                                f"{f.get('minor', 0):,} / {f.get('major', 0):,}",
                     "target": "", "met": ""})
    q = u.get("quality")
    if q:
        rows += [
            {"measure": f"Stage I recall vs exact search ({q['recall_anchors']} anchors spread "
                        f"over the store, top {q['top_k']}; the run's index, after the run)",
             "value": f"{q['recall']:.3f}", "target": "≥ 0.95",
             "met": "yes" if q["recall"] >= 0.95 else "no"},
            {"measure": "cascade with IVF Stage I vs with exact Stage I, final top-10 overlap "
                        f"({q['overlap_anchors']} anchors)", "value": f"{q['overlap']:.3f}",
             "target": "≥ 0.95", "met": "yes" if q["overlap"] >= 0.95 else "no"}]
    rows += [
        {"measure": "page faults of the whole process tree (minor / major; the workers once "
                    "reaped)",
         "value": f"{u['self']['minor_faults'] + u['children']['minor_faults']:,} / "
                  f"{u['self']['major_faults'] + u['children']['major_faults']:,}",
         "target": "", "met": ""},
        {"measure": "estimate checked before the run: disk still to write / memory needed; "
                    "the run directory's measured size",
         "value": f"{need_disk / g:,.1f} / {need_mem / g:,.1f} GiB; {run_bytes / g:,.2f} GiB",
         "target": "", "met": ""},
    ]
    return ("## The full run, measured (`simdex bench mine --full`)\n\n"
            f"Synthetic pool and anchor store from `synth_pool` (built in {build_s:,.0f} s, or "
            "reused); one `mine` call in a fresh process"
            + (f" inside a {args.memory_limit:g} GiB memory cgroup (the mining process and its "
               "workers only, not this harness; the pool's and the index's pages dropped from "
               "the cache first)" if limited else "")
            + f", batches of {args.batch:,}"
            + ("; Stage II's pool pages unmapped after every batch (`--release-pages`, "
               "`simdex.cascade.pages`)" if os.environ.get("SIMDEX_RELEASE_POOL_PAGES") == "1"
               else "")
            + ". A killed run started again resumes from its "
            "finished batches and ends with the same bytes. Per-stage figures are those of "
            "the last process (a resumed run's stages cover only what it mined). "
            f"Load average at the end: {os.getloadavg()[0]:.1f}.\n\n"
            + table(rows, ["measure", "value", "target", "met"]))
