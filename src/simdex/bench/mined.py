"""``simdex bench mined``: what gets mined for a real robot (issue 16).

The real G1 + Inspire anchors (aligned to the pool) against the bundled real EgoDex pool:

- idle windows: the share of idle windows on both sides at the default thresholds and at half
  and twice them (:mod:`simdex.cascade.idle`);
- the first wave's behaviour (idle anchors and windows kept, no cap on hubs or on the subset)
  against the default (the subset at most 5 % of the pool), the default without that cap, and
  without it at a per-anchor budget of 3 and 1: anchors, hubness before and after the cap, the
  anchors the subset serves, the per-anchor top-1 task and the mined subset's task shares
  against the pool's moving windows;
- Stage III at ``rerank_k`` 30 and 200: time per anchor and the descriptor cache's hit rate,
  cold (an empty cache) and warm (the same run again).
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from pathlib import Path

import numpy as np

from simdex.bench import add_real_data_args, table, write_section

REPO = Path(__file__).resolve().parents[3]
PICK = ("basic_pick_place", "Vertical Pick & Place")
"""The pool's pick-and-place tasks (the G1 task picks up a bottle)."""


def register(sub) -> None:
    p = sub.add_parser("mined", help="real G1 run: idle anchors, hubs, Stage III cost")
    add_real_data_args(p, "out/bench/mined")
    p.add_argument("--hubs", action="store_true",
                   help="only the hub study (issue 43): where hubs come from, the hub-aware "
                        "Stage II variants side by side (section mined-hubs)")
    p.set_defaults(func=_run)


def _shares(values) -> dict[str, float]:
    c = Counter(values)
    n = max(sum(c.values()), 1)
    return {k: v / n for k, v in c.most_common()}


def _fmt(d: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.0%}" for k, v in d.items())


def _run(args) -> int:
    from simdex.cascade.idle import IDLE_THRESHOLDS, is_idle
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.run import Run
    from simdex.pool import Pool
    from simdex.robot import RobotStore
    from simdex.robot.align import align

    if getattr(args, "hubs", False):
        from simdex.bench.mined_hubs import run_cli

        return run_cli(args)
    data, work = Path(args.data), Path(args.work)
    robot = RobotStore.import_dataset(data / "g1_inspire_pick_bottle", "g1_inspire",
                                      work / "robot", workers=args.workers)
    pool = Pool.build(data / "egodex_sample", work / "pool", workers=args.workers)
    align(robot, pool, reuse=True)

    # idle shares at three threshold levels
    idle_rows = []
    for f in (0.5, 1.0, 2.0):
        th = tuple(v * f for v in IDLE_THRESHOLDS)
        idle_rows.append({"thresholds (wrist m/s, rot rad/s, tips m/s)":
                          ", ".join(f"{v:g}" for v in th) + (" (default)" if f == 1 else ""),
                          "G1 windows idle": float(is_idle(robot.motion, th).mean()),
                          "EgoDex windows idle": float(is_idle(pool.motion, th).mean())})
    moving = ~is_idle(pool.motion) & (np.asarray(pool.sample_valid) > 0)
    pool_task = pool.column("task")
    pool_share = _shares(pool_task[pool.sample_episode[np.flatnonzero(moving)]].tolist())

    rows, runs = [], {}
    # the per-anchor budget against the pool's 9 episodes: at the default 10 every anchor's
    # list holds nearly every episode, and the lists unite to a fifth of the pool; the
    # pool-share cap, or a smaller per-anchor budget, keeps only the best-ranked samples
    free = {"max_pool_share": None}
    for name, slug, kw in (("first wave (idle kept, no caps)", "first",
                            {"keep_idle": True, "max_anchor_share": None, **free}),
                           ("default (per_anchor 10, subset ≤ 5 % of the pool)", "default", {}),
                           ("per_anchor 10, no subset cap", "nocap", free),
                           ("per_anchor 3, no subset cap", "per3", {"per_anchor": 3, **free}),
                           ("per_anchor 1, no subset cap", "per1", {"per_anchor": 1, **free})):
        out = work / "runs" / slug
        shutil.rmtree(out, ignore_errors=True)
        info = mine(robot, pool, out, MineConfig(**kw))
        run = Run.open(out)
        cand = run.candidates.to_pylist()
        final = max((r["stage"] for r in cand), key=["recall", "rank", "rerank"].index)
        top = _shares(pool_task[r["episode"]] for r in cand
                      if r["stage"] == final and r["rank"] == 1)
        mined = _shares(run.mined.column("task").to_pylist())
        served = {(r["anchor_episode"], r["anchor_frame"]) for r in cand
                  if r["stage"] == final and r["mined"]}
        h = info["hubness"]
        pick = sum(v for k, v in mined.items() if k in PICK)
        rows.append({"run": name, "anchors": info["counts"]["anchors"],
                     "idle anchors left out": info["idle"]["idle_anchors"]
                     if info["idle"]["skipped"] else 0,
                     "largest anchor share (before → mined)":
                         f"{h['before']['max_share']:.1%} → {h['after']['max_share']:.1%}",
                     "k-occurrence skewness (before → mined)":
                         f"{h['before']['skewness']:.1f} → {h['after']['skewness']:.1f}",
                     "mined samples": info["counts"]["mined"],
                     "share of pool": f"{info['subset']['pool_share']:.1%}",
                     "anchors served": f"{len(served) / max(info['counts']['anchors'], 1):.0%}",
                     "pick share of mined": pick,
                     "top-1 task (per anchor)": _fmt(top), "mined task share": _fmt(mined)})
        runs[slug] = info

    timing = []
    for k in (30, 200):
        out = work / "runs" / f"rerank{k}"
        shutil.rmtree(out, ignore_errors=True)
        for state in ("cold", "warm"):
            if state == "warm":
                for f in ("run.json", "mined.parquet", "candidates.parquet"):
                    (out / f).unlink(missing_ok=True)  # the same run again, cache kept
            t = time.perf_counter()
            info = mine(robot, pool, out, MineConfig(rerank_k=k))
            wall = time.perf_counter() - t
            fc = info.get("flow_cache") or {}
            n = info["counts"]["anchors"]
            timing.append({"rerank_k": k, "cache": state, "anchors": n,
                           "Stage III s": info["time_s"].get("rerank", 0.0),
                           "ms per anchor": 1000 * info["time_s"].get("rerank", 0.0) / max(n, 1),
                           "windows": fc.get("windows", 0), "computed": fc.get("computed", 0),
                           "hit rate": fc.get("hit_rate"), "videos decoded":
                               fc.get("videos_decoded", 0), "whole run s": wall})
    view = view_timing(work / "runs" / "default", work / "view.rrd")
    d = runs["default"]
    pool_pick = sum(v for k, v in pool_share.items() if k in PICK)
    mined_pick = rows[1]["pick share of mined"]
    small = {r["run"]: r["pick share of mined"] for r in rows[2:]}
    sub = d["subset"]
    hub_ok = d["hubness"]["after"]["max_share"] <= 0.10
    body = (
        "## What gets mined for a real robot (`simdex bench mined`)\n\n"
        f"Real G1 + Inspire anchors (aligned to the pool, `--time-scales auto`) against the "
        f"{pool.n_episodes} bundled EgoDex episodes; anchors every 10th frame.\n\n"
        "**Idle windows** (all three motion energies below the thresholds; "
        "`simdex.cascade.idle`):\n\n" + table(idle_rows) + "\n\n"
        "**Idle anchors and hubs**:\n\n" + table(rows) + "\n\n"
        f"Pool moving windows per task: {_fmt(pool_share)}.\n\n"
        "**Stage III cost** (cold: an empty descriptor cache; warm: the same run again):\n\n"
        + table(timing) + "\n\n"
        + _view_line(view) + "\n\n"
        "Reading:\n\n"
        f"- Hubs: in the default run no sample serves more than "
        f"{d['hubness']['after']['max_share']:.1%} of the moving anchors (target 10 %: "
        f"{'met' if hub_ok else 'not met'}); before the cap one served "
        f"{d['hubness']['before']['max_share']:.1%}.\n"
        f"- Pick-and-place episodes make {mined_pick:.1%} of the mined subset against "
        f"{pool_pick:.1%} of the pool's moving windows (target: above; "
        f"{'met' if mined_pick > pool_pick else 'not met'}). The anchors' lists unite to "
        f"{sub['united']:,} samples, {sub['united'] / pool.n_samples:.0%} of the pool's "
        f"{pool.n_samples:,}; the default cap (`max_pool_share` 0.05, the paper's \"under 5 %\") "
        f"keeps the best-ranked {sub['kept']:,}. Without it, with 9 pool episodes that have a "
        "window and one sample per source episode per anchor, each anchor's list holds almost "
        "every episode, so the subset cannot lean far from the pool's own split; a smaller "
        "per-anchor budget does the same work as the cap: "
        + "; ".join(f"{k}: {v:.1%} ({'above' if v > pool_pick else 'not above'})"
                    for k, v in small.items())
        + ". The cap's cost is coverage: the anchors-served column. At the paper's scale "
        "(1.49M mined of 32M) the lists unite to under 5 % and the cap does not bind.\n"
        f"- {d['idle']['idle_anchors']:,} of {d['idle']['anchors_total']:,} G1 anchors are idle "
        "(the waits before and after the grasp) and are not mined.")
    print(body)
    (work / "results.json").write_text(json.dumps({"idle": idle_rows, "runs": rows,
                                                   "timing": timing, "view": view},
                                                  indent=1, default=str))
    if not args.no_write:
        print(f"written to {write_section('mined', body)}")
    return 0


VIEW_TARGET_S = 60.0
"""``simdex view`` writes the recording of the default G1 run within this (issue 46)."""


def view_timing(run_dir: Path, out: Path) -> dict:
    """Seconds ``simdex view`` takes to write the recording of ``run_dir`` (every anchor, the
    default 12 with camera frames), with what it logged; ``{"error": ...}`` without the
    ``[view]`` extra."""
    import resource

    from simdex.errors import SimdexError
    from simdex.view import write_recording

    def cpu() -> float:  # this process's threads, Rerun's writer among them
        u = resource.getrusage(resource.RUSAGE_SELF)
        return u.ru_utime + u.ru_stime

    t, c = time.perf_counter(), cpu()
    try:
        r = write_recording(run_dir, out)
    except SimdexError as e:
        return {"error": str(e)}
    wall, c = time.perf_counter() - t, cpu() - c
    return {"seconds": wall, "cpu_seconds": c, "anchors": r.anchors, "windows": r.windows,
            "frames": r.frames, "with_video": r.with_video, "bytes": out.stat().st_size,
            "target_s": VIEW_TARGET_S, "met": wall <= VIEW_TARGET_S}


def _view_line(v: dict) -> str:
    if "error" in v:
        return f"**`simdex view`** of the default run: not measured ({v['error']})."
    return (f"**`simdex view`** of the default run (every anchor, {v['with_video']} windows "
            f"with camera frames): {v['seconds']:.1f} s ({v['cpu_seconds']:.1f} s of CPU) for "
            f"{v['anchors']:,} anchors and "
            f"{v['windows']:,} windows, a {v['bytes'] / 2**20:.0f} MiB recording (target ≤ "
            f"{v['target_s']:.0f} s: {'met' if v['met'] else 'not met'}).")
