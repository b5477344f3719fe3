"""``simdex train`` and ``simdex eval``: co-train a policy on robot + mined human data, score it."""

from __future__ import annotations

from simdex.cli import common
from simdex.cli.common import (
    add_json,
    decay,
    emit,
    fraction,
    nonneg_float,
    nonneg_int,
    playback_arg,
    positive_float,
    positive_int,
)
from simdex.train.data import REFITS


def register(sub) -> None:
    p = sub.add_parser("train", help="co-train a flow-matching policy on robot + mined human data",
                       description="Train the reference policy on a robot store and, optionally, "
                       "a mined run. Running the same command again resumes from the last "
                       "checkpoint in --out; a larger --steps continues a finished run.")
    p.add_argument("--robot", required=True, help="robot store directory")
    p.add_argument("--human", default=None, help="mined (or random) run directory")
    p.add_argument("--pool", default=None, help="pool of --human (default: the run's run.json)")
    p.add_argument("--out", required=True, help="model directory to write (resumes if present)")
    p.add_argument("--human-weight", type=nonneg_float, default=1.0,
                   help="weight of the human stream against the robot stream's 1 (default 1)")
    p.add_argument("--steps", type=positive_int, default=2000,
                   help="total optimiser steps (default 2000)")
    p.add_argument("--batch-size", type=positive_int, default=64,
                   help="samples per step (default 64)")
    p.add_argument("--lr", type=positive_float, default=3e-4,
                   help="peak learning rate (default 3e-4)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of init, sampler and noise")
    p.add_argument("--checkpoint-every", type=positive_int, default=250,
                   help="steps between checkpoints")
    p.add_argument("--patience", type=nonneg_int, default=0,
                   help="early stopping: stop after this many validation checks without "
                   "improvement on a held-out part of the robot store (0 = off, default); "
                   "--steps is then a cap")
    p.add_argument("--val-every", type=positive_int, default=100,
                   help="steps between validation checks (default 100)")
    p.add_argument("--refit", choices=REFITS, default="always",
                   help="with early stopping, train again on every robot window to the best "
                   "step and keep that (refit/): after any split (always, the default), only "
                   "after the fallback split of fewer than 5 episodes (fallback), or never")
    p.add_argument("--no-refit", dest="refit", action="store_const", const="never",
                   help="the same as --refit never")
    p.add_argument("--target", choices=("relative", "absolute"), default="relative",
                   help="regress the chunk relative to the held state (default) or as it is")
    p.add_argument("--ema", type=decay, default=0.0,
                   help="keep a moving average of the parameters with this decay (e.g. 0.99), "
                   "validate and sample from it (default 0: off)")
    p.add_argument("--human-playback", type=playback_arg, default="auto", metavar="auto|RATE",
                   help="play human windows RATE times slower, to the robot's pace; auto (the "
                   "default): the robot store's fitted speed ratio (simdex robot align), 1 "
                   "where it has none")
    p.add_argument("--images", action="store_true",
                   help="add camera-frame features where the store has video (off by default)")
    p.add_argument("--patch", type=positive_int, default=1,
                   help="chunk timesteps per action token of the reference policy (a divisor "
                   "of 30; default 1): at 3, a step of the default policy and batch takes "
                   "0.4x the time, and fits may be coarser")
    p.add_argument("--dropout", type=fraction, default=0.0,
                   help="attention and residual dropout of the reference policy while training "
                   "(nanoGPT's; in [0, 1), default 0: off)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    add_json(p, "the final step, loss and speed")
    p.set_defaults(func=_train)

    e = sub.add_parser("eval", help="action-chunk error of a trained model on held-out robot data")
    e.add_argument("--model", required=True, help="model directory written by simdex train")
    e.add_argument("--robot", required=True, help="held-out robot store directory")
    e.add_argument("--samples", type=positive_int, default=512,
                   help="samples scored, drawn by --seed (default 512; 0 for all)")
    e.add_argument("--seed", type=nonneg_int, default=0, help="picks samples and starting noise")
    e.add_argument("--k-samples", type=positive_int, default=8,
                   help="chunks sampled per item for the mean-of-K error and the energy score "
                   "(default 8)")
    add_json(e, "the scores")
    e.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    e.set_defaults(func=_evaluate, interrupt="none")


def _threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def _train(args) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from simdex.cli.curate import announce
    from simdex.train.loop import TrainConfig, train
    from simdex.train.model import PolicyConfig

    announce(args.human)
    _threads(args.threads)
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                         policy=PolicyConfig(patch=args.patch, dropout=args.dropout),
                         seed=args.seed,
                         human_weight=args.human_weight,
                         checkpoint_every=args.checkpoint_every, images=args.images,
                         patience=args.patience, val_every=args.val_every,
                         target=args.target, ema=args.ema, refit=args.refit,
                         human_playback=args.human_playback)
    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), "loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.2e}",
                  console=common.stderr_console(), disable=common.QUIET) as prog:
        task = prog.add_task("train", total=args.steps, loss=float("nan"), lr=0.0)

        def on_step(step: int, loss: float, lr: float) -> None:
            prog.update(task, completed=step, loss=loss, lr=lr)

        def on_refit(steps: int) -> None:  # a second bar: the refit on every window
            nonlocal task
            task = prog.add_task("refit", total=steps, loss=float("nan"), lr=0.0)

        res = train(args.robot, args.out, human=args.human, pool=args.pool, config=config,
                    on_step=on_step, on_refit=on_refit)
    stop = ("" if res.best_step is None else
            f" ({'early stop' if res.stopped_early else 'step cap'}; kept step {res.best_step}, "
            f"validation loss {res.val_loss:.4f}, split by {res.validation['rule']}"
            + ("" if res.refit_step is None else
               f"; refit on every window to step {res.refit_step}, kept in refit/") + ")")
    emit(args, {"model": str(res.model), "step": res.step, "loss": res.loss,
                "steps_per_s": res.steps_per_s, "stopped_early": res.stopped_early,
                "best_step": res.best_step, "val_loss": res.val_loss,
                "validation": res.validation, "refit_step": res.refit_step},
         lambda: print(f"{res.model}: step {res.step}, loss {res.loss:.4f}, "
                       f"{res.steps_per_s:.1f} steps/s{stop}"))
    return 0


def _evaluate(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from simdex.train.evaluate import evaluate

    _threads(args.threads)
    r = evaluate(args.model, args.robot, n_samples=args.samples or None, seed=args.seed,
                 k_samples=args.k_samples)

    def human() -> None:
        t = Table(title=f"{args.model} on {args.robot} ({r.n_samples} samples, seed {r.seed})")
        for col in ("action-chunk score", "normalised", "original units", "entries"):
            t.add_column(col)
        for dims, sfx, n in (("all 88 dims", "all", r.n_entries_all),
                             ("42 shared dims", "shared", r.n_entries_shared)):

            def g(key: str, sfx: str = sfx) -> float:
                return getattr(r, f"{key}_{sfx}")

            t.add_row(f"{dims}: MSE, 1 sample", f"{g('mse', sfx + '_norm'):.5f}",
                      f"{g('mse'):.6g}", f"{n:,}")
            t.add_row(f"  MSE of the mean of {r.k_samples}", "", f"{g('mse_mean'):.6g}", "")
            t.add_row(f"  energy score ({r.k_samples} samples)", f"{g('es', sfx + '_norm'):.5f}",
                      f"{g('es'):.6g}", "")
            t.add_row("  constant mean (baseline MSE)", "", f"{g('baseline_mean'):.6g}", "")
            t.add_row("  held state (baseline MSE)", "", f"{g('baseline_hold'):.6g}", "")
        Console().print(t)

    emit(args, r.to_dict(), human)
    return 0
