"""``simdex bench stage3``: does Stage III verify? Flow descriptors and fusion side by side.

Descriptor variants (:data:`DESCRIPTORS`, :class:`simdex.cascade.flow.FlowConfig`): camera
motion removed by the median vector (the default) or by a homography; flow weighted around the
projected hands (``hands``: EgoDex's joints through its camera, the rendered robot's through the
camera it was drawn with; the G1 head camera's pose is unknown, so its clips keep the whole
frame); a temporal pyramid (whole window, halves, quarters); and combinations.

Three measurements, one run:

1. **Flow alone on real clips** (:func:`real_flow`): every window (every 30th frame) of the G1
   head-camera clips against every window (every 5th frame) of the bundled EgoDex clips; the
   share of G1 windows whose nearest EgoDex windows come from a pick-and-place task, against
   that share among the EgoDex windows (chance). The bundled sample has no two EgoDex episodes
   of one task that both have video, so EgoDex-to-EgoDex same-task retrieval cannot be measured.
2. **Synthetic renders** (the robustness benchmark's pool and clean Shadow-hand store,
   :mod:`simdex.bench.robustness`, and the same store with a wrong wrist site, 4 cm along x),
   motion only: flow alone (``rerank_weight`` 1e6 reorders each anchor's Stage II top 30) and
   Stage III fused with Stage II's rank at weights 1, 0.25 and 0.05 (the default), at
   ``rerank_k`` 30 and, for weights 0.25 and 1, 200. Precision of the anchor's skill at 1 and
   10 after Stage II and after Stage III, from the same run.
3. **Real leave-one-out** (:func:`real_loo`, the episodes of ``bench retrieval``'s real table):
   top-1 same-task after Stage II and after Stage III per variant, weights 0.05 and 1.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import pyarrow.compute as pc

from simdex.bench import add_result_args, load_results, run_and_publish, table
from simdex.bench import data as bd
from simdex.bench.runs import share_flow_cache

HANDS_SIGMA = 0.1
"""Width of the gaussian around the hands (image widths) of the hand-weighted variants."""
DEFAULT = "hands (default)"
DESCRIPTORS = {"median": {"hands": 0.0},
               "homography": {"hands": 0.0, "ego_motion": "homography"},
               DEFAULT: {},
               "pyramid": {"hands": 0.0, "pyramid": True},
               "hands + pyramid": {"pyramid": True},
               "hands + homography": {"ego_motion": "homography"}}
"""Each variant's settings over the defaults (``FlowConfig.hands`` is 0.1 by default)."""
RENAMED = {"median (default)": "median", "hands": DEFAULT}
"""Labels of results measured before the hand-weighted descriptor became the default (the same
settings: the median rule over the whole frame, and hands at 0.1)."""
WEIGHTS = (1e6, 1.0, 0.25, 0.05)
WIDE = (200, (0.25, 1.0))
"""The wide list: ``rerank_k`` and the weights run at it."""
LOO_WEIGHTS = (0.05, 1.0)


def register(sub) -> None:
    p = sub.add_parser("stage3", help="Stage III on its own and fused: flow descriptors side "
                                      "by side")
    add_result_args(p, "out/bench/stage3")
    p.set_defaults(func=_run)


def run_benchmark(work: Path, quick: bool, workers: int) -> dict:
    from simdex.bench.robustness import QUICK, Corruption, RobustnessConfig, _score, corrupt_store
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig

    cfg = replace(QUICK if quick else RobustnessConfig(), workers=workers)
    work = Path(work)
    t0 = time.perf_counter()
    pool = bd.human_pool(work, cfg.per_skill, cfg.seed, cfg.frames, cfg.workers, real=False)
    clean = bd.robot_store(work, "robot", bd.TARGETS, cfg.robot_episodes, cfg.seed + 1)
    bad = corrupt_store(clean, work / "robot_offset4", Corruption(
        "offset 4 cm x", "offset", 4.0, offset=(0.04, 0.0, 0.0)))
    rows = []
    for store_name, store in (("clean", clean), ("wrong wrist site 4 cm", bad)):
        plan = [(d, f, w, cfg.rerank_k) for d, f in DESCRIPTORS.items() for w in WEIGHTS]
        plan += [(d, f, w, WIDE[0]) for d, f in DESCRIPTORS.items() for w in WIDE[1]]
        for dname, flow, w, rk in plan:
            out = work / "stage3_runs" / store.path.name / f"{_slug(dname)}_w{w:g}_k{rk}"
            share_flow_cache(out, work / "flow_cache")
            t = time.perf_counter()
            mcfg = MineConfig(stages=("recall", "rank", "rerank"), rerank_k=rk,
                              rerank_weight=w, flow=flow or None, time_scales=(1.0,),
                              align=False, threads=workers,
                              recall=RecallConfig(recall_k=cfg.recall_k, use_language=False))
            info = mine(store, pool, out, mcfg)
            p = _score(store, pool, out)
            rows.append({"robot": store_name, "descriptor": dname, "rerank_k": rk,
                         "weight": "flow alone" if w >= 1e6 else f"{w:g}",
                         "p": p, "rerank_s": info["time_s"].get("rerank", 0.0),
                         "wall_s": time.perf_counter() - t})
    real = real_flow(bd.REAL.parent)
    loo = real_loo(work / "real", workers)
    return {"rows": rows, "real": real, "loo": loo, "total_s": time.perf_counter() - t0,
            "load_avg": os.getloadavg()[0],
            "pool": {"episodes": pool.n_episodes, "samples": pool.n_samples},
            "anchors": rows and info["counts"]["anchors"]}


def _slug(name: str) -> str:
    return name.split(" (")[0].replace(" + ", "+").replace(" ", "_")


PICK = ("basic_pick_and_place", "vertical_pick_place")
"""EgoDex task folders of pick-and-place (the G1 task picks up a bottle)."""


def real_flow(data: Path) -> list[dict]:
    """Flow-only retrieval on real clips: G1 head camera windows against EgoDex windows, each
    descriptor variant."""
    import numpy as np

    from simdex.cascade.flow import FlowConfig, hand_track, is_static, window_descriptors
    from simdex.video import read_frames

    g1 = sorted((data / "g1_inspire_pick_bottle" / "videos").rglob("*.mp4"))
    ego = sorted((data / "egodex_sample").rglob("*.mp4"))
    frames = {p: read_frames(p, FlowConfig().width) for p in g1 + ego}  # decoded once
    rows = []
    for name, flow in DESCRIPTORS.items():
        cfg = FlowConfig(**flow)

        def descs(paths, step, cfg=cfg):
            out, tasks = [], []
            for p in paths:
                fr = frames[p]
                starts = np.arange(0, len(fr) - cfg.window + 1, step)
                if len(starts):
                    track = hand_track(p)[0] if cfg.hands else None
                    d = window_descriptors(fr, starts, cfg, track)
                    keep = ~is_static(d)
                    out.append(d[keep])
                    tasks += [p.parent.name] * int(keep.sum())
            return np.concatenate(out), np.array(tasks)

        a, _ = descs(g1, 30)
        b, b_task = descs(ego, 5)
        sim = a @ b.T
        order = np.argsort(-sim, axis=1, kind="stable")
        pick = np.isin(b_task, PICK)
        rows.append({"descriptor": name, "G1 windows": len(a), "EgoDex windows": len(b),
                     "pick share, top 1": float(pick[order[:, 0]].mean()),
                     "pick share, top 10": float(pick[order[:, :10]].mean()),
                     "chance (EgoDex windows)": float(pick.mean())})
    return rows


def real_loo(work: Path, workers: int) -> dict:
    """Top-1 same-task of the real leave-one-out (``bench retrieval``'s real table), after
    Stage II (recall + rank) and after Stage III with each descriptor variant."""

    import numpy as np

    from simdex.bench.real import _loo_pool, loo_inputs
    from simdex.bench.runs import RetrievalConfig, mine_config, run_config
    from simdex.cascade.run import Run

    cfg = RetrievalConfig(workers=workers)
    robot, files, ep_path, truth, counts = loo_inputs(work)
    plan = [("Stage II", None, 0.0)] + [(d, f, w) for d, f in DESCRIPTORS.items()
                                        for w in LOO_WEIGHTS]
    hits: dict[str, list[float]] = {f"{d} w{w:g}" if f is not None else d: [] for d, f, w in plan}
    verified = []
    for e, rel in enumerate(ep_path):
        if counts[truth[e]] < 2:
            continue  # no other episode of this task to find
        pool = _loo_pool(work, files, bd.REAL / rel, workers)
        pool_task = np.asarray(pool.column("task"))
        key = f"{Path(rel).parent.name}_{Path(rel).stem}"
        for dname, flow, w in plan:
            name = f"{dname} w{w:g}" if flow is not None else dname
            base = mine_config("recall + rank + rerank", cfg)
            mcfg = replace(base, rerank_weight=w, flow=flow or None, threads=workers,
                           recall=replace(base.recall, recall_k=min(cfg.recall_k,
                                                                    pool.n_samples)))
            out = work / "runs" / key / f"{_slug(dname)}_w{w:g}"
            run_config(robot, pool, out, mcfg, work / "flow_cache")
            cands = Run.open(out).candidates
            stage = "rank" if flow is None else "rerank"
            lists = [x for x in bd.stage_lists(cands, stage) if x[0] == e]
            hits[name] += [float(pool_task[ep[0]] == truth[e]) for _, _, ep, _ in lists
                           if len(ep)]
            if flow is None:
                t = cands.filter(pc.equal(cands["stage"], "rerank")).to_pydict()
                mine_rows = [not nv for a, nv in zip(t["anchor_episode"], t["no_video"],
                                                     strict=True) if a == e]
                verified += mine_rows
    return {"top1": {n: float(np.mean(v)) if v else float("nan") for n, v in hits.items()},
            "anchors": len(hits["Stage II"]),
            "verified_share": float(np.mean(verified)) if verified else float("nan")}


def targets(res: dict) -> dict:
    """The issue's Stage III targets per configuration of the synthetic runs: ``clean_ok``
    (Stage III ≥ Stage II at p@1 and p@10 on the clean store), ``recovered`` (the share of
    Stage II's clean-to-corrupted p@10 loss Stage III wins back on the corrupted store)."""
    by = {(r["robot"], r["descriptor"], r["rerank_k"], r["weight"]): r["p"] for r in res["rows"]}
    robots = list(dict.fromkeys(r["robot"] for r in res["rows"]))
    clean, bad = robots[0], robots[1]
    out = {}
    for (robot, d, k, w), p in by.items():
        if robot != clean or (bad, d, k, w) not in by:
            continue
        q = by[(bad, d, k, w)]
        loss = p["rank"][10] - q["rank"][10]
        out[(d, k, w)] = {
            "clean_ok": p["rerank"][1] >= p["rank"][1] - 1e-9
            and p["rerank"][10] >= p["rank"][10] - 1e-9,
            "clean": (p["rerank"][1] - p["rank"][1], p["rerank"][10] - p["rank"][10]),
            "recovered": (q["rerank"][10] - q["rank"][10]) / loss if loss > 0 else float("nan")}
    return out


def _relabel(res: dict) -> dict:
    """Results with the variants under their current labels (:data:`RENAMED`)."""
    def name(n: str) -> str:
        for old, new in RENAMED.items():
            if n == old or n.startswith(old + " w"):
                return new + n[len(old):]
        return n

    res = dict(res)
    res["rows"] = [{**r, "descriptor": name(r["descriptor"])} for r in res["rows"]]
    res["real"] = [{**r, "descriptor": name(r["descriptor"])} for r in res.get("real", [])]
    if res.get("loo"):
        res["loo"] = {**res["loo"], "top1": {name(k): v for k, v in res["loo"]["top1"].items()}}
    return res


def stage3_markdown(res: dict, figures: bool = True) -> str:
    res = _relabel(res)
    out = ["## Stage III: flow descriptors side by side (`simdex bench stage3`)", "",
           f"Pool: {res['pool']['episodes']:,} synthetic episodes ({res['pool']['samples']:,} "
           f"samples, rendered video); {res['anchors']} Shadow-hand anchors; motion only. Whole "
           f"benchmark {res['total_s']:.0f} s"
           + (f", load average at the end {res['load_avg']:.1f} (other jobs shared the 2 cores)"
              if "load_avg" in res else "") + ". Hand-weighted variants: a gaussian of "
           f"{HANDS_SIGMA} image widths around the projected wrists and fingertips.", ""]
    if res.get("real"):
        out += ["**Flow alone on real clips**: each G1 head-camera window (every 30th frame, "
                "static ones left out) against every EgoDex window (every 5th frame); the share "
                "of the nearest EgoDex windows that come from a pick-and-place episode (G1 "
                "clips keep the whole frame in every variant: the head camera's pose is not "
                "recorded; EgoDex clips are weighted around their projected hands):", "",
                table(res["real"]), ""]
    rows = [{"robot": r["robot"], "descriptor": r["descriptor"], "rerank_k": r["rerank_k"],
             "Stage III weight": r["weight"],
             "Stage II p@1": r["p"]["rank"][1], "Stage III p@1": r["p"]["rerank"][1],
             "Stage II p@10": r["p"]["rank"][10], "Stage III p@10": r["p"]["rerank"][10],
             "Stage III s": r["rerank_s"]} for r in res["rows"]]
    out += ["**Synthetic renders**, Stage II and Stage III from the same run:", "",
            table(rows), ""]
    tg = targets(res)
    trows = [{"descriptor": d, "rerank_k": k, "Stage III weight": w,
              "clean: Δp@1": round(v["clean"][0], 3) + 0.0,
              "clean: Δp@10": round(v["clean"][1], 3) + 0.0,
              "clean ≥ Stage II": "yes" if v["clean_ok"] else "no",
              "corrupted: share of p@10 loss recovered": round(v["recovered"], 2) + 0.0}
             for (d, k, w), v in tg.items() if w != "flow alone"]
    out += ["**Targets on the synthetic renders** (Δ: Stage III − Stage II; recovered: "
            "(Stage III − Stage II p@10 on the corrupted store) / (Stage II's clean − "
            "corrupted p@10); the target is ≥ 0.5):", "", table(trows), ""]
    loo = res.get("loo")
    if loo:
        lrows = [{"configuration": n, "top-1 same task": v} for n, v in loo["top1"].items()]
        out += [f"**Real leave-one-out** ({loo['anchors']} anchors of the real episodes "
                f"retargeted onto the Shadow hand, rendered head camera; pools of the other "
                f"real episodes; {loo['verified_share']:.0%} of the Stage III rows have video on "
                "both sides, the rest keep their Stage II place):", "", table(lrows), ""]
    out += ["**Reading.**", ""]
    default = tg.get((DEFAULT, 30, "0.05"))
    best_clean = [k for k, v in tg.items() if v["clean_ok"] and k[2] != "flow alone"]
    best_rec = max((k for k in tg if k[2] != "flow alone"),
                   key=lambda k: (tg[k]["recovered"], tg[k]["clean"][1]))
    if default:
        out.append(f"- Clean synthetic, the default ({DEFAULT}, weight 0.05, rerank_k 30): Δp@1 "
                   f"{default['clean'][0]:+.3f}, Δp@10 {default['clean'][1]:+.3f}: "
                   + ("met (Stage III ≥ Stage II)." if default["clean_ok"] else "not met.")
                   + f" {len(best_clean)} of {len(tg) - len(DESCRIPTORS)} fused "
                   "configurations meet it.")
    v = tg[best_rec]
    out.append(f"- Corrupted retargeting: the most any configuration recovers of Stage II's "
               f"p@10 loss is {v['recovered']:.2f} ({best_rec[0]}, rerank_k {best_rec[1]}, "
               f"weight {best_rec[2]}; clean Δp@10 {v['clean'][1]:+.3f}): "
               + ("met (≥ 0.5)." if v["recovered"] >= 0.5 else "not met (< 0.5)."))
    if loo:
        s2 = loo["top1"]["Stage II"]
        best = max((n for n in loo["top1"] if n != "Stage II"), key=lambda n: loo["top1"][n])
        d0 = loo["top1"].get(f"{DEFAULT} w0.05", float("nan"))
        out.append(f"- Real leave-one-out: Stage II {s2:.3f}; the default Stage III {d0:.3f} "
                   + ("(met: ≥ Stage II)" if d0 >= s2 - 1e-9 else "(not met)")
                   + (f"; the best variant: {best}, {loo['top1'][best]:.3f}."
                      if loo["top1"][best] > s2 + 1e-9 else
                      "; no variant or weight is above Stage II (at 0.05 all equal it: with "
                      f"video on both sides for {loo['verified_share']:.0%} of the rows, flow "
                      "breaks few ties)."))
    out += _choice(res)
    out.append("- 'Stage III s' is the run's Stage III time; the first run of each pair setting "
               "(camera rule, hand weighting) computes every pair of the pool's videos in one "
               "pass per episode, later runs read them from the shared cache.")
    return "\n".join(out)


def _choice(res: dict) -> list[str]:
    """Why the default is what it is, from the measurements."""
    real = {r["descriptor"]: r for r in res.get("real", [])}
    alone = {(r["robot"], r["descriptor"]): r["p"] for r in res["rows"]
             if r["weight"] == "flow alone"}
    robots = list(dict.fromkeys(r["robot"] for r in res["rows"]))
    out = []
    if "median" in real and DEFAULT in real:
        m, h = real["median"], real[DEFAULT]
        syn = "; ".join(f"{robot}: p@1 {alone[(robot, DEFAULT)]['rerank'][1]:.2f} against "
                        f"{alone[(robot, 'median')]['rerank'][1]:.2f}, p@10 "
                        f"{alone[(robot, DEFAULT)]['rerank'][10]:.2f} against "
                        f"{alone[(robot, 'median')]['rerank'][10]:.2f}" for robot in robots)
        out.append(f"- The default descriptor is the hand-weighted one: flow alone finds "
                   f"pick-and-place for {h['pick share, top 1']:.0%} of the G1 windows against "
                   f"{m['pick share, top 1']:.0%} over the whole frame, and on the synthetic "
                   f"renders it reorders Stage II's top 30 better ({syn}); fused at the default "
                   "weight it keeps Stage II's precision (table above). The G1 clips keep the "
                   "whole frame (no camera pose), so on real clips only the EgoDex side is "
                   "weighted.")
    if "hands + pyramid" in real:
        hp = real["hands + pyramid"]
        out.append(f"- The temporal pyramid is not the default: with hand weighting it is the "
                   f"best on real clips ({hp['pick share, top 1']:.0%}), but on the synthetic "
                   f"renders flow alone with it is below the hand-weighted descriptor (p@1 "
                   + ", ".join(f"{alone[(r, 'hands + pyramid')]['rerank'][1]:.2f}"
                               for r in robots)
                   + ") and fused at 0.25 it loses p@1 on the clean store; the bundled real "
                   "clips (113 G1 and 63 EgoDex windows) are too few to outweigh that.")
    loo = res.get("loo")
    if loo:
        w1 = loo["top1"].get(f"{DEFAULT} w1", float("nan"))
        out.append(f"- The default weight stays 0.05. At 0.25 the hand-weighted descriptor "
                   "also meets the clean target and recovers the most of the corrupted loss "
                   "(targets table), but the real leave-one-out was measured at 0.05 and 1 "
                   f"only, and at 1 it falls to {w1:.3f} against Stage II's "
                   f"{loo['top1']['Stage II']:.3f}.")
    if len(robots) > 1:
        bad = robots[1]
        a = alone.get((bad, DEFAULT))
        if a:
            out.append(f"- Why the corrupted-retargeting target is not met: on the corrupted "
                       f"store flow alone reaches p@10 {a['rerank'][10]:.2f} against Stage "
                       f"II's {a['rank'][10]:.2f}: even a degraded Stage II ranks the skill "
                       "better than the flow descriptor of these skeleton renderings, so "
                       "fusing them can only break near-ties; a wrong wrist site is undone "
                       "by alignment (`bench robustness`), not by Stage III.")
    for r in res.get("real", []):
        out.append(f"- Real clips, {r['descriptor']}: the nearest EgoDex window of a G1 window is "
                   f"pick-and-place for {r['pick share, top 1']:.0%} of them (top 10: "
                   f"{r['pick share, top 10']:.0%}) against {r['chance (EgoDex windows)']:.0%} "
                   "by chance.")
    return out


def _run(args) -> int:
    return run_and_publish(args, "stage3",
                           lambda: run_benchmark(Path(args.work), args.quick, args.workers),
                           stage3_markdown, load=load_results)
