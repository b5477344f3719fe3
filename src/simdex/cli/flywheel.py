"""``simdex flywheel``: closed-loop adaptive mining (a thin layer over
:func:`simdex.train.flywheel.flywheel`)."""

from __future__ import annotations

from simdex.cli.common import add_json, decay, emit, nonneg_int, positive_int
from simdex.train.data import REFITS


def register(sub) -> None:
    p = sub.add_parser("flywheel", help="adaptive mining: mine, train, score, re-mine by error",
                       description="Spend a human-sample budget in rounds: round 1 mines with "
                       "every robot anchor alike and trains a policy; each later round scores "
                       "the policy on held-out robot windows (a validation split of ROBOT), "
                       "gives the worst-served anchors the larger share of the next samples "
                       "(samples already used are skipped) and trains again. Each round's run "
                       "and model are kept under --out, the lineage in model.json. The total "
                       "equals the one-shot arm's budget (written to --out/one-shot/human).")
    p.add_argument("robot", help="robot store directory")
    p.add_argument("--pool", required=True, help="pool store directory")
    p.add_argument("--out", required=True, help="flywheel directory (resumes if present)")
    p.add_argument("--rounds", type=positive_int, default=2, help="mining rounds (default 2)")
    p.add_argument("--budget", type=positive_int, default=None,
                   help="total human samples (default: the one-shot count at --per-anchor)")
    p.add_argument("--per-anchor", type=positive_int, default=10,
                   help="one-shot samples per anchor, which set the default budget (default 10)")
    p.add_argument("--steps", type=positive_int, default=4000,
                   help="step cap per round's training (early stopping ends it; default 4000)")
    p.add_argument("--patience", type=positive_int, default=4,
                   help="validation checks without improvement before stopping (default 4)")
    p.add_argument("--batch-size", type=positive_int, default=64, help="samples per step")
    p.add_argument("--refit", choices=REFITS, default="always",
                   help="as simdex train --refit (default always)")
    p.add_argument("--no-refit", dest="refit", action="store_const", const="never",
                   help="the same as --refit never")
    p.add_argument("--ema", type=decay, default=0.0,
                   help="validate and sample a moving average of the parameters with this "
                   "decay (e.g. 0.99; default 0: off)")
    p.add_argument("--patch", type=positive_int, default=1,
                   help="chunk timesteps per action token of the policy (a divisor of 30; "
                   "default 1), as simdex train --patch")
    p.add_argument("--allow-stale-align", action="store_true",
                   help="apply the robot store's alignment even though it was fitted to another "
                        "pool, or to this one before it changed (default: refuse), as simdex mine")
    p.add_argument("--seed", type=nonneg_int, default=0, help="training seed")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    add_json(p, "the budget and the rounds")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from simdex.train.flywheel import FlywheelConfig, flywheel
    from simdex.train.loop import TrainConfig
    from simdex.train.model import PolicyConfig

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from dataclasses import replace

    mine = replace(FlywheelConfig().mine, allow_stale_align=args.allow_stale_align)
    cfg = FlywheelConfig(rounds=args.rounds, budget=args.budget, per_anchor=args.per_anchor,
                         mine=mine,
                         train=TrainConfig(steps=args.steps, patience=args.patience,
                                           batch_size=args.batch_size, seed=args.seed,
                                           ema=args.ema, refit=args.refit,
                                           policy=PolicyConfig(patch=args.patch)))
    res = flywheel(args.robot, args.pool, args.out, cfg)

    def human() -> None:
        print(f"{res.out}: budget {res.budget} human samples "
              f"(one-shot arm: {res.one_shot})")
        for r in res.rounds:
            print(f"  round {r['round']}: +{r['new']} → {r['total']} samples, model "
                  f"{r['model']} (step {r['steps']}, kept {r['best_step']})")
        if res.stopped:
            print(f"  stopped early: {res.stopped}")

    emit(args, res.to_dict(), human)
    return 0
