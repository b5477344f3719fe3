"""A parallel-jaw gripper on synthetic data: retrieval and robustness (issue 42).

``simdex bench retrieval --gripper`` and ``simdex bench robustness --gripper`` both run this one
measurement (reused from ``<work>/results.json`` when its configuration matches) and write their
own sections of docs/benchmarks.md:

- **inputs**: a synthetic pool of all 14 skills (no video: a gripper store has none, so Stage III
  is skipped) and ALOHA demonstrations of the three target skills (:data:`simdex.bench.data.
  TARGETS`), made by whole-chain IK from the generator's human motions
  (:mod:`simdex.synth.robot_chain`) and imported with the built-in ``aloha`` embodiment: two
  fingertips per hand, the jaws;
- **retrieval**: every anchor's Stage II list, motion only (no language: the instructions name
  their skill), scored by precision@k of the anchor's skill;
- **robustness**: the gripper store under the offsets and rotations ``bench robustness`` injects
  (:func:`simdex.bench.robustness.corrupt_store`), as is and aligned (``simdex robot align``), the
  alignment fitted as it is for grippers (scale 1, rotation bounded:
  :data:`simdex.robot.align.FEW_TIPS`) and, for comparison, unconstrained as for hands.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import data as bd
from simdex.bench import table
from simdex.store import Store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GripperConfig:
    """Sizes (defaults: the robustness benchmark's pool and robot sizes)."""

    per_skill: int = 30
    frames: tuple[int, int] = (90, 150)
    robot_episodes: int = 4
    anchor_stride: int = 10
    recall_k: int = 1000
    seed: int = 0
    workers: int = 2
    quick: bool = False


QUICK = GripperConfig(per_skill=6, frames=(70, 100), robot_episodes=1, recall_k=300, quick=True)
CORRUPTIONS = ("clean", "offset 4 cm x", "offset 8 cm x", "offset 8 cm y", "offset 8 cm z",
               "offset 8 cm xy", "offset 8 cm xyz", "rotation 10°", "rotation 20°")
"""The offsets and rotations of ``bench robustness`` (its :data:`CORRUPTIONS`, by name)."""
FITS = {"aligned, rotation ≤ 10°": (10.0, True), "aligned, offset only": (0.0, True),
        "aligned, unconstrained": (35.0, False)}
"""Fits compared: (few_tips_rotation_deg, few_tips_fixed_scale); unconstrained is a hand's fit
(scale in [0.5, 2], rotation within 35°)."""
VARIANTS = ("as is", *FITS)


def default_variant() -> str:
    """The variant ``simdex robot align`` fits a gripper with (AlignSettings' defaults)."""
    from simdex.robot.align import AlignSettings

    d = AlignSettings()
    return next(v for v, (deg, fixed) in FITS.items()
                if (deg, fixed) == (d.few_tips_rotation_deg, d.few_tips_fixed_scale))


def _settings(variant: str, seed: int):
    from simdex.robot.align import AlignSettings

    deg, fixed = FITS[variant]
    return AlignSettings(seed=seed, few_tips_rotation_deg=deg, few_tips_fixed_scale=fixed)


def inputs(work: Path, cfg: GripperConfig) -> tuple[Store, Store]:
    """(pool, gripper robot store), made once under ``work``."""
    from simdex.pool import Pool
    from simdex.robot import RobotStore
    from simdex.synth.robot import synth_robot

    root = bd.write_human(work / "human", cfg.per_skill, cfg.seed, cfg.frames, cfg.workers,
                          real=False, video=False)
    pool = (Pool.open(work / "pool") if (work / "pool" / "manifest.json").exists()
            else Pool.build(root, work / "pool", workers=cfg.workers))
    ds = work / "aloha_ds"
    if not (ds / "meta" / "info.json").exists():
        synth_robot(ds, skills=list(bd.TARGETS), episodes=cfg.robot_episodes,
                    seed=cfg.seed + 1, embodiment="aloha", overwrite=True)
    robot = RobotStore.import_dataset(ds, "aloha", work / "robot", workers=1)
    return pool, robot


def _mine_score(robot: Store, pool: Store, out: Path, cfg: GripperConfig, align: bool) -> dict:
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.cascade.run import Run

    mcfg = MineConfig(stages=("recall", "rank"), anchor_stride=cfg.anchor_stride,
                      per_anchor=10, align=align,
                      recall=RecallConfig(recall_k=cfg.recall_k, use_language=False))
    t = time.perf_counter()
    mine(robot, pool, out, mcfg, overwrite=True)
    lists = bd.stage_lists(Run.open(out).candidates, "rank")
    p = bd.precision_at(lists, np.asarray(pool.column("task")), bd.robot_truth(robot), (1, 10))
    return {"p": p, "anchors": len(lists), "mine_s": time.perf_counter() - t}


def _chance(robot: Store, pool: Store) -> float:
    """Share of the pool's samples with the anchor's skill, over the robot's episodes."""
    task = np.asarray(pool.column("task"))[np.asarray(pool.sample_episode)]
    return float(np.mean([np.mean(task == t) for t in bd.robot_truth(robot)]))


def run(work: str | Path, cfg: GripperConfig) -> dict:
    """Measure (or reuse ``<work>/results.json`` made with the same configuration)."""
    from simdex.bench.robustness import CORRUPTIONS as ALL
    from simdex.bench.robustness import _slug, corrupt_store
    from simdex.robot.align import fit_alignment

    work = Path(work)
    key = json.loads(json.dumps(asdict(cfg)))
    t0 = time.perf_counter()
    pool, clean = inputs(work, cfg)
    build_s = time.perf_counter() - t0
    rows = []
    for c in (c for c in ALL if c.name in CORRUPTIONS):
        store = None
        for variant in VARIANTS:
            row_file = work / "rows" / _slug(c.name) / f"{_slug(variant)}.json"
            if row_file.exists():  # each (corruption, fit) once per configuration
                r = json.loads(row_file.read_text())
                if r.get("config") == key:
                    rows.append(r)
                    continue
            store = store or corrupt_store(clean, work / "stores" / _slug(c.name), c)
            fit = None
            if variant != "as is":
                fit = fit_alignment(store, pool, _settings(variant, cfg.seed))
            store.set_alignment(fit)
            r = _mine_score(store, pool, work / "runs" / _slug(c.name) / _slug(variant), cfg,
                            align=fit is not None)
            r |= {"corruption": c.name, "family": c.family, "variant": variant,
                  "injected": asdict(c), "fit": fit.to_dict() if fit else None, "config": key}
            row_file.parent.mkdir(parents=True, exist_ok=True)
            row_file.write_text(json.dumps(r, default=str))
            rows.append(r)
            log.info("gripper %s / %s: p@10 %.3f", c.name, variant, r["p"][10])
        if store is not None:
            store.set_alignment(None)
    return {"config": asdict(cfg), "rows": rows, "build_s": build_s,
            "chance": _chance(clean, pool),
            "pool": {"episodes": pool.n_episodes, "samples": pool.n_samples},
            "robot": {"episodes": clean.n_episodes, "frames": clean.n_frames,
                      "anchors": rows[0]["anchors"]},
            "total_s": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------
# The sections.


def _p(res: dict, corruption: str, variant: str, k: int) -> float:
    for r in res["rows"]:
        if (r["corruption"], r["variant"]) == (corruption, variant):
            return r["p"][k] if k in r["p"] else r["p"][str(k)]
    return float("nan")


def _fit(res: dict, corruption: str, variant: str) -> dict | None:
    return next((r["fit"] for r in res["rows"]
                 if (r["corruption"], r["variant"]) == (corruption, variant)), None)


def _inputs_line(res: dict) -> str:
    c = res["config"]
    reduced = " (the reduced `--quick` configuration)" if c["quick"] else ""
    return (f"Pool: {res['pool']['episodes']:,} synthetic episodes ({res['pool']['samples']:,} "
            f"samples, {c['per_skill']} per skill, 14 skills, no video). Robot: "
            f"{res['robot']['episodes']} ALOHA episodes of {', '.join(bd.TARGETS)} made by "
            "whole-chain IK from the generator's human motions (`simdex synth robot "
            "--embodiment aloha`), two jaw tips per hand; "
            f"{res['robot']['anchors']} anchors (stride {c['anchor_stride']}), recall_k "
            f"{c['recall_k']}, motion only (no language), Stage II lists (no video: Stage III "
            f"is skipped){reduced}. Mining {sum(r['mine_s'] for r in res['rows']):.0f} s over "
            f"{len(res['rows'])} runs (each (corruption, fit) row is kept in `<work>/rows/` and "
            "reused by a rerun).")


RETRIEVAL_TITLE = "## Gripper retrieval, motion only (`simdex bench retrieval --gripper`)"
ROBUSTNESS_TITLE = "## A gripper under corrupted retargeting (`simdex bench robustness --gripper`)"


def retrieval_markdown(res: dict, figures: bool = True) -> str:
    d = default_variant()
    rows = [{"configuration": f"gripper, {v}" + (" (robot align's)" if v == d else ""),
             "p@1": _p(res, "clean", v, 1), "p@10": _p(res, "clean", v, 10)} for v in VARIANTS]
    rows.append({"configuration": "chance (the anchor skill's share of the pool)",
                 "p@1": res["chance"], "p@10": res["chance"]})
    p10, pd = _p(res, "clean", "as is", 10), _p(res, "clean", d, 10)
    pu = _p(res, "clean", "aligned, unconstrained", 10)
    chance = max(res["chance"], 1e-9)
    return "\n".join([
        RETRIEVAL_TITLE, "", _inputs_line(res), "",
        "**Precision@k of the anchor's skill** (one candidate per source episode):", "",
        table(rows), "", "**Reading.**", "",
        f"- Aligned as `simdex robot align` fits a gripper ({d}), gripper anchors retrieve "
        f"same-skill human windows at p@10 {pd:.2f}, {pd / chance:.1f}x chance, from the wrist "
        f"motion and the two jaw tips alone; as is, p@10 {p10:.2f}: the gripper's wrist link "
        "and jaw pads sit far from a human wrist and fingertips, so it needs the fit.",
        f"- Unconstrained, the clean fit reaches {pu:.2f}, but it is not what the data "
        "determine: under injected offsets and rotations it falls apart (the section \"A "
        "gripper under corrupted retargeting\"), so `robot align` fits a gripper's offset "
        "only.", ""])


def _worst(res: dict, names: list, v: str) -> tuple[str, float, float]:
    """(corruption, p@10, share of the clean p@10) of the worst corruption under fit ``v``."""
    n, p = min(((n, _p(res, n, v, 10)) for n in names), key=lambda x: x[1])
    return n, p, p / max(_p(res, "clean", v, 10), 1e-9)


def robustness_markdown(res: dict, figures: bool = True) -> str:
    d = default_variant()
    clean = _p(res, "clean", d, 10)
    names = list(dict.fromkeys(r["corruption"] for r in res["rows"]))
    fits = [v for v in VARIANTS if v != "as is" and not math.isnan(_p(res, "clean", v, 10))]
    rows, recov = [], []
    for n in names:
        row = {"corruption": n, "as is": _p(res, n, "as is", 10)}
        rrow = {"corruption": n}
        injected = np.asarray(next(r["injected"]["offset"] for r in res["rows"]
                                   if r["corruption"] == n))
        for v in fits:
            row[v] = _p(res, n, v, 10)
            f, f0 = _fit(res, n, v), _fit(res, "clean", v)
            if f and f0:
                # the offset recovered relative to the clean store's fit; its truth is −e
                err = np.mean([np.linalg.norm(np.asarray(f["hands"][k]["offset"])
                                              - np.asarray(f0["hands"][k]["offset"]) + injected)
                               for k in f["hands"]]) * 1000
                hs = list(f["hands"].values())
                rot = np.mean([math.degrees(float(np.linalg.norm(h["rotation"]))) for h in hs])
                rrow[v] = f"{err:.1f}, {rot:.1f}, {np.mean([h['scale'] for h in hs]):.2f}"
        row[f"{d} / its clean"] = _p(res, n, d, 10) / clean
        rows.append(row)
        recov.append(rrow)
    worst = _worst(res, names, d)
    met = worst[2] >= 0.9
    others = [f"{v}: worst {w[1]:.2f} ({w[0]}, {w[2]:.2f} of its clean "
              f"{_p(res, 'clean', v, 10):.2f})" for v in fits if v != d
              for w in [_worst(res, names, v)]]
    return "\n".join([
        ROBUSTNESS_TITLE, "", _inputs_line(res), "",
        "Each corruption is injected into the gripper store as `bench robustness` injects it "
        "(`corrupt_store`: the wrist named off by the offset, its axes turned by the rotation). "
        "The fits of a hand with two fingertips (`simdex.robot.align.FEW_TIPS`): scale 1 and "
        "the rotation within 10°, scale 1 and no rotation (the offset only), and unconstrained "
        "as a five-finger hand's (scale in [0.5, 2], rotation within 35°). The fits are per hand, "
        "averaged over both; the clean store's own fit is the gripper's difference from a "
        "human hand, so an injected offset e is recovered when the fit moves by −e from it "
        "(the offset error; for a rotation the truth is no move).", "",
        "**Motion-only p@10 of the anchor's skill** (Stage II):", "",
        table(rows), "",
        "**The fits** (offset error against the truth in mm, rotation in °, scale):", "",
        table(recov), "", "**Reading.**", "",
        f"- Aligned as `simdex robot align` fits a gripper ({d}), p@10 is at worst "
        f"{worst[1]:.2f} ({worst[0]}), {worst[2]:.2f} of its clean p@10 {clean:.2f}: target "
        f"≥ 0.9 × clean {'met' if met else 'not met'}.",
        "- The other fits: " + "; ".join(others) + ".",
        f"- Clean, as is {_p(res, 'clean', 'as is', 10):.2f}: a gripper's wrist link and jaw "
        "pads are far from a human wrist and fingertips, so no fit is no retrieval.", ""])


def add_args(p) -> None:
    p.add_argument("--gripper", action="store_true",
                   help="measure the ALOHA gripper instead (synthetic; its own section, "
                        "default --work out/bench/gripper)")


def publish(args, name: str, markdown) -> int:
    """``--gripper`` of ``bench retrieval`` / ``bench robustness``: one measurement, the
    section ``name``."""
    from simdex.bench import load_results, run_and_publish

    cfg = replace(QUICK if args.quick else GripperConfig(), seed=args.seed,
                  workers=args.workers)
    if args.work in ("out/bench/retrieval", "out/bench/robustness"):  # the defaults
        args.work = "out/bench/gripper"  # both commands share one measurement
    return run_and_publish(args, name, lambda: run(args.work, cfg), markdown,
                           load=load_results)
