"""``simdex bench shard``: the per-shard figures of the Ray engine, and the sizing they give.

One :class:`simdex.cascade.mine_ray.PoseShard` is built in this process (no Ray, so no transfer
cost is included) over a synthetic pool (``simdex.synth.synth_pool``), once with exact (flat)
pose indexes and once per IVF list count with centroids trained on the driver as
``mine_distributed`` trains them (:func:`simdex.cascade.mine_ray.train_shared`). Measured: store
bytes, the actor's memory and build time, IVF training, pose search per anchor, Stage II
distances per (anchor, candidate) pair, the driver's language lists and ``merge_topk``.

The IVF list counts are chosen so that each list holds as many vectors as a shard's lists do in
a large pool: a pool of ``N`` samples cut into shards of ``S`` has ``ivf_nlist(N)`` lists, so a
1M-sample shard with ``ivf_nlist(N) · 1M / S`` lists scans the same number of vectors per probe
(2048 for 1B samples and 8M-sample shards, 4096 for 10B). The centroid scan
(:meth:`PoseIndex.probe`) grows with the real list count and is measured on its own at that
count (:func:`probe_cost`). :func:`sizing` turns the measured figures into the 1B / 10B sizing of
``docs/scaling.md``.
"""

from __future__ import annotations

import gc
import os
import time
from pathlib import Path

import numpy as np

from simdex.bench import table, write_section

REPO = Path(__file__).resolve().parents[3]


def register(sub) -> None:
    p = sub.add_parser("shard", help="per-shard figures of the Ray engine (one PoseShard, "
                                     "in-process) and the 1B / 10B sizing")
    p.add_argument("--samples", type=int, default=1_000_000, help="synthetic pool samples")
    p.add_argument("--work", default="out/bench/shard",
                   help="working directory (the pool and robot store are reused when present)")
    p.add_argument("--data", default=str(REPO / "data"),
                   help="folder with g1_inspire_pick_bottle/ (the real anchors)")
    p.add_argument("--synthetic-anchors", action="store_true",
                   help="anchors from a second synthetic store instead of the real G1 data")
    p.add_argument("--nlists", default="2048,4096",
                   help="IVF list counts of the 1M-sample shard (comma separated)")
    p.add_argument("--probe-nlists", default="16384,32768",
                   help="list counts whose centroid scan is timed on its own")
    p.add_argument("--batches", default="4096,256", help="anchor batch sizes of the searches")
    p.add_argument("--merge-shards", default="125,1250",
                   help="shard counts of the merge_topk measurement")
    p.add_argument("--k", type=int, default=1000, help="pose_k = recall_k")
    p.add_argument("--nprobe", type=int, default=32, help="IVF lists visited per query")
    p.add_argument("--workers", type=int, default=None,
                   help="processes writing the pool (default: all cores)")
    p.add_argument("--no-write", action="store_true", help="print, do not touch the doc")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the section from <work>/results.json without rerunning")
    p.set_defaults(func=_run)


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in str(s).split(",") if x.strip())


def _mem() -> dict:
    from simdex.cascade.mine import proc_status_bytes

    gc.collect()
    return {"rss": proc_status_bytes("VmRSS"), "anon": proc_status_bytes("RssAnon")}


def _delta(before: dict, after: dict) -> dict:
    return {"rss_bytes": after["rss"] - before["rss"], "anon_bytes": after["anon"] - before["anon"]}


def index_bytes(indexes: dict) -> dict:
    """Bytes of the pose indexes' vectors and ids (and centroids), over the three indexes."""
    vec = sum(int(ix.packed.nbytes) for ix in indexes.values())
    ids = sum(int(ix.ids.nbytes) + int(ix.offsets.nbytes) for ix in indexes.values())
    cen = sum(0 if ix.centroids is None else int(ix.centroids.nbytes) for ix in indexes.values())
    return {"vectors": vec, "ids": ids, "centroids": cen,
            "members": {n: int(ix.ntotal) for n, ix in indexes.items()}}


def pick_anchors(robot, n: int) -> np.ndarray:
    """``n`` anchor sample ids spread evenly over the robot store's non-idle anchors
    (every frame), sorted (repeats only if the store has fewer)."""
    from simdex.cascade.idle import is_idle
    from simdex.cascade.mine import MineConfig, anchor_samples

    a = anchor_samples(robot, 1)
    moving = a[~is_idle(robot.motion[a], MineConfig().idle_thresholds)]
    a = moving if len(moving) else a
    return a[np.linspace(0, len(a) - 1, n).round().astype(np.int64)]


def time_search(shard, queries: np.ndarray, k: int, batch: int) -> tuple[float, np.ndarray]:
    """Seconds per query of ``shard.search`` over ``queries`` in batches of ``batch``, and the
    ids of the first batch."""
    first = None
    t = time.perf_counter()
    for i in range(0, len(queries), batch):
        ids, _ = shard.search(queries[i:i + batch], k)
        first = ids if first is None else first
    return (time.perf_counter() - t) / len(queries), first


def probe_cost(queries: np.ndarray, nlist: int, nprobe: int, seed: int = 0,
               repeats: int = 3) -> float:
    """Seconds per query of :meth:`PoseIndex.probe` over ``nlist`` centroids (random unit
    vectors: the scan's cost does not depend on their values), the best of ``repeats``."""
    from simdex.cascade.pose_index import PoseIndex

    rng = np.random.default_rng(seed)
    c = rng.standard_normal((nlist, queries.shape[1])).astype(np.float32)
    ix = PoseIndex(queries.shape[1], c / np.linalg.norm(c, axis=1, keepdims=True))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        ix.probe(queries, nprobe)
        best = min(best, time.perf_counter() - t)
    return best / len(queries)


def shard_figures(pool: str, n_samples: int, centroids: dict, nprobe: int, normalize: bool,
                  idle: tuple, queries: np.ndarray, batches: tuple[int, ...], k: int,
                  stage2: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Build one :class:`PoseShard` over pool samples ``0 … n_samples-1`` in this process and
    measure it: memory before and after the build (and the peak), build seconds, the indexes'
    bytes, the seconds per query of ``shard.search`` per batch size and, with ``stage2`` (the
    anchors' Stage II features ``(a, 2, 603)`` and validity ``(a,)``), the Stage II distances
    to the top ``k`` of the first ``a`` queries."""
    from simdex.cascade.mine import proc_status_bytes
    from simdex.cascade.mine_ray import PoseShard, ShardSpec

    spec = ShardSpec(pool, 0, n_samples, True, centroids, nprobe, normalize, 1, None, idle,
                     "float16")
    before = _mem()
    shard = PoseShard(spec)
    out = {"build_s": shard.build_s, **_delta(before, _mem()),
           "peak_bytes": proc_status_bytes("VmHWM") - before["rss"],
           **index_bytes(shard.indexes), "search_s": {}, "stage2": None}
    first = None
    for b in batches:
        per_q, ids = time_search(shard, queries, k, b)
        out["search_s"][str(b)] = per_q
        if b == min(batches):
            first = ids
    if stage2 is not None:
        a_flat, a_valid = stage2
        anchor_of, col = np.nonzero(first[:len(a_flat)] >= 0)
        cand = first[anchor_of, col]
        t = time.perf_counter()
        d = shard.distances([a_flat], a_valid, anchor_of, cand)
        s2 = time.perf_counter() - t
        assert d.shape == (1, 4, len(cand)) and np.isfinite(d).any()
        out["stage2"] = {"pairs": int(len(cand)), "anchors": int(len(a_flat)), "s": s2,
                         "unique": int(len(np.unique(cand)))}
    return out


def merge_cost(shards: int, k: int, anchors: int, seed: int = 0, repeats: int = 3) -> float:
    """Seconds per anchor of :func:`merge_topk` of ``shards`` lists of ``k`` (random scores,
    each list sorted as a shard returns it), the best of ``repeats``."""
    from simdex.cascade.mine_ray import merge_topk

    rng = np.random.default_rng(seed)
    parts = []
    for s in range(shards):
        sc = -np.sort(-rng.random((anchors, k)), axis=1)
        parts.append((s * k + np.arange(k)[None, :].repeat(anchors, 0), sc))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = merge_topk(parts, k)
        best = min(best, time.perf_counter() - t)
    assert out.shape == (anchors, k) and (out >= 0).all()
    return best / anchors


def bench_shard(work: Path, samples: int = 1_000_000, robot=None, data: Path | None = None,
                nlists: tuple[int, ...] = (2048, 4096),
                probe_nlists: tuple[int, ...] = (16384, 32768),
                batches: tuple[int, ...] = (4096, 256), merge_shards: tuple[int, ...] = (125, 1250),
                k: int = 1000, nprobe: int = 32, workers: int | None = None,
                merge_anchors: int = 16) -> dict:
    """Measure one pose shard over a synthetic pool of ``samples`` (written into ``work/pool``,
    reused when present); returns the figures.

    ``robot``: the anchors' store; None imports the real G1 + Inspire data of ``data``
    (``work/robot``, reused). The searches use ``max(batches)`` anchors; the Stage II pairs are
    the IVF top ``k`` of the first batch of ``min(batches)`` anchors, at time scale 1.
    """
    from threadpoolctl import threadpool_limits

    from simdex.cascade.mine import MineConfig, pool_include
    from simdex.cascade.mine_ray import train_shared
    from simdex.cascade.ranking import motion_features
    from simdex.cascade.recall import PARTS, Recall, RecallConfig, pose_descriptors, query_hands
    from simdex.pool import Pool
    from simdex.synth import SynthConfig, synth_pool

    work = Path(work)
    load0 = os.getloadavg()
    t = time.perf_counter()
    pool = synth_pool(work / "pool", samples, SynthConfig(seed=0), workers=workers)
    pool_s = time.perf_counter() - t
    if robot is None:
        from simdex.robot import RobotStore

        src = Path(data or REPO / "data") / "g1_inspire_pick_bottle"
        # resumes (a no-op once complete), so the import is reused
        robot = RobotStore.import_dataset(src, "g1_inspire", work / "robot", workers=workers)
        anchor_source = ("real G1 + Inspire anchors (`data/g1_inspire_pick_bottle`, spread "
                         "evenly over its non-idle samples)")
    else:
        anchor_source = f"anchors from the store {Path(robot.path).name} (spread evenly)"
    pool = Pool.open(pool.path)
    store_bytes = sum(f.stat().st_size for f in pool.path.rglob("*") if f.is_file())
    cfg = MineConfig()
    res: dict = {"samples": int(pool.n_samples), "pool_s": pool_s, "store_bytes": store_bytes,
                 "k": k, "nprobe": nprobe, "robot": str(robot.path),
                 "robot_samples": int(robot.n_samples), "anchor_source": anchor_source,
                 "load_start": load0[0]}

    # the driver: language lists and their seeded tie order (as mine_distributed builds them)
    m0 = _mem()
    t = time.perf_counter()
    lang = Recall(RecallConfig(use_pose=False, use_language=True)).build(
        pool, include=pool_include(pool, cfg))
    lang_s = time.perf_counter() - t
    arrays = (lang.indexed, lang._by_instr, lang._instr_counts, lang._instr_first,
              lang._sample_instr, lang._tie)
    res["language"] = {"s": lang_s, **_delta(m0, _mem()),
                       "array_bytes": int(sum(a.nbytes for a in arrays)),
                       "indexed": int(len(lang.indexed))}
    indexed = lang.indexed
    del arrays

    q_ids = pick_anchors(robot, max(batches))
    queries = pose_descriptors(robot, q_ids)
    hands = query_hands(queries)
    res["anchors"] = {"n": int(len(q_ids)), "bimanual": int((hands == 3).sum()),
                      "one_hand": int((hands != 3).sum())}

    anchors2 = q_ids[:min(batches)]
    f = motion_features(robot, anchors2, cfg.normalize_fingers, time_scale=1.0)
    idle = tuple(cfg.idle_thresholds)

    def actor(centroids: dict, stage2: bool) -> dict:
        # a fresh process, as a Ray actor is: its memory is the shard's alone
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
            return ex.submit(shard_figures, str(pool.path.resolve()), pool.n_samples, centroids,
                             nprobe, cfg.normalize_fingers, idle, queries, batches, k,
                             (np.asarray(f.flat), np.asarray(f.valid)) if stage2 else None
                             ).result()

    runs = [{"kind": "flat", "nlist": 1, "train_s": 0.0,
             **actor({name: None for name, _, _ in PARTS}, False)}]
    stage2 = None
    for nl in nlists:
        t = time.perf_counter()
        centroids, kind = train_shared(pool, indexed, RecallConfig(exact_max=0, nlist=nl))
        train_s = time.perf_counter() - t
        run = actor(centroids, stage2 is None)  # Stage II on the first IVF shard's candidates
        stage2 = run.pop("stage2") or stage2
        with threadpool_limits(1):
            run["probe_s"] = probe_cost(queries, nl, nprobe)
        runs.append({"kind": kind, "nlist": nl, "train_s": train_s, **run})
    res["runs"], res["stage2"] = runs, stage2
    with threadpool_limits(1):  # the driver's and actors' single thread
        res["probe_s"] = {str(n): probe_cost(queries, n, nprobe) for n in probe_nlists}
        res["merge_s"] = {str(s): merge_cost(s, k, max(4, merge_anchors * 125 // max(s, 125)))
                          for s in merge_shards}
    # the share of each index's members in the pool, for the sizing
    res["members"] = runs[0]["members"]
    res["load_end"] = os.getloadavg()[0]
    return res


def sizing(res: dict, pool_samples: float, shard_samples: float = 8e6, anchors: int = 100_000,
           batch: int | None = None) -> dict:
    """The sizing of ``docs/scaling.md`` for a pool of ``pool_samples``, derived from
    :func:`bench_shard`'s figures.

    Memory, store and build scale with the measured per-million rates. The pose search of one
    shard is the scan of the measured IVF run whose lists are nearest in size to the shard's
    (``ivf_nlist`` of the pool's bimanual samples), scaled by the ratio of list sizes, plus
    the centroid scan at the pool's list count (measured, or linear in it).
    """
    from simdex.cascade.recall import ivf_nlist

    per_m = 1e6 / res["samples"]
    shards = int(np.ceil(pool_samples / shard_samples))
    both = res["members"]["both"] / res["samples"]
    nlist = ivf_nlist(int(both * pool_samples))
    scale = shard_samples / res["samples"]
    ivfs = [r for r in res["runs"] if r["kind"] != "flat"]
    ivf = min(ivfs, key=lambda r: abs(np.log(r["nlist"] * scale / nlist)))
    batch = str(batch or max(int(b) for b in ivf["search_s"]))
    lists_equal = ivf["nlist"] * scale  # the pool's list count at which list sizes agree
    # vectors per probed list: the shard's over the measured run's
    scan = (ivf["search_s"][batch] - ivf["probe_s"]) * lists_equal / nlist
    probe = res["probe_s"].get(str(nlist))
    if probe is None:  # linear in the list count
        n0, p0 = max((int(n), p) for n, p in res["probe_s"].items())
        probe = p0 * nlist / n0
    search = scan + probe
    # k-means costs (training vectors × lists) per iteration: from the largest measured run
    from simdex.cascade.recall import RecallConfig

    big = max(ivfs, key=lambda r: r["nlist"])
    size = lambda n: max(RecallConfig().train_size, 39 * n)  # noqa: E731 (ivf_plan's rule)
    train = big["train_s"] * size(nlist) * nlist / (size(big["nlist"]) * big["nlist"])
    lists_bytes = anchors * shards * res["k"] * 16
    merge = res["merge_s"].get(str(shards))
    return {
        "shards": shards, "nlist": nlist, "ivf_run": ivf["nlist"],
        "lists_equal": lists_equal, "scan_per_anchor_s": scan,
        "actor_anon_bytes": ivf["anon_bytes"] * per_m * pool_samples / 1e6,
        "actor_index_bytes": (ivf["vectors"] + ivf["ids"]) * per_m * pool_samples / 1e6,
        "store_bytes": res["store_bytes"] * per_m * pool_samples / 1e6,
        "actor_build_s": ivf["build_s"] * scale,
        "search_per_anchor_s": search, "probe_per_anchor_s": probe,
        "search_wall_s": search * anchors,
        "traffic_bytes": lists_bytes,
        "merge_s": None if merge is None else merge * anchors,
        "stage2_s": res["stage2"]["s"] / res["stage2"]["pairs"] * anchors * res["k"],
        "language_bytes": res["language"]["array_bytes"] * per_m * pool_samples / 1e6,
        "language_s": res["language"]["s"] * per_m * pool_samples / 1e6,
        "train_s": train,
    }


def markdown(r: dict) -> str:
    mb = 1e6
    per_m = 1e6 / r["samples"]
    flat = r["runs"][0]
    b_hi, b_lo = (str(b) for b in sorted((int(x) for x in flat["search_s"]), reverse=True)[:2])
    rows = [{"figure": "store on disk", "per million pool samples":
             f"{r['store_bytes'] * per_m / mb:,.0f} MB", "note": "bytes of the pool directory"}]
    for run in r["runs"]:
        name = "flat" if run["kind"] == "flat" else f"IVF{run['nlist']}"
        rows.append({"figure": f"actor memory, {name}",
                     "per million pool samples":
                         f"{run['anon_bytes'] * per_m / mb:,.0f} MB anonymous, "
                         f"{run['rss_bytes'] * per_m / mb:,.0f} MB VmRSS",
                     "note": f"growth of the actor process over the build, peak "
                             f"{run['peak_bytes'] * per_m / mb:,.0f} MB; index arrays "
                             f"{(run['vectors'] + run['ids']) * per_m / mb:,.0f} MB "
                             f"(float16 vectors {run['vectors'] * per_m / mb:,.0f} MB, ids and "
                             "offsets the rest); VmRSS also counts the pool pages read"})
        rows.append({"figure": f"actor build, {name}",
                     "per million pool samples": f"{run['build_s'] * per_m:.1f} s",
                     "note": "`PoseShard(...)`: open, descriptors, " +
                             ("three exact indexes" if run["kind"] == "flat"
                              else "assignment to the shared centroids")})
        if run["kind"] != "flat":
            rows.append({"figure": f"IVF training, {name} (driver, once per run)",
                         "per million pool samples": f"{run['train_s']:.1f} s (not per million)",
                         "note": "`train_shared`: three indexes, 200,000 training vectors each"})
        for b in (b_hi, b_lo):
            extra = "" if run["kind"] == "flat" else f", nprobe {r['nprobe']}"
            rows.append({"figure": f"pose search, {name}{extra}, batch {int(b):,}",
                         "per million pool samples":
                             f"{run['search_s'][b] * 1e3:.2f} ms per anchor",
                         "note": "`PoseShard.search`, threads 1, exact re-scoring included" +
                                 ("" if run["kind"] == "flat" else
                                  f"; of it the centroid scan {run['probe_s'] * 1e3:.3f} ms")})
    for n, s in r["probe_s"].items():
        rows.append({"figure": f"centroid scan alone, {int(n):,} lists, batch {int(b_hi):,}",
                     "per million pool samples": f"{s * 1e3:.2f} ms per anchor",
                     "note": "`PoseIndex.probe` (independent of the shard's size)"})
    s2 = r["stage2"]
    rows.append({"figure": "Stage II distances",
                 "per million pool samples":
                     f"{s2['s'] / s2['pairs'] * 1e6:.1f} µs per (anchor, candidate) pair",
                 "note": f"`PoseShard.distances` of {s2['pairs']:,} pairs ({s2['anchors']} "
                         f"anchors, {s2['unique']:,} distinct samples) in {s2['s']:.2f} s, "
                         "features included; one time scale"})
    lg = r["language"]
    rows.append({"figure": "driver language lists and tie order",
                 "per million pool samples":
                     f"{lg['array_bytes'] * per_m / mb:,.0f} MB arrays, {lg['s'] * per_m:.2f} s",
                 "note": f"`Recall(use_pose=False).build`; VmRSS +{lg['rss_bytes'] / mb:,.0f} MB"})
    for s, v in r["merge_s"].items():
        rows.append({"figure": f"`merge_topk` of {int(s):,} lists of {r['k']:,}",
                     "per million pool samples": f"{v * 1e3:.1f} ms per anchor",
                     "note": "driver, random scores (not per million)"})
    a = r["anchors"]
    anchors = r["anchor_source"]
    unsearched = ("; the one-hand indexes are built but these anchors do not search them"
                  if not a["one_hand"] else "")
    size_rows = []
    for n in (1e9, 1e10):
        z = sizing(r, n)
        size_rows.append({"pool": f"{n / 1e9:.0f}B", "shards of 8M": z["shards"],
                          "IVF lists": f"{z['nlist']:,} (scan from IVF{z['ivf_run']})",
                          "actor memory (anonymous)": f"{z['actor_anon_bytes'] / 1e9:,.0f} GB",
                          "store": f"{z['store_bytes'] / 1e9:,.0f} GB",
                          "actor build": f"{z['actor_build_s']:.0f} s",
                          "pose search / anchor / shard":
                              f"{z['search_per_anchor_s'] * 1e3:.2f} ms",
                          "driver merge, 100K anchors":
                              "" if z["merge_s"] is None else f"{z['merge_s'] / 60:.1f} min",
                          "driver language lists": f"{z['language_bytes'] / 1e9:,.0f} GB, "
                                                   f"{z['language_s'] / 60:.0f} min",
                          "IVF training": f"{z['train_s'] / 60:.0f} min"})
    return (
        "## One Ray pose shard, measured without Ray (`simdex bench shard`)\n\n"
        f"One `PoseShard` (`simdex.cascade.mine_ray`) built in a fresh process of its own, no Ray, "
        f"over a "
        f"{r['samples']:,}-sample synthetic pool (`simdex.synth.synth_pool`, seed 0); three "
        f"pose indexes (both hands 30-D: {r['members']['both']:,} samples, left 15-D: "
        f"{r['members']['left']:,}, right 15-D: {r['members']['right']:,}), float16 codes, "
        f"one BLAS thread; IVF centroids trained on the driver (`train_shared`) and shared. "
        f"Anchors: {a['n']:,} {anchors} ({a['bimanual']:,} bimanual, {a['one_hand']:,} one "
        f"hand{unsearched}); "
        f"`pose_k` = {r['k']:,}. The IVF list counts give each list as many vectors as "
        "a shard of 8M samples has in a 1B (2,048 → 16,384 lists) and a 10B (4,096 → 32,768) "
        "pool; the centroid scan at the real list counts is timed alone. "
        f"Load average {r['load_start']:.1f} at the start, {r['load_end']:.1f} at the end: "
        "other jobs shared the 2 cores, so the times are inflated.\n\n"
        + table(rows, ["figure", "per million pool samples", "note"])
        + "\n\nDerived (`simdex.bench.shard.sizing`: 8M-sample shards, 100,000 anchors, "
          "batches of 4,096; per-shard pose search = the scan of the IVF run with lists of "
          "the shard's size (its search less its centroid scan) plus the centroid scan at the "
          "pool's list count; IVF training scaled by training vectors × lists from the "
          "largest measured run; the rest per million samples or per anchor):\n\n"
        + table(size_rows))


def _run(args) -> int:
    import json
    import shlex
    import sys

    work = Path(args.work)
    results = work / "results.json"
    if args.report_only:
        r = json.loads(results.read_text())
        body = markdown(r)
        print(body)
        if not args.no_write:
            cmd = r.get("command", f"simdex bench shard --work {args.work}")
            print(f"written to {write_section('shard', body, command=cmd)}")
        return 0
    robot = None
    if args.synthetic_anchors:
        from simdex.store import Store
        from simdex.synth import SynthConfig, synth_pool

        robot = Store.open(synth_pool(work / "synth_anchors", 40_000, SynthConfig(seed=1),
                                      workers=args.workers).path)
    r = bench_shard(work, args.samples, robot, Path(args.data), _ints(args.nlists),
                    _ints(args.probe_nlists), _ints(args.batches), _ints(args.merge_shards),
                    args.k, args.nprobe, args.workers)
    r["command"] = "simdex " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    results.write_text(json.dumps(r, indent=1, default=str))
    body = markdown(r)
    print(body)
    if not args.no_write:
        print(f"written to {write_section('shard', body, command=r['command'])}")
    return 0
