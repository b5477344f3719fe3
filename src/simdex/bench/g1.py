"""``simdex bench g1``: real G1 + Inspire anchors mined against the bundled real EgoDex episodes.

Measures the robot import throughput, the fitted alignment of the Inspire hand to the human
hands, and which human tasks are mined and in what share, with and without language, after
ranking and after re-ranking, without and with the alignment and time scales (issues 8, 15).
"""

from __future__ import annotations

import os
import shutil
import time
from collections import Counter
from pathlib import Path

from simdex.bench import add_real_data_args, table, write_section

REPO = Path(__file__).resolve().parents[3]


def register(sub) -> None:
    p = sub.add_parser("g1", help="real G1 anchors vs the real EgoDex pool: task shares")
    add_real_data_args(p, "out/bench/g1")
    p.set_defaults(func=_run)


def task_shares(run_dir: Path, pool) -> tuple[dict[str, float], dict[str, float]]:
    """(share of anchors whose top sample has each task, share of mined samples per task)."""
    import pyarrow.parquet as pq

    cand = pq.read_table(run_dir / "candidates.parquet").to_pylist()
    final = max((r["stage"] for r in cand), key=["recall", "rank", "rerank"].index)
    tasks = pool.column("task")
    top = Counter(tasks[r["episode"]] for r in cand if r["stage"] == final and r["rank"] == 1)
    mined = Counter(pq.read_table(run_dir / "mined.parquet").column("task").to_pylist())
    n_top, n_mined = sum(top.values()), sum(mined.values())
    return ({k: v / n_top for k, v in top.most_common()},
            {k: v / n_mined for k, v in mined.most_common()})


def _run(args) -> int:
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    data, work = Path(args.data), Path(args.work)
    shutil.rmtree(work / "robot", ignore_errors=True)
    t = time.perf_counter()
    robot = RobotStore.import_dataset(data / "g1_inspire_pick_bottle", "g1_inspire",
                                      work / "robot", workers=args.workers)
    import_s = time.perf_counter() - t
    pool = Pool.build(data / "egodex_sample", work / "pool", workers=args.workers)
    from simdex.robot.align import align, suggested_time_scales

    t = time.perf_counter()
    alignment = align(robot, pool)
    align_s = time.perf_counter() - t
    scales = suggested_time_scales(alignment.speed_ratio)
    rows, leads = [], []
    for aligned, rates in ((False, (1.0,)), (True, (1.0,)), (True, scales)):
        for language in (True, False):
            for stages in (("recall", "rank"), ("recall", "rank", "rerank")):
                name = (f"{'+'.join(stages)}{'' if language else '-nolang'}"
                        f"{'-aligned' if aligned else ''}{'-scales' if len(rates) > 1 else ''}")
                out = work / name
                shutil.rmtree(out, ignore_errors=True)
                cfg = MineConfig(stages=stages, per_anchor=3, align=aligned, time_scales=rates,
                                 recall=RecallConfig(use_language=language))
                mine(robot, pool, out, cfg)
                top, mined = task_shares(out, pool)
                leads.append(next(iter(top), ""))
                rows.append({"aligned": "yes" if aligned else "no",
                             "time scales": ", ".join(f"{r:g}" for r in rates),
                             "stages": " + ".join(stages),
                             "language": "yes" if language else "no",
                             "top-1 task share (per anchor)":
                                 ", ".join(f"{k} {v:.0%}" for k, v in top.items()),
                             "mined subset task share":
                                 ", ".join(f"{k} {v:.0%}" for k, v in mined.items())})
    fit_rows = [{"hand": side, "offset (cm)": ", ".join(f"{v * 100:.2f}" for v in h.offset),
                 "rotation (°)": h.rotation_deg, "scale": h.scale,
                 "fingertip residual (mm)": f"{h.residual_before * 1000:.1f} → "
                                            f"{h.residual_after * 1000:.1f}",
                 "converged": "yes" if h.converged else "no"}
                for side, h in alignment.hands.items()]
    pool_tasks = Counter(pool.column("task")[e] for e in range(pool.n_episodes)
                         if pool.column("n_samples")[e] > 0)
    body = (
        "## Real G1 + Inspire anchors against the real EgoDex episodes (`simdex bench g1`)\n\n"
        f"Robot import (`simdex robot import … --embodiment g1_inspire`): {robot.n_frames:,} "
        f"frames of {robot.n_episodes} episodes in {import_s:.1f} s = "
        f"{robot.n_frames / import_s:,.0f} frames/s end to end (reading, resampling, MuJoCo "
        "forward kinematics, retargeting, checksums, MiniLM, assembly). "
        f"Anchors every 10th frame ({robot.n_samples:,} samples); 3 kept per anchor. "
        f"Load average at the end: {os.getloadavg()[0]:.1f}.\n\n"
        "Pool episodes with at least one window, per task: "
        + ", ".join(f"{k} {v}" for k, v in sorted(pool_tasks.items())) + ".\n\n"
        + f"**Alignment** (`simdex robot align`, {align_s:.1f} s): the Inspire hand in the "
        "human wrist frame. Speed ratio (human / robot moving wrist speed): "
        f"{alignment.speed_ratio or float('nan'):.2f}, so `--time-scales auto` compares anchors "
        f"at {', '.join(f'{r:g}' for r in scales)}.\n\n"
        + table(fit_rows) + "\n\n"
        + table(rows) + "\n\n"
        "Reading: the G1 task is \"Pick up the yellow bottle on the table.\" A pick-and-place "
        f"task leads the per-anchor top-1 in {sum('pick' in t.lower() for t in leads)} of "
        f"{len(leads)} configurations (leaders: {', '.join(leads)}). Only 9 pool episodes have "
        "a full 31-frame window, so the shares say which of a handful of episodes each anchor "
        "prefers, not how a 300-hour pool would split.")
    print(body)
    if not args.no_write:
        print(f"written to {write_section('g1', body)}")
    return 0
