"""``simdex bench mined --hubs``: where the hubs of the real G1 runs come from, and the hub-aware
Stage II variants side by side (issue 43).

The real G1 + Inspire anchors, aligned to each pool, mined motion only (``--no-language``),
Stages I and II, without the hub cap (``max_anchor_share`` None), against the bundled pool and
two pools that leave one of its episodes out. Per run: the largest share of the anchors whose
final top 10 holds one window, the k-occurrence skewness, the pigeonhole floor that share
cannot go below (an episode listed by a share ``f`` of the anchors with ``n`` windows puts one
of them in at least ``f / n``), and the pick-and-place share of the mined subset against the
pool's moving windows. Anchors of even G1 episodes are the dev half, odd ones the test half.
For the plain run's top hubs: which Stage II components rank them high, their motion energy
against the pool's, and whether they start before their episode's hands settle.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from simdex.bench import table, write_section

PICK = ("basic_pick_place", "Vertical Pick & Place")
LEAVE_OUT = ("vertical_pick_place/49.hdf5", "add_remove_lid/1.hdf5")
VARIANTS = (("plain rank sum", {}), ("CSLS local scaling (k 10)", {"hub": "csls"}),
            ("mutual proximity (k 10)", {"hub": "mp"}),
            ("relative distances", {"relative_distances": True}),
            ("episode starts left out", {"skip_episode_starts": True}),
            ("relative + starts left out", {"relative_distances": True,
                                            "skip_episode_starts": True}),
            ("finger motion", {"finger_motion": True}),
            ("relative + starts left out + finger motion", {"relative_distances": True,
                                                            "skip_episode_starts": True,
                                                            "finger_motion": True}))
LEAVE_OUT_VARIANTS = ("plain rank sum", "relative + starts left out", "finger motion",
                      "relative + starts left out + finger motion")
QUALITY_VARIANTS = ("plain rank sum", "relative distances", "relative + starts left out",
                    "finger motion", "relative + starts left out + finger motion")
"""The variants also scored for retrieval quality (:func:`quality`): the real leave-one-out
top-1 and the synthetic p@1 / p@10 that a hub-free default must not lose."""
SYNTH_PER_SKILL = 30
SYNTH_ROBOT_EPISODES = 4


def _pool_root(data: Path, work: Path, leave: str | None) -> Path:
    src = data / "egodex_sample"
    if leave is None:
        return src
    root = work / f"root_{leave.replace('/', '_').removesuffix('.hdf5')}"
    shutil.rmtree(root, ignore_errors=True)
    for f in sorted(src.rglob("*")):
        if f.is_file() and f.relative_to(src).with_suffix(".hdf5").as_posix() != leave:
            (root / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (root / f.relative_to(src)).symlink_to(f.resolve())
    return root


def _lists(out: Path, pool) -> dict:
    from simdex.cascade.run import Run

    run = Run.open(out)
    c = {k: run.candidates.column(k).to_numpy(zero_copy_only=False)
         for k in ("stage", "rank", "episode", "start_frame", "anchor_episode", "anchor_frame",
                   "r_tr", "r_rot", "r_fg", "r_ee")}
    final = c["stage"] == run.info["config"]["stages"][-1]
    c = {k: v[final] for k, v in c.items()}
    c["sample"] = pool.sample_id(c["episode"], c["start_frame"])
    c["anchor"] = c["anchor_episode"].astype(np.int64) * 1_000_000 + c["anchor_frame"]
    return {"c": c, "mined": run.mined.column("task").to_pylist(), "info": run.info}


def _hub_stats(c: dict, sel: np.ndarray, pool, moving: np.ndarray) -> dict:
    top = sel & (c["rank"] <= 10)
    n_a = len(np.unique(c["anchor"][sel]))
    u, n = np.unique(c["sample"][top], return_counts=True)
    from simdex.cascade.hubs import hubness

    h = hubness(c["sample"][top], pool.n_samples, n_a)
    ep = np.asarray(pool.sample_episode)
    windows = np.bincount(ep[moving], minlength=pool.n_episodes)  # what an episode can offer
    floor = 0.0
    for e in np.unique(ep[u]):
        listed = len(np.unique(c["anchor"][top & (ep[c["sample"]] == e)]))
        floor = max(floor, listed / n_a / max(int(windows[e]), 1))
    return {"max_share": float(n.max() / n_a), "skewness": h["skewness"], "floor": floor,
            "top": [int(x) for x in u[np.argsort(-n, kind="stable")][:5]],
            "top_share": [float(x) / n_a for x in np.sort(n)[::-1][:5]]}


def _pick(mined: list[str]) -> float:
    return float(np.mean([t in PICK for t in mined])) if mined else float("nan")


def hub_study(data: Path, work: Path, workers: int | None = None) -> dict:
    """Mine every variant on every pool; returns the results (also ``hubs.json`` in ``work``)."""
    from simdex.cascade.idle import episode_start, is_idle, settle_frames
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.pool import Pool
    from simdex.robot import RobotStore
    from simdex.robot.align import align

    base = MineConfig(stages=("recall", "rank"), recall=RecallConfig(use_language=False),
                      max_anchor_share=None)
    robot0 = RobotStore.import_dataset(data / "g1_inspire_pick_bottle", "g1_inspire",
                                       work / "robot", workers=workers)
    res = {"pools": {}, "diagnosis": None}
    for leave in (None,) + LEAVE_OUT:
        key = "bundled" if leave is None else f"without {leave.removesuffix('.hdf5')}"
        slug = "bundled" if leave is None else leave.replace("/", "_").removesuffix(".hdf5")
        pool = Pool.build(_pool_root(data, work, leave), work / f"pool_{slug}", workers=workers)
        rpath = work / f"robot_{slug}"
        if not (rpath / "manifest.json").exists():
            shutil.copytree(robot0.path, rpath)
        robot = RobotStore.open(rpath)
        align(robot, pool, reuse=True)
        robot = RobotStore.open(rpath)
        moving = ~is_idle(pool.motion) & (np.asarray(pool.sample_valid) > 0)
        pool_pick = float(np.isin(pool.column("task")[pool.sample_episode[moving]], PICK).mean())
        rows = {}
        for name, kw in VARIANTS:
            if leave is not None and name not in LEAVE_OUT_VARIANTS:
                continue
            out = work / "runs" / slug / _vslug(name)
            t = time.perf_counter()
            info = mine(robot, pool, out, replace(base, **kw))
            wall = time.perf_counter() - t
            got = _lists(out, pool)
            c = got["c"]
            dev = (c["anchor_episode"] % 2) == 0
            rows[name] = {"all": _hub_stats(c, np.ones(len(dev), bool), pool, moving),
                          "dev": _hub_stats(c, dev, pool, moving),
                          "test": _hub_stats(c, ~dev, pool, moving),
                          "pick": _pick(got["mined"]), "mined": len(got["mined"]),
                          "wall_s": wall, "correction": info["hubness"].get("correction")}
            if leave is None and name == VARIANTS[0][0]:
                res["diagnosis"] = _diagnose(c, pool, rows[name]["all"]["top"],
                                             settle_frames(pool), episode_start(pool), moving)
        res["pools"][key] = {"rows": rows, "pool_pick": pool_pick, "episodes": pool.n_episodes,
                             "samples": pool.n_samples,
                             "anchors": len(np.unique(c["anchor"]))}
    (work / "hubs.json").write_text(json.dumps(res, indent=1, default=str))
    return res


def _variant_config(name: str, kind: str, pool, workers: int | None):
    """A retrieval configuration (``kind``, :data:`simdex.bench.runs.CONFIGS`) with variant
    ``name``'s Stage II settings, its Stage I list no longer than the pool."""
    from simdex.bench.runs import RetrievalConfig, mine_config

    m = mine_config(kind, RetrievalConfig(workers=workers or 1))
    return replace(m, recall=replace(m.recall, recall_k=min(m.recall.recall_k, pool.n_samples)),
                   **dict(VARIANTS)[name])


def _vslug(name: str) -> str:
    return "_".join(w for w in name.replace("(", "").replace(")", "").split() if w != "+")


def quality(work: Path, workers: int | None = None,
            variants: tuple[str, ...] = QUALITY_VARIANTS) -> dict:
    """What each variant costs in retrieval quality, in the designs the targets name.

    - Real leave-one-out (:mod:`simdex.bench.real`'s design): every bundled real episode
      retargeted onto the Shadow hand; for each whose task has another episode, a pool of the
      others, mined ``recall + rank`` (pose and language); top-1 same-task over the left-out
      episodes' anchors. Dev = the left-out episodes of even order, test = odd.
    - Synthetic (``bench retrieval``'s world, smaller): a pool of :data:`SYNTH_PER_SKILL`
      synthetic episodes per skill and the real ones, :data:`SYNTH_ROBOT_EPISODES` Shadow-hand
      episodes per target skill; p@1 and p@10, pose only and with language.
    """
    from simdex.bench import data as bd
    from simdex.bench import real
    from simdex.bench.runs import run_config, slug
    from simdex.cascade.run import Run

    work.mkdir(parents=True, exist_ok=True)
    cache = work / "flow_cache"
    robot, files, ep_path, truth, counts = real.loo_inputs(work / "loo")
    hits = {v: {"dev": [], "test": []} for v in variants}
    left = real.loo_pools(work / "loo", files, ep_path, truth, counts, workers or 1)
    for order, (e, _, pool, task, key) in enumerate(left):
        half = "dev" if order % 2 == 0 else "test"
        for v in variants:
            out = work / "loo" / "runs" / key / _vslug(v)
            run_config(robot, pool, out, _variant_config(v, "recall + rank", pool, workers),
                       cache)
            hits[v][half] += real.top1_hits(out, "rank", e, task, truth)
    loo = {v: {"all": float(np.mean(h["dev"] + h["test"])), "dev": float(np.mean(h["dev"])),
               "test": float(np.mean(h["test"])), "anchors": len(h["dev"]) + len(h["test"])}
           for v, h in hits.items()}
    sw = work / "synth"
    pool = bd.human_pool(sw, SYNTH_PER_SKILL, 0, (90, 150), workers or 1, video=False)
    srobot = bd.robot_store(sw, "robot", bd.TARGETS, SYNTH_ROBOT_EPISODES, 1, video=False)
    task, struth = np.asarray(pool.column("task")), bd.robot_truth(srobot)
    synth = {}
    for v in variants:
        synth[v] = {}
        for kind in ("pose: recall + rank", "recall + rank"):
            out = sw / "runs" / slug(kind) / _vslug(v)
            run_config(srobot, pool, out, _variant_config(v, kind, pool, workers), cache)
            p = bd.precision_at(bd.stage_lists(Run.open(out).candidates, "rank"), task,
                                struth, ks=(1, 10))
            synth[v][kind] = {"p@1": p[1], "p@10": p[10]}
    res = {"loo": loo, "synth": synth,
           "synth_pool": {"episodes": pool.n_episodes, "samples": pool.n_samples},
           "synth_robot": {"episodes": srobot.n_episodes}}
    (work / "quality.json").write_text(json.dumps(res, indent=1))
    return res


def quality_markdown(q: dict) -> str:
    """The quality table: leave-one-out top-1 and synthetic p@k per variant, and what each
    loses against the plain rank sum."""
    base = q["synth"]["plain rank sum"]
    rows = []
    for v, r in q["loo"].items():
        s = q["synth"][v]
        row = {"Stage II": v, "real LOO top-1 (dev / test)":
               f"{r['all']:.3f} ({r['dev']:.3f} / {r['test']:.3f})"}
        for kind in ("pose: recall + rank", "recall + rank"):
            d1 = s[kind]["p@1"] - base[kind]["p@1"]
            d10 = s[kind]["p@10"] - base[kind]["p@10"]
            row[f"synthetic {kind}: p@1 / p@10"] = (f"{s[kind]['p@1']:.3f} / "
                                                     f"{s[kind]['p@10']:.3f} ({d1:+.3f} / "
                                                     f"{d10:+.3f})")
        rows.append(row)
    n = next(iter(q["loo"].values()))["anchors"]
    return ("**Retrieval quality of the variants** (`simdex.bench.mined_hubs.quality`). Real "
            f"leave-one-out top-1 same-task over {n} anchors of the left-out real episodes "
            "(`recall + rank`, pose and language; dev = left-out episodes of even order, test "
            "= odd; target ≥ 0.75). Synthetic p@1 / p@10 on a pool of "
            f"{q['synth_pool']['episodes']} episodes ({SYNTH_PER_SKILL} synthetic per skill "
            f"and the real ones) for {q['synth_robot']['episodes']} Shadow-hand episodes, "
            "against the plain rank sum in brackets (target: within 0.01):\n\n" + table(rows))


def _diagnose(c: dict, pool, top: list[int], settle: np.ndarray, start: np.ndarray,
              moving: np.ndarray) -> dict:
    """The plain run's top hubs: component ranks, motion energy, episode-start position."""
    mot = np.asarray(pool.motion)
    first = c["rank"] == 1
    med_first = {k: float(np.median(c[k][first])) for k in ("r_tr", "r_rot", "r_fg", "r_ee")}
    hubs = []
    for s in top:
        e = int(pool.sample_episode[s])
        r = c["sample"] == s
        hubs.append({"sample": s, "task": str(pool.column("task")[e]),
                     "start frame / settle / frames": f"{int(pool.sample_frame(np.array([s]))[0])}"
                     f" / {int(settle[e])} / {int(pool.column('n_frames')[e])}",
                     "episode start": bool(start[s]),
                     "episode windows": int(pool.column("n_samples")[e]),
                     "wrist speed pct": float((mot[moving, 0] < mot[s, 0]).mean()),
                     "rotation pct": float((mot[moving, 1] < mot[s, 1]).mean()),
                     "fingertip pct": float((mot[moving, 2] < mot[s, 2]).mean()),
                     **{f"median {k}": float(np.median(c[k][r])) for k in
                        ("r_tr", "r_rot", "r_fg", "r_ee")}})
    top10 = c["rank"] <= 10
    slow = mot[:, 0] < np.median(mot[moving, 0])
    return {"hubs": hubs, "rank1_median": med_first,
            "start_share_pool": float(start[moving].mean()),
            "start_share_top10": float(start[c["sample"][top10]].mean()),
            "slow_share_top10": float(slow[c["sample"][top10]].mean())}


def hub_markdown(res: dict) -> str:
    d = res["diagnosis"]
    rows = []
    for pool, p in res["pools"].items():
        for name, r in p["rows"].items():
            a = r["all"]
            rows.append({"pool": pool, "Stage II": name,
                         "largest share, top 10 (dev / test)":
                             f"{a['max_share']:.1%} ({r['dev']['max_share']:.1%} / "
                             f"{r['test']['max_share']:.1%})",
                         "pigeonhole floor": f"{a['floor']:.1%}",
                         "skewness": a["skewness"],
                         "next hubs": ", ".join(f"{x:.0%}" for x in a["top_share"][1:4]),
                         "pick share of mined / pool": f"{r['pick']:.2f} / {p['pool_pick']:.2f}"
                                                       f" ({r['pick'] / p['pool_pick']:.2f}x)",
                         "mine s": r["wall_s"]})
    hub_rows = d["hubs"]
    m = d["rank1_median"]
    return (
        "### Hub-free rankings (`simdex bench mined --hubs`, issue 43)\n\n"
        "Real G1 anchors aligned to each pool, motion only, Stages I and II, no hub cap; "
        "dev = anchors of even G1 episodes, test = odd. The pigeonhole floor: an episode with "
        "few windows that most anchors list forces one of them into a large share.\n\n"
        + table(rows) + "\n\n"
        "**The plain run's top hubs** (bundled pool; component ranks are among all "
        "(candidate, time scale) pairs, the median over the anchors that list the hub; "
        "percentiles against the pool's moving windows):\n\n" + table(hub_rows) + "\n\n"
        f"Median component ranks of every anchor's rank-1 candidate: tr {m['r_tr']:.0f}, rot "
        f"{m['r_rot']:.0f}, fg {m['r_fg']:.0f}, ee {m['r_ee']:.0f}. Episode-start windows "
        f"(before the hands settle, `simdex.cascade.idle.settle_frames`) are "
        f"{d['start_share_pool']:.1%} of the pool's moving windows and "
        f"{d['start_share_top10']:.1%} of the plain top-10 entries; windows slower than the "
        f"pool's median wrist speed are {d['slow_share_top10']:.1%} of them.")


def run_cli(args) -> int:
    data, work = Path(args.data), Path(args.work) / "hubs"
    res = hub_study(data, work, args.workers)
    body = hub_markdown(res) + "\n\n" + quality_markdown(quality(work / "quality",
                                                                 args.workers))
    print(body)
    if not args.no_write:
        print(f"written to {write_section('mined-hubs', body)}")
    return 0
