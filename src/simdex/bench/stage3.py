"""``simdex bench stage3``: does Stage III verify? Flow descriptors and fusion side by side.

On the robustness benchmark's synthetic pool and clean Shadow-hand robot store
(:mod:`simdex.bench.robustness`), and on the same store with a wrong wrist site (4 cm along x:
Stage II's p@10 falls from 0.77 to 0.59, so there is a loss to recover), motion only:

- the flow descriptor alone (``rerank_weight`` 1e6: flow alone reorders each anchor's Stage II
  top 30, the first wave's rule), with camera motion removed by the median vector (the first
  wave's descriptor and the default) or by a homography;
- Stage III fused with Stage II's rank at weights 1, 0.25 and 0.05 (the default);
- the default at ``rerank_k`` 200, a list wide enough to pull up what Stage II placed lower.

Scored like ``bench retrieval``: precision of the anchor's skill at 1 and 10 after Stage II and
after Stage III, from the same run.

On real video, flow alone (:func:`real_flow`): every window (every 30th frame) of the G1 head
camera clips against every window (every 5th frame) of the bundled EgoDex clips, both camera
rules; the share of G1 windows whose nearest EgoDex windows come from a pick-and-place task,
against that share among the EgoDex windows (chance). The bundled sample has no two EgoDex
episodes of one task that both have video, so EgoDex-to-EgoDex same-task retrieval cannot be
measured here.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from simdex.bench import add_result_args, load_results, run_and_publish, table
from simdex.bench import data as bd
from simdex.bench.runs import share_flow_cache

DESCRIPTORS = {"median (default)": {},
               "homography": {"ego_motion": "homography"}}
WEIGHTS = (1e6, 1.0, 0.25, 0.05)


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
        plan.append(("median (default)", {}, 0.05, 200))
        for dname, flow, w, rk in plan:
            out = work / "stage3_runs" / store.path.name / f"{dname.split()[0]}_w{w:g}_k{rk}"
            share_flow_cache(out, work / "flow_cache")
            t = time.perf_counter()
            mcfg = MineConfig(stages=("recall", "rank", "rerank"), rerank_k=rk,
                              rerank_weight=w, flow=flow or None, time_scales=(1.0,),
                              align=False, recall=RecallConfig(recall_k=cfg.recall_k,
                                                               use_language=False))
            info = mine(store, pool, out, mcfg)
            p = _score(store, pool, out)
            rows.append({"robot": store_name, "descriptor": dname, "rerank_k": rk,
                         "weight": "flow alone" if w >= 1e6 else f"{w:g}",
                         "p": p, "rerank_s": info["time_s"].get("rerank", 0.0),
                         "wall_s": time.perf_counter() - t})
    real = real_flow(bd.REAL.parent)
    return {"rows": rows, "real": real, "total_s": time.perf_counter() - t0,
            "pool": {"episodes": pool.n_episodes, "samples": pool.n_samples},
            "anchors": rows and info["counts"]["anchors"]}


PICK = ("basic_pick_and_place", "vertical_pick_place")
"""EgoDex task folders of pick-and-place (the G1 task picks up a bottle)."""


def real_flow(data: Path) -> list[dict]:
    """Flow-only retrieval on real clips: G1 head camera windows against EgoDex windows."""
    import numpy as np

    from simdex.cascade.flow import FlowConfig, is_static, window_descriptors
    from simdex.video import read_frames

    g1 = sorted((data / "g1_inspire_pick_bottle" / "videos").rglob("*.mp4"))
    ego = sorted((data / "egodex_sample").rglob("*.mp4"))
    rows = []
    for name, cfg in (("median (default)", FlowConfig()),
                      ("homography", FlowConfig(ego_motion="homography"))):
        def descs(paths, step, cfg=cfg):
            out, tasks = [], []
            for p in paths:
                frames = read_frames(p, cfg.width)
                starts = np.arange(0, len(frames) - cfg.window + 1, step)
                if len(starts):
                    d = window_descriptors(frames, starts, cfg)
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


def stage3_markdown(res: dict, figures: bool = True) -> str:
    out = [f"Pool: {res['pool']['episodes']:,} synthetic episodes ({res['pool']['samples']:,} "
           f"samples, rendered video); {res['anchors']} Shadow-hand anchors; motion only. Whole "
           f"benchmark {res['total_s']:.0f} s.", ""]
    rows = [{"robot": r["robot"], "descriptor": r["descriptor"], "rerank_k": r["rerank_k"],
             "Stage III weight": r["weight"],
             "Stage II p@1": r["p"]["rank"][1], "Stage III p@1": r["p"]["rerank"][1],
             "Stage II p@10": r["p"]["rank"][10], "Stage III p@10": r["p"]["rerank"][10],
             "Stage III s": r["rerank_s"]} for r in res["rows"]]
    out += [table(rows), ""]
    if res.get("real"):
        out += ["**Flow alone on real clips**: each G1 head-camera window (every 30th frame, "
                "static ones left out) against every EgoDex window (every 5th frame); the share "
                "of the nearest EgoDex windows that come from a pick-and-place episode:", "",
                table(res["real"]), ""]
    out += ["**Reading.**", ""]
    for robot in dict.fromkeys(r["robot"] for r in res["rows"]):
        mine = [r for r in res["rows"] if r["robot"] == robot]
        alone = {r["descriptor"]: r["p"]["rerank"][1] for r in mine if r["weight"] == "flow alone"}
        base = mine[0]["p"]["rank"]
        default = next(r for r in mine if r["descriptor"].startswith("median")
                       and r["weight"] == "0.05" and r["rerank_k"] == 30)["p"]["rerank"]
        ok = default[1] >= base[1] - 1e-9 and default[10] >= base[10] - 1e-9
        out.append(f"- {robot}: flow alone reorders the Stage II top 30 to p@1 "
                   + ", ".join(f"{v:.2f} ({k})" for k, v in alone.items())
                   + f" against Stage II's {base[1]:.2f}. The default (median, weight 0.05) "
                   f"gives p@1 {default[1]:.2f} and p@10 {default[10]:.2f} against "
                   f"{base[1]:.2f} / {base[10]:.2f}: "
                   + ("Stage III ≥ Stage II." if ok else "below Stage II."))
    for r in res.get("real", []):
        out.append(f"- Real clips, {r['descriptor']}: the nearest EgoDex window of a G1 window is "
                   f"pick-and-place for {r['pick share, top 1']:.0%} of them (top 10: "
                   f"{r['pick share, top 10']:.0%}) against {r['chance (EgoDex windows)']:.0%} "
                   "by chance.")
    out.append("- On these skeleton renderings the flow descriptor does not tell the skills "
               "apart within Stage II's top list (flow alone is far below Stage II), with either "
               "camera-motion rule. Any weight that lets it move candidates costs precision, so "
               "the default weight, 0.05, makes Stage III a tie-breaker: it moves a candidate "
               "only past Stage II neighbours it nearly tied with. It cannot recover what a wrong "
               "wrist site cost Stage II; alignment does (`bench robustness`).")
    out.append("- On real clips flow alone does carry the task (above), with the median rule; "
               "the homography rule, which treats a still robot camera and a moving head camera "
               "differently, loses it. So the default is the median rule, and with real video "
               "on both sides `--rerank-weight` can give Stage III more say; the bundled data "
               "has too few clips with video (10 G1 episodes, 8 EgoDex episodes, no two of one "
               "EgoDex task) to measure precision at that weight.")
    return "\n".join(out)


def _run(args) -> int:
    return run_and_publish(args, "stage3",
                           lambda: run_benchmark(Path(args.work), args.quick, args.workers),
                           stage3_markdown, load=load_results)
