"""``simdex bench cotrain``: does mined human data help most when robot data is scarce? (RQ1, RQ2)

Robot demonstrations of the three target skills (:data:`simdex.bench.data.TARGETS`, Shadow
hand, ``synth_robot``) at 0.25×, 0.5×, 1× and 2× a base number of episodes per skill (nested:
episode ``i`` of a skill is the same at every scale); a held-out robot store of other episodes
of the same skills (another seed). For each scale the cascade (Stage I + II, pose and language;
the pool has no video) mines a synthetic pool of all 14 skills with every robot anchor, and an
equal number of random pool samples is drawn. The reference policy is trained on robot only,
robot + random and robot + mined, each with several seeds, and scored by the masked MSE of
sampled action chunks on the held-out store, in original units (each model normalises with its
own training statistics, so normalised errors of different streams are not comparable): the 42
shared dims and all 88.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, run_and_publish
from simdex.bench import data as bd

log = logging.getLogger(__name__)

STREAMS = ("robot only", "robot + random", "robot + mined")


@dataclass(frozen=True)
class CotrainConfig:
    """Sizes of the benchmark (defaults: under 45 minutes on two shared cores)."""

    base_episodes: int = 4              # robot episodes per target skill at 1x
    scales: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    heldout_episodes: int = 3
    pool_samples: int = 200_000
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 400
    batch_size: int = 32
    d_model: int = 64
    n_layers: int = 2
    d_ff: int = 256
    eval_samples: int = 256
    per_anchor: int = 10
    seed: int = 0                       # data seed
    workers: int = 2


QUICK = CotrainConfig(base_episodes=2, scales=(0.5, 1.0), heldout_episodes=1,
                      pool_samples=20_000, seeds=(0, 1, 2), steps=20, eval_samples=32)


def _episodes(cfg: CotrainConfig, scale: float) -> int:
    return max(1, int(round(cfg.base_episodes * scale)))


def prepare(work: Path, cfg: CotrainConfig) -> dict:
    """Pool, held-out store, and per scale the robot store and its mined and random runs."""
    from simdex.cascade.mine import MineConfig, mine, sample_random
    from simdex.cascade.run import Run
    from simdex.synth import SynthConfig, synth_pool

    pool = synth_pool(work / "pool", cfg.pool_samples, SynthConfig(seed=cfg.seed),
                      workers=cfg.workers)
    heldout = bd.robot_store(work, "heldout", bd.TARGETS, cfg.heldout_episodes, cfg.seed + 2,
                             video=False)
    out = {"pool": pool, "heldout": heldout, "scales": {}}
    for scale in cfg.scales:
        n = _episodes(cfg, scale)
        robot = bd.robot_store(work, f"robot_{n}", bd.TARGETS, n, cfg.seed + 1, video=False)
        mined = work / "runs" / f"mined_{n}"
        if not (mined / "run.json").exists():
            mine(robot, pool, mined, MineConfig(stages=("recall", "rank"),
                                                per_anchor=cfg.per_anchor))
        count = Run.open(mined).mined.num_rows
        rnd = work / "runs" / f"random_{n}"
        sample_random(pool, count, cfg.seed, rnd)
        share = bd.skill_shares(Run.open(mined).mined.column("episode").to_numpy(),
                                np.asarray(pool.column("task")), bd.TARGETS)
        out["scales"][scale] = {"episodes": n, "robot": robot, "mined": mined, "random": rnd,
                                "count": count, "robot_samples": robot.n_samples,
                                "target_share": 1.0 - share["other"]}
    return out


TRAIN_SETTINGS = ("steps", "batch_size", "d_model", "n_layers", "d_ff", "eval_samples")
"""The :class:`CotrainConfig` fields that change a trained cell's result."""


def cell_key(cfg: CotrainConfig, seed: int, robot, human: Path | None, heldout) -> str:
    """A short digest of everything a cell's result depends on: its training settings, seed,
    and the robot, human and held-out inputs (store checksums; the mined table's sha256)."""
    from simdex.build import digest
    from simdex.io import sha256_file
    from simdex.store import store_checksum

    parts = [{k: getattr(cfg, k) for k in TRAIN_SETTINGS}, seed, store_checksum(robot),
             store_checksum(heldout),
             sha256_file(Path(human) / "mined.parquet") if human is not None else None]
    return digest(parts)[:12]


def train_cell(work: Path, cfg: CotrainConfig, robot, human: Path | None, heldout, seed: int,
               name: str) -> dict:
    """Train one model and score it on the held-out store (cached as ``<name>.json``)."""
    import torch

    from simdex.train.evaluate import evaluate
    from simdex.train.loop import TrainConfig, train
    from simdex.train.model import PolicyConfig

    key = cell_key(cfg, seed, robot, human, heldout)
    res_file = work / "cells" / f"{name}-{key}.json"
    if res_file.exists():
        return json.loads(res_file.read_text())
    torch.set_num_threads(1)
    policy = PolicyConfig(d_model=cfg.d_model, n_layers=cfg.n_layers, d_ff=cfg.d_ff)
    tc = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, seed=seed, policy=policy,
                     warmup=min(100, cfg.steps // 4), checkpoint_every=cfg.steps)
    t = time.perf_counter()
    model = work / "models" / f"{name}-{key}"  # a model of other settings is never resumed
    train(robot.path, model, human=human, config=tc)
    ev = evaluate(model, heldout.path, n_samples=cfg.eval_samples, seed=0)
    res = ev.to_dict() | {"train_s": time.perf_counter() - t}
    res_file.parent.mkdir(parents=True, exist_ok=True)
    res_file.write_text(json.dumps(res))
    return res


def run_benchmark(work: str | Path, cfg: CotrainConfig) -> dict:
    """Every (scale, stream, seed) cell; returns per (scale, stream) mean and std."""
    work = Path(work)
    t0 = time.perf_counter()
    data = prepare(work, cfg)
    prep_s = time.perf_counter() - t0
    cells = []
    for scale, d in data["scales"].items():
        for stream in STREAMS:
            human = {"robot only": None, "robot + random": d["random"],
                     "robot + mined": d["mined"]}[stream]
            res = []
            for seed in cfg.seeds:
                name = f"{d['episodes']}ep_{stream.replace(' + ', '_').replace(' ', '_')}_s{seed}"
                log.info("training %s", name)
                res.append(train_cell(work, cfg, d["robot"], human, data["heldout"], seed, name))
            row = {"scale": scale, "episodes": d["episodes"], "stream": stream,
                   "human_samples": 0 if human is None else d["count"],
                   "robot_samples": d["robot_samples"], "target_share": d["target_share"]}
            for key in ("mse_shared", "mse_all", "mse_all_norm", "baseline_mean_shared",
                        "baseline_hold_shared"):
                v = np.array([r.get(key, np.nan) for r in res])
                # the sample std over seeds (ddof 1): these are a sample of seeds
                row[key] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
            row["train_s"] = float(np.mean([r["train_s"] for r in res]))
            cells.append(row)
    out = {"config": asdict(cfg), "prep_s": prep_s, "cells": cells,
           "total_s": time.perf_counter() - t0,
           "pool_samples": data["pool"].n_samples, "heldout_samples": data["heldout"].n_samples}
    (work / "results.json").write_text(json.dumps(out, indent=1))
    return out


def gains(cells: list[dict], key: str) -> dict[float, float]:
    """Relative gain (%) of mined over random per scale: (random − mined) / random."""
    by = {(c["scale"], c["stream"]): c[key][0] for c in cells}
    return {s: 100.0 * (by[(s, "robot + random")] - by[(s, "robot + mined")])
            / by[(s, "robot + random")] for s in sorted({c["scale"] for c in cells})}


def reading(cells: list[dict]) -> list[str]:
    """Sentences that read the measured numbers (written from them, not by hand)."""
    g = gains(cells, "mse_shared")
    scales = sorted(g)
    by = {(c["scale"], c["stream"]): c["mse_shared"][0] for c in cells}
    wins = [s for s in scales if g[s] > 0]
    lines = [f"- RQ1 (mined beats an equal amount of random human data, 42 shared dims): at "
             f"{len(wins)} of {len(scales)} scales; gains "
             + ", ".join(f"{g[s]:+.1f}% at {s:g}x" for s in scales) + "."]
    low, high = scales[:max(1, len(scales) // 2)], scales[max(1, len(scales) // 2):]
    g_low = float(np.mean([g[s] for s in low]))
    g_high = float(np.mean([g[s] for s in high])) if high else float("nan")
    lines.append(f"- RQ2 (gain largest when robot data is scarce): mean gain {g_low:+.1f}% at "
                 f"the smaller scales ({', '.join(f'{s:g}x' for s in low)}) against "
                 f"{g_high:+.1f}% at the larger ones"
                 + (" — the paper's trend." if g_low > g_high else
                    " — simdex does not show the paper's trend here."))
    helps = [s for s in scales if by[(s, "robot + mined")] < by[(s, "robot only")]]
    line = (f"- Against robot only, mined human data lowers the 42-D error at {len(helps)} of "
            f"{len(scales)} scales.")
    if len(helps) < len(scales):
        line += (" Where it does not, the human stream costs more than it gives: the held-out "
                 "error is measured on the Shadow hand's own motion, and a small policy trained "
                 "for a few hundred steps has little capacity to spare for a second "
                 "embodiment's distribution.")
    if all(by[(s, "robot + random")] > max(by[(s, "robot only")], by[(s, "robot + mined")])
           for s in scales):
        line += (" Random human data (mostly other skills) is worst at every scale: what is "
                 "co-trained matters, the paper's premise.")
    lines.append(line)
    ro = [by[(s, "robot only")] for s in scales]
    if ro[-1] >= ro[0]:
        lines.append(f"- Robot-only error does not fall with more robot data ({ro[0] * 1e3:.3f} "
                     f"at {scales[0]:g}x, {ro[-1] * 1e3:.3f} at {scales[-1]:g}x, x1e3): with a "
                     "fixed number of steps the policy is limited by training steps, not by "
                     "data, so this scale axis does not make robot data scarce in the paper's "
                     "sense, a likely reason RQ2 does not show here. More steps per cell (the "
                     "--steps option) would be the test, beyond this machine's 45 minutes.")
    lines.append("- The 88-D error is dominated by the 46 robot dims (mount pose and joint "
                 "angles), which human samples do not carry (masked), so the human stream moves "
                 "it much less than the 42 shared dims.")
    return lines


def _pm(v: tuple[float, float], mult: float) -> str:
    return f"{v[0] * mult:.3f} ± {v[1] * mult:.3f}"


def cotrain_markdown(res: dict, figures: bool = True) -> str:
    """The ``cotrain`` section of docs/benchmarks.md (and its figure)."""
    from simdex.bench import table

    c, cells = res["config"], res["cells"]
    g42, g88 = gains(cells, "mse_shared"), gains(cells, "mse_all")
    rows = []
    for r in cells:
        rows.append({"robot eps/skill": r["episodes"], "scale": f"{r['scale']:g}x",
                     "stream": r["stream"], "human samples": r["human_samples"],
                     "42-D MSE (x1e3)": _pm(r["mse_shared"], 1e3),
                     "42-D constant mean / held state (x1e3)": (
                         f"{r['baseline_mean_shared'][0] * 1e3:.3g} / "
                         f"{r['baseline_hold_shared'][0] * 1e3:.3g}"
                         if "baseline_mean_shared" in r else "not measured"),
                     "88-D MSE (x1e3)": _pm(r["mse_all"], 1e3)})
    gain_rows = [{"scale": f"{s:g}x", "gain 42-D (%)": g42[s], "gain 88-D (%)": g88[s],
                  "mined share of target skills": next(
                      x["target_share"] for x in cells if x["scale"] == s)} for s in g42]
    out = [f"Robot: Shadow-hand demos of {', '.join(bd.TARGETS)}, base {c['base_episodes']} "
           f"episodes per skill (seed {c['seed'] + 1}); held-out {c['heldout_episodes']} "
           f"per skill (seed {c['seed'] + 2}, {res['heldout_samples']:,} samples, "
           f"{c['eval_samples']} scored per model). Pool: {res['pool_samples']:,} synthetic "
           f"samples (seed {c['seed']}). Policy d_model {c['d_model']}, {c['n_layers']} layers, "
           f"{c['steps']} steps of batch {c['batch_size']}, seeds {list(c['seeds'])}, one torch "
           f"thread per run; mined = Stage I + II, top {c['per_anchor']} per anchor; random = "
           f"equal count. Held-out action-chunk MSE in original units, mean ± sample std (ddof "
           f"1) over seeds; beside it the trivial predictors on the same entries (the constant "
           f"training mean; the held input state). "
           f"Inputs {res['prep_s']:.0f} s, whole benchmark {res['total_s']:.0f} s.", "",
           table(rows), "", "**Relative gain of mined over random** ((random − mined) / random;"
           " positive = mined better):", "", table(gain_rows), "", "**Reading.**", "",
           *reading(cells), ""]
    if figures:
        from simdex.bench.plots import FIGURES, scale_figure

        scale_figure(cells,
                     FIGURES / "cotrain_scale.png")
        out += ["![error vs robot-data scale](figures/cotrain_scale.png)", ""]
    return "\n".join(out)


def register(sub) -> None:
    p = sub.add_parser("cotrain", help="held-out error of robot-only / random / mined co-training")
    add_result_args(p, "out/bench/cotrain")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per trained model")
    p.add_argument("--seeds", type=int, default=None, help="training seeds per cell")
    p.set_defaults(func=_run)


def _run(args) -> int:
    cfg = replace(QUICK if args.quick else CotrainConfig(), workers=args.workers)
    if args.steps:
        cfg = replace(cfg, steps=args.steps)
    if args.seeds:
        cfg = replace(cfg, seeds=tuple(range(args.seeds)))
    return run_and_publish(args, "cotrain", lambda: run_benchmark(args.work, cfg),
                           cotrain_markdown)
