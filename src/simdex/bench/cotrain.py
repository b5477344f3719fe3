"""``simdex bench cotrain``: does mined human data help most when robot data is scarce? (RQ1, RQ2)

**Grid.** Robot demonstrations of the three target skills (:data:`simdex.bench.data.TARGETS`,
Shadow hand, ``synth_robot``) at 0.125× … 4× a base number of episodes per skill (nested:
episode ``i`` of a skill is the same at every scale); each training seed draws its own
demonstrations and random human samples (:attr:`CotrainConfig.draw_per_seed`), so the spread
over seeds includes which demonstrations a lab happened to collect, not only the training
noise; a held-out test store of other episodes of the same skills (another seed), the same for
every seed. For each scale the cascade (Stage I + II, pose and language;
the pool has no video) mines a synthetic pool of all 14 skills with every robot anchor, and an
equal number of random pool samples is drawn. Three arms — robot only, robot + random, robot +
mined — are trained with several seeds, each **to convergence**: early stopping on a validation
split of the cell's own robot training data (:func:`simdex.train.data.validation_split`; test
episodes never), under a step cap the stop should not reach. Every arm normalises with the
robot data's statistics.

**Scores** on the test store, in original units: the single-sample MSE, the MSE of the mean of
``K`` samples (the headline) and the energy score, on the 42 shared dims and all 88, beside two
trivial predictors (constant training mean, held input state). Gains of mined over random are
paired by seed, with a 95 % t-interval over seeds. The **robot-data saving**: the robot data
robot + random needs to reach robot + mined's error at 0.5×, interpolated on log scale, with a
bootstrap interval over seeds.

**Flywheel.** At 0.5×, closed-loop adaptive mining (:func:`simdex.train.flywheel.flywheel`,
two rounds) against one-shot mining at the same human budget, per round and seed.

**G1 row.** The bundled real G1 + Inspire episodes: trained on 2 / 5 / 10 / 25 episodes, tested
on 20 fixed held-out ones; human data mined from the bundled real EgoDex pool against random.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, run_and_publish
from simdex.bench import data as bd
from simdex.io import atomic_write_bytes, atomic_write_json, read_json
from simdex.layout import HORIZON
from simdex.train.data import REFIT_FLAGS, REFITS

log = logging.getLogger(__name__)

STREAMS = ("robot only", "robot + random", "robot + mined")
HEADLINE = "mse_mean_shared"
"""The headline score: MSE of the mean of K samples on the 42 shared dims."""
METRICS = {"mse_shared": "42-D MSE, 1 sample", HEADLINE: "42-D MSE, mean of K",
           "es_shared": "42-D energy score", "mse_mean_all": "88-D MSE, mean of K",
           "es_all_norm": "88-D energy score (normalised)"}
G1_DATA = Path(__file__).resolve().parents[3] / "data"


@dataclass(frozen=True)
class CotrainConfig:
    """Sizes of the benchmark (defaults: 34.5 minutes on two cores, measured 2026-12-21 on an
    Intel Xeon with a draw of demonstrations per seed: 297 s of inputs (194 s since they are
    built on the workers), then 3,531 s of training and scoring over 81 models on 2
    processes; one draw for every seed took 24.9 minutes on a quiet hour and 32.4 on a slower
    one; 70.5 at one timestep per action token; 50.1 with ``refit="always"``)."""

    base_episodes: int = 8              # robot episodes per target skill at 1x
    scales: tuple[float, ...] = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0)
    heldout_episodes: int = 3
    pool_samples: int = 200_000
    seeds: tuple[int, ...] = (0, 1, 2)
    max_steps: int = 10_000             # step cap; early stopping ends every cell first
    #                                     (at 5,000 the cap ended 17 of 54 cells, all ≥ 1x)
    patience: int = 4                   # validation checks without improvement
    val_every: int = 50
    val_draws: int = 4                  # (τ, ε) draws per validation window and check
    lr: float = 1e-3
    batch_size: int = 32
    d_model: int = 48
    n_layers: int = 2
    d_ff: int = 192
    patch: int = 3                      # chunk timesteps per action token (PolicyConfig.patch):
    #                                     13 tokens, not 33, train 2.6x faster (seed 0's grid,
    #                                     629 against 1,644 s), within seed noise below 1x and
    #                                     5-10 % worse above
    dropout: float = 0.0                # PolicyConfig.dropout (attention and residual)
    target: str = "relative"            # simdex.train.data.TARGETS
    ema: float = 0.99                   # parameter moving average (validated and scored)
    refit: str = "fallback"             # TrainConfig.refit: after the fallback split, train
    #                                     again on every robot window to the kept step.
    #                                     "always" (simdex train's default) is better at 2
    #                                     demos per skill and on G1, but takes the default run
    #                                     from 34.5 to 50.1 min (--refit always, --large)
    eval_samples: int = 192
    k_samples: int = 32                 # the mean of K carries 1/K of the samples' spread
    per_anchor: int = 10
    seed: int = 0                       # data seed
    draw_per_seed: bool = True          # each training seed its own robot demonstrations and
    #                                     random human draw (seed s: draw s, nested over scales),
    #                                     so the spread over seeds holds which demos were
    #                                     collected; False: one draw for every seed (draw 0)
    workers: int = 2
    flywheel_rounds: int = 2            # 0: no flywheel part
    flywheel_scale: float = 0.5
    g1_train: tuple[int, ...] = (2, 5, 10, 25)   # empty: no G1 row
    g1_test: int = 20
    g1_per_anchor: int = 3
    g1_seeds: tuple[int, ...] = (0, 1)


QUICK = CotrainConfig(base_episodes=2, scales=(0.5, 1.0), heldout_episodes=1,
                      pool_samples=20_000, seeds=(0, 1), max_steps=60, patience=1,
                      val_every=20, eval_samples=32, k_samples=2, g1_train=(2, 5), g1_test=3,
                      g1_seeds=(0, 1))


def _episodes(cfg: CotrainConfig, scale: float) -> int:
    return max(1, int(round(cfg.base_episodes * scale)))


DRAW_STRIDE = 1000
"""Draw ``k``'s seeds are the data seed's plus ``k · DRAW_STRIDE`` (robot demos: + 1; the
held-out store's + 2 is never one of them), so draw 0 is the single draw of earlier runs."""


def draw_of(cfg: CotrainConfig, seed: int) -> int:
    """The data draw a training seed trains on (:attr:`CotrainConfig.draw_per_seed`)."""
    return seed if cfg.draw_per_seed else 0


def _suffix(draw: int) -> str:
    return "" if draw == 0 else f"_d{draw}"


def _with_draws(n: int, draws: dict) -> dict:
    """A scale's entry: its episodes per skill, each draw's inputs, and their mean sizes (what
    a row shows; each cell trains on its own seed's draw)."""
    built = [d for d in draws.values() if d is not None]
    return {"episodes": n, "draws": draws,
            **{k: float(np.mean([d[k] for d in built])) if built else float("nan")
               for k in ("count", "robot_samples", "target_share")}}


def _prepared(work: Path, n: int, draw: int) -> bool:
    """Whether a draw's inputs at size ``n`` (episodes per skill; on G1, training episodes)
    were built (its random run is the last of them)."""
    return (work / "runs" / f"random_{n}{_suffix(draw)}" / "run.json").exists()


def _opened(built: dict | None) -> dict | None:
    """A draw as a worker built it (paths as strings) with its robot store opened and its
    runs as paths; None stays None (a draw never built)."""
    if built is None:
        return None
    from simdex.store import Store

    return {**built, "robot": Store.open(built["robot"]), "mined": Path(built["mined"]),
            "random": Path(built["random"])}


def prepare(work: Path, cfg: CotrainConfig, cached_only: bool = False) -> dict:
    """Pool, held-out store, and per scale and draw the robot store and its mined and random
    runs (``out["scales"][scale]["draws"][draw_of(cfg, seed)]``). ``cached_only``: build no
    draw (a draw never built is None: its seeds' cells were never trained)."""
    from simdex.errors import SimdexError
    from simdex.synth import SynthConfig, synth_pool

    if cached_only and not (work / "pool" / "manifest.json").exists():
        raise SimdexError(f"{work}: no benchmark inputs (no pool/manifest.json), so no cached "
                          "cells; run without --cached-only")
    pool = synth_pool(work / "pool", cfg.pool_samples, SynthConfig(seed=cfg.seed),
                      workers=cfg.workers)
    heldout = bd.robot_store(work, "heldout", bd.TARGETS, cfg.heldout_episodes, cfg.seed + 2,
                             video=False)
    draws = sorted({draw_of(cfg, s) for s in cfg.seeds})
    units = [(str(work), asdict(cfg), n, k) for n in (_episodes(cfg, s) for s in cfg.scales)
             for k in draws if not cached_only or _prepared(work, n, k)]
    # each draw's inputs are independent of the others': built side by side, largest first
    built = dict(zip(((u[2], u[3]) for u in units),
                     _map(cfg, _prepare_draw, units, cost=lambda u: u[2]), strict=True))
    out = {"pool": pool, "heldout": heldout, "scales": {}}
    for scale in cfg.scales:
        n = _episodes(cfg, scale)  # a draw never built (cached_only) is None
        out["scales"][scale] = _with_draws(n, {k: _opened(built.get((n, k))) for k in draws})
    return out


def _prepare_draw(unit: tuple) -> dict:
    """One draw's inputs at ``n`` robot episodes per skill (picklable: a unit of
    :func:`prepare`): its robot store, mined run and equal-count random run, each kept when
    already built."""
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.run import Run
    from simdex.pool import Pool

    work, cfg_d, n, k = unit
    work, cfg = Path(work), _config(cfg_d)
    pool = Pool.open(work / "pool")
    robot = bd.robot_store(work, f"robot_{n}{_suffix(k)}", bd.TARGETS, n,
                           cfg.seed + 1 + k * DRAW_STRIDE, video=False)
    mined = work / "runs" / f"mined_{n}{_suffix(k)}"
    if not (mined / "run.json").exists():
        mine(robot, pool, mined, MineConfig(stages=("recall", "rank"),
                                            per_anchor=cfg.per_anchor))
    count = Run.open(mined).mined.num_rows
    rnd = work / "runs" / f"random_{n}{_suffix(k)}"
    _random_run(pool, count, cfg.seed + k * DRAW_STRIDE, rnd)
    share = bd.skill_shares(Run.open(mined).mined.column("episode").to_numpy(),
                            np.asarray(pool.column("task")), bd.TARGETS)
    return {"robot": str(robot.path), "mined": str(mined), "random": str(rnd), "count": count,
            "robot_samples": robot.n_samples, "target_share": 1.0 - share["other"]}


def _random_run(pool, count: int, seed: int, out: Path) -> None:
    """The equal-count random draw, kept when ``out`` already holds it (cells read it)."""
    from simdex.cascade.mine import sample_random
    from simdex.io import read_json

    if (out / "run.json").exists() and read_json(out / "run.json").get("config") == {
            "count": count, "seed": seed}:
        return
    sample_random(pool, count, seed, out, overwrite=True)


TRAIN_SETTINGS = ("max_steps", "patience", "val_every", "val_draws", "lr", "batch_size", "d_model",
                  "n_layers", "d_ff", "patch", "target", "ema", "refit", "dropout")
"""The :class:`CotrainConfig` fields that change a trained model."""
EVAL_SETTINGS = ("eval_samples", "k_samples")
"""The fields that change only its scores (a model is reused when only these change)."""
LATER_SETTINGS = {"patch": 1, "refit": False, "dropout": 0.0}
"""Settings added after cells were cached, with the value those cells had: a setting at that
value is left out of the key, so the earlier cells still resolve."""
KEY_VALUES = {"refit": {rule: flag for flag, rule in REFIT_FLAGS.items()}}
"""Values keyed as the setting's earlier form had them (refit was a flag for the fallback
split alone), so the cells cached then still resolve."""


def _read_as_now(config: dict) -> dict:
    """A results file's recorded config with each earlier form of a setting (KEY_VALUES) read
    as the value it is now: a refit flag as its rule."""
    back = {k: {json.dumps(old): new for new, old in vals.items()}
            for k, vals in KEY_VALUES.items()}
    return {k: back.get(k, {}).get(json.dumps(v), v) for k, v in config.items()}


def train_config(cfg: CotrainConfig, seed: int):
    """The :class:`simdex.train.loop.TrainConfig` of every cell of the benchmark."""
    from simdex.train.loop import TrainConfig
    from simdex.train.model import PolicyConfig

    policy = PolicyConfig(d_model=cfg.d_model, n_layers=cfg.n_layers, d_ff=cfg.d_ff,
                          patch=cfg.patch, dropout=cfg.dropout)
    return TrainConfig(steps=cfg.max_steps, batch_size=cfg.batch_size, lr=cfg.lr, seed=seed,
                       policy=policy, warmup=min(100, cfg.max_steps // 4),
                       checkpoint_every=cfg.max_steps, patience=cfg.patience,
                       val_every=cfg.val_every, val_draws=cfg.val_draws, target=cfg.target,
                       ema=cfg.ema, refit=cfg.refit)


def cell_key(cfg: CotrainConfig, seed: int, robot, human: Path | None, heldout,
             extra=None, settings: tuple[str, ...] = TRAIN_SETTINGS + EVAL_SETTINGS) -> str:
    """A short digest of everything a cell's result depends on: its training and scoring
    ``settings``, the trainer's version, seed, and the robot, human and held-out inputs
    (store checksums; the mined table's sha256)."""
    from simdex.build import digest
    from simdex.io import sha256_file
    from simdex.store import store_checksum
    from simdex.train.loop import TRAINER_VERSION

    chosen = {}
    for k in settings:
        v = getattr(cfg, k)
        v = KEY_VALUES.get(k, {}).get(v, v)
        if k not in LATER_SETTINGS or v != LATER_SETTINGS[k]:
            chosen[k] = v
    parts = [chosen, TRAINER_VERSION, seed, store_checksum(robot),
             store_checksum(heldout),
             sha256_file(Path(human) / "mined.parquet") if human is not None else None, extra]
    return digest(parts)[:12]


def _cell(task: tuple) -> dict:
    """One unit of work (picklable): train one model, score it on the test store (cached as
    ``cells/<name>-<key>.json``)."""
    import torch

    from simdex.train.evaluate import evaluate
    from simdex.train.loop import train

    _, cfg_d, robot, human, heldout, seed, _ = task
    cfg = _config(cfg_d)
    res_file, model = _cell_paths(task)
    if (cached := _read_cached(res_file)) is not None:  # trained by an earlier invocation
        return _with_val_loss(cached, model) | {"cached": True}  # with these settings and inputs
    torch.set_num_threads(1)
    t = time.perf_counter()
    reused = (model / "model.json").exists()
    tr = train(robot, model, human=human, config=train_config(cfg, seed))
    t_eval = time.perf_counter()
    ev = evaluate(model, heldout, n_samples=cfg.eval_samples, seed=0, k_samples=cfg.k_samples)
    res = ev.to_dict() | {"train_s": time.perf_counter() - t,
                          "eval_s": time.perf_counter() - t_eval, "steps": tr.step,
                          "best_step": tr.best_step, "stopped_early": tr.stopped_early,
                          "val_loss": tr.val_loss,
                          "val_rule": tr.validation["rule"], "seed": seed,
                          "refit_step": tr.refit_step,
                          "train_samples": tr.validation["train_samples"],
                          "val_samples": tr.validation["val_samples"],
                          "model_reused": reused}
    atomic_write_json(res_file, res)
    return res


def _read_cached(path: Path) -> dict | None:
    """A cached result file, or None when there is none or it cannot be read (then named in a
    warning, and the cell is scored again and the file rewritten)."""
    if not path.exists():
        return None
    try:
        res = read_json(path)
    except (OSError, ValueError) as e:
        log.warning("%s: unreadable cached result (%s: %s); recomputing it", path,
                    type(e).__name__, e)
        return None
    if not isinstance(res, dict):
        log.warning("%s: not a cached result (a JSON %s); recomputing it", path,
                    type(res).__name__)
        return None
    return res


def _config(cfg_d: dict) -> CotrainConfig:
    """The :class:`CotrainConfig` of a task's ``asdict`` copy (lists back to tuples)."""
    return CotrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_d.items()})


def _cell_paths(task: tuple) -> tuple[Path, Path]:
    """A cell task's cache file (keyed by its training and scoring settings) and its model
    directory (keyed by the training settings alone: a model of other settings is never
    resumed, and one scored again with other scoring settings is not retrained)."""
    from simdex.store import Store
    from simdex.train.loop import human_playback

    work, cfg_d, robot, human, heldout, seed, name = task
    cfg, robot, heldout = _config(cfg_d), Store.open(robot), Store.open(heldout)
    # the human stream's playback rate follows the robot store (its fitted speed ratio); at 1,
    # the reading of every cell before the rate existed, the keys stay as they were
    rate = human_playback(robot, train_config(cfg, seed)) if human is not None else 1.0
    extra = None if rate == 1.0 else {"human_playback": rate}
    key = cell_key(cfg, seed, robot, human, heldout, extra)
    model_key = cell_key(cfg, seed, robot, human, heldout, extra, settings=TRAIN_SETTINGS)
    return (Path(work) / "cells" / f"{name}-{key}.json",
            Path(work) / "models" / f"{name}-{model_key}")


def _cached(task: tuple) -> dict | None:
    """A cell's cached result, or None when it was never trained."""
    if task[2] is None:  # its draw was never built
        return None
    f, model = _cell_paths(task)
    res = _read_cached(f)
    return None if res is None else _with_val_loss(res, model) | {"cached": True}


def _with_val_loss(res: dict, model: Path) -> dict:
    """``res`` with its model's best validation loss (cells cached before they recorded it
    read it from ``model.json``)."""
    if "val_loss" not in res and (model / "model.json").exists():
        val = json.loads((model / "model.json").read_text()).get("val") or {}
        res = res | {"val_loss": val.get("best_loss")}
    return res


def _map(cfg: CotrainConfig, fn, tasks: list, cost=None) -> list:
    """``fn`` over ``tasks`` on ``cfg.workers`` processes, results in task order; with ``cost``
    (task -> a number) the costliest tasks start first, so no worker idles at the end while
    one long training finishes (longest-processing-time-first)."""
    from simdex.engines.local import LocalEngine

    order = (sorted(range(len(tasks)), key=lambda i: -cost(tasks[i])) if cost
             else list(range(len(tasks))))
    done = LocalEngine(max(1, min(cfg.workers, len(tasks)))).map(fn, [tasks[i] for i in order])
    out: list = [None] * len(tasks)
    for i, r in zip(order, done, strict=True):
        out[i] = r
    return out


def _cell_cost(task: tuple) -> float:
    """A cell's expected training time: more robot episodes and a human stream train longer."""
    from simdex.store import Store

    return Store.open(task[2]).n_samples * (2.0 if task[3] is not None else 1.0)


def _summary(res: list[dict]) -> dict:
    """Mean and sample std (ddof 1) over seeds of every score, and the per-seed values."""
    row = {}
    for key in ("mse_shared", "mse_all", "mse_mean_shared", "mse_mean_all", "es_shared",
                "es_all", "es_all_norm", "es_shared_norm", "baseline_mean_shared",
                "baseline_hold_shared", "baseline_mean_all", "baseline_hold_all", "steps",
                "best_step", "val_loss"):
        v = np.array([r.get(key, np.nan) if r.get(key) is not None else np.nan for r in res],
                     dtype=np.float64)
        row[key] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
        row[f"{key}_seeds"] = v.tolist()
    row["seeds_used"] = [int(r.get("seed", i)) for i, r in enumerate(res)]
    row["stopped_early"] = int(sum(bool(r.get("stopped_early")) for r in res))
    row["n_seeds"] = len(res)
    row["val_rule"] = sorted({r.get("val_rule", "?") + (" + refit" if r.get("refit_step")
                                                         else "") for r in res})
    row["train_s"] = float(np.mean([r["train_s"] for r in res]))
    row["train_s_sum"] = float(np.sum([r["train_s"] for r in res]))
    row["cached"] = int(sum(bool(r.get("cached")) for r in res))
    return row


def grid_tasks(work: Path, cfg: CotrainConfig, data: dict) -> tuple[list, list]:
    """The (scale, stream, seed) cell tasks of a grid and, per (scale, stream), what its row
    shows: ``(tasks, meta)``, ``len(tasks) == len(meta) · len(cfg.seeds)``."""
    tasks, meta = [], []
    for scale, d in data["scales"].items():
        for stream in STREAMS:
            for seed in cfg.seeds:
                own = d["draws"][draw_of(cfg, seed)]
                name = f"{d['episodes']}ep_{stream.replace(' + ', '_').replace(' ', '_')}_s{seed}"
                if own is None:  # a draw never built (cached_only): a cell never trained
                    tasks.append((str(work), asdict(cfg), None, None, None, seed, name))
                    continue
                human = {"robot only": None, "robot + random": own["random"],
                         "robot + mined": own["mined"]}[stream]
                tasks.append((str(work), asdict(cfg), str(own["robot"].path),
                              None if human is None else str(human),
                              str(data["heldout"].path), seed, name))
            meta.append((scale, stream, d, stream != "robot only"))
    return tasks, meta


def grid_rows(cfg: CotrainConfig, tasks: list, meta: list, results: list,
              missing: list | None = None) -> list[dict]:
    """One row per (scale, stream) from its cells' results (None: never trained, named in
    ``missing``; a (scale, stream) with no cell is left out)."""
    if missing is not None:
        missing += [t[6] for t, r in zip(tasks, results, strict=True) if r is None]
    rows, n = [], len(cfg.seeds)
    for i, (scale, stream, d, human) in enumerate(meta):
        got = [(seed, r) for seed, r in zip(cfg.seeds, results[i * n:(i + 1) * n],
                                            strict=True) if r is not None]
        if not got:
            continue
        # the sizes of the draws these seeds trained on (each seed its own draw)
        sizes = _with_draws(d["episodes"], {k: d["draws"][k] for k in
                                            sorted({draw_of(cfg, seed) for seed, _ in got})})
        rows.append({"scale": scale, "episodes": d["episodes"], "stream": stream,
                     "human_samples": round(sizes["count"]) if human else 0,
                     "robot_samples": sizes["robot_samples"],
                     "target_share": sizes["target_share"], **_summary([r for _, r in got])})
    return rows


# -- flywheel ---------------------------------------------------------------------------------
def _flywheel_task(task: tuple) -> dict:
    """One seed's flywheel and its one-shot arm, each round scored on the test store."""
    import torch

    from simdex.cascade.mine import MineConfig
    from simdex.train.data import load_mined
    from simdex.train.evaluate import evaluate
    from simdex.train.flywheel import FlywheelConfig, flywheel
    from simdex.train.loop import train

    work, cfg_d, robot, pool, heldout, seed, grid_mined = task
    cfg = _config(cfg_d)
    res_file = _flywheel_file(task)
    if (cached := _read_cached(res_file)) is not None:
        return cached | {"cached": True}
    torch.set_num_threads(1)
    t = time.perf_counter()
    out = Path(work) / "flywheel" / res_file.stem.replace("flywheel_", "")
    tc = train_config(cfg, seed)
    fw = flywheel(robot, pool, out, FlywheelConfig(
        rounds=cfg.flywheel_rounds, per_anchor=cfg.per_anchor, k_samples=cfg.k_samples,
        mine=MineConfig(stages=("recall", "rank")), train=tc))
    score = {}
    for r in fw.rounds:
        ev = evaluate(r["model"], heldout, n_samples=cfg.eval_samples, seed=0,
                      k_samples=cfg.k_samples)
        score[f"round {r['round']}"] = ev.to_dict() | {"samples": r["total"],
                                                      "steps": r["steps"]}
    if np.array_equal(load_mined(fw.one_shot, pool)[1], load_mined(grid_mined, pool)[1]):
        # the one-shot arm trains on exactly the grid's mined cell at this scale (same robot
        # store, samples and settings), so that cell's model and scores are this arm's
        score["one-shot"] = {"grid_cell": True, "samples": fw.budget}
    else:
        one = train(robot, out / "one-shot" / "model", human=fw.one_shot, config=tc)
        ev = evaluate(out / "one-shot" / "model", heldout, n_samples=cfg.eval_samples, seed=0,
                      k_samples=cfg.k_samples)
        score["one-shot"] = ev.to_dict() | {"samples": fw.budget, "steps": one.step}
    res = {"seed": seed, "budget": fw.budget, "stopped": fw.stopped, "rounds": fw.rounds,
           "scores": score, "flywheel_s": time.perf_counter() - t}
    atomic_write_json(res_file, res)
    return res


def _flywheel_file(task: tuple) -> Path:
    """A flywheel task's cache file, keyed by its settings and inputs."""
    from simdex.store import Store

    work, cfg_d, robot, _, heldout, seed, _ = task
    cfg = _config(cfg_d)
    key = cell_key(cfg, seed, Store.open(robot), None, Store.open(heldout),
                   extra=["flywheel", cfg.flywheel_rounds, cfg.per_anchor])
    return Path(work) / "cells" / f"flywheel_s{seed}-{key}.json"


def flywheel_tasks(work: Path, cfg: CotrainConfig, data: dict) -> tuple[list, float | None]:
    """One flywheel task per seed at the grid scale nearest ``cfg.flywheel_scale``, and that
    scale (None and no tasks when the flywheel is off)."""
    if cfg.flywheel_rounds < 1:
        return [], None
    scale = min(data["scales"], key=lambda s: abs(s - cfg.flywheel_scale))
    draws = data["scales"][scale]["draws"]
    own = {seed: draws[draw_of(cfg, seed)] for seed in cfg.seeds}
    return [(str(work), asdict(cfg), str(own[seed]["robot"].path), str(data["pool"].path),
             str(data["heldout"].path), seed, str(own[seed]["mined"]))
            if own[seed] is not None else (str(work), asdict(cfg), None, None, None, seed, None)
            for seed in cfg.seeds], scale


def flywheel_result(tasks: list, scale: float | None, data: dict, seeds: list,
                    grid_tasks_: list, grid_results: list,
                    missing: list | None = None) -> dict | None:
    """The flywheel part from its seeds' results (None: never run); a one-shot arm that is
    the grid's mined cell takes that cell's scores."""
    if scale is None:
        return None
    cell = {(t[3], t[5]): r for t, r in zip(grid_tasks_, grid_results, strict=True)}
    got = []
    for t, r in zip(tasks, seeds, strict=True):
        one = r["scores"]["one-shot"] if r is not None else None
        if one is not None and one.get("grid_cell"):
            c = cell.get((t[6], t[5]))
            r = None if c is None else {**r, "scores": {**r["scores"], "one-shot": {
                **{k: v for k, v in c.items() if k not in ("cached", "train_s")},
                "samples": one["samples"], "grid_cell": True}}}
        if r is None:
            if missing is not None:
                missing.append(f"flywheel seed {t[5]}")
            continue
        got.append(r)
    if not got:
        return None
    d = data["scales"][scale]
    return {"scale": scale, "episodes": d["episodes"], "seeds": got}


def _cached_flywheel(task: tuple) -> dict | None:
    if task[2] is None:  # its draw was never built
        return None
    res = _read_cached(_flywheel_file(task))
    return None if res is None else res | {"cached": True}


# -- G1 row -----------------------------------------------------------------------------------
def prepare_g1(work: Path, cfg: CotrainConfig, data_dir: Path,
               cached_only: bool = False) -> dict | None:
    """G1 stores: ``g1_test`` fixed test episodes (the last ids) and nested training subsets
    (per draw, a seeded order of the rest: :func:`draw_of` the ``g1_seeds``); the real EgoDex
    pool; mined and random runs per subset and draw."""
    from simdex.cascade.mine import MineConfig
    from simdex.pool import Pool
    from simdex.sources.lerobot import LeRobotDataset

    src = data_dir / "g1_inspire_pick_bottle"
    if not cfg.g1_train or not (src / "meta" / "info.json").exists():
        return None
    g1 = work / "g1"
    ids = [e.index for e in LeRobotDataset.open(src).episodes]
    test_ids, rest = ids[-cfg.g1_test:], ids[:-cfg.g1_test]
    draws = sorted({draw_of(cfg, s) for s in cfg.g1_seeds})
    order = {k: np.random.default_rng(cfg.seed + k * DRAW_STRIDE).permutation(rest).tolist()
             for k in draws}
    pool = Pool.build(data_dir / "egodex_sample", g1 / "pool", workers=1)
    test = _g1_store(src, g1, "test", test_ids)
    mcfg = MineConfig(stages=("recall", "rank"), per_anchor=cfg.g1_per_anchor)
    out = {"pool": pool, "heldout": test, "scales": {}, "test_episodes": test_ids,
           "subset_cap": mcfg.subset_cap(pool.n_samples)}
    # under cached_only, a draw never prepared was never trained: its seeds' cells are missing
    units = [(str(src), str(g1), asdict(cfg), n, k, order[k][:n]) for n in cfg.g1_train
             for k in draws if not cached_only or _prepared(g1, n, k)]
    built = dict(zip(((u[3], u[4]) for u in units),
                     _map(cfg, _prepare_g1_draw, units, cost=lambda u: u[3]), strict=True))
    for n in cfg.g1_train:
        by = {k: _opened(built.get((n, k))) for k in draws}
        got = [d for d in by.values() if d is not None]
        if not got:
            continue
        # the draws' mean playback rate and united list size: what the section shows
        out.setdefault("human_playback", {})[n] = float(np.mean([d["rate"] for d in got]))
        out.setdefault("united", {})[n] = round(float(np.mean([d["united"] for d in got])))
        out["scales"][n] = _with_draws(n, by)
    out["pool_samples"], out["draw_per_seed"] = pool.n_samples, len(draws) > 1
    valid = np.asarray(pool.sample_valid) > 0
    out["pool_valid"] = int(valid.sum())
    eps = np.unique(pool.sample_episode[valid])
    out["pool_episodes"] = len(eps)
    from collections import Counter
    out["pool_tasks"] = ", ".join(f"{k} {v}" for k, v in
                                  sorted(Counter(pool.column("task")[eps].tolist()).items()))
    return out


def _g1_store(src: Path, g1: Path, name: str, episodes: list[int]):
    """The robot store of ``episodes`` of the G1 dataset ``src`` (its subset dataset kept)."""
    from simdex.robot import RobotStore

    ds = bd.lerobot_subset(src, g1 / f"{name}_ds", episodes)
    return RobotStore.import_dataset(ds, "g1_inspire", g1 / name, workers=1)


def _prepare_g1_draw(unit: tuple) -> dict:
    """One G1 draw's inputs at ``n`` training episodes (picklable: a unit of
    :func:`prepare_g1`): the training store, aligned to the pool, and its mined and
    equal-count random runs."""
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.run import Run
    from simdex.pool import Pool
    from simdex.robot.align import align
    from simdex.train.loop import human_playback

    src, g1, cfg_d, n, k, episodes = unit
    g1, cfg = Path(g1), _config(cfg_d)
    pool = Pool.open(g1 / "pool")
    robot = _g1_store(Path(src), g1, f"train_{n}{_suffix(k)}", episodes)
    align(robot, pool, reuse=True)
    mined = g1 / "runs" / f"mined_{n}{_suffix(k)}"
    info = mine(robot, pool, mined, MineConfig(stages=("recall", "rank"),
                                               per_anchor=cfg.g1_per_anchor))
    count = Run.open(mined).mined.num_rows
    rnd = g1 / "runs" / f"random_{n}{_suffix(k)}"
    _random_run(pool, count, cfg.seed + k * DRAW_STRIDE, rnd)
    overlap = len(np.intersect1d(Run.open(mined).samples(), Run.open(rnd).samples()))
    return {"robot": str(robot.path), "mined": str(mined), "random": str(rnd), "count": count,
            "robot_samples": robot.n_samples, "target_share": overlap / max(count, 1),
            "rate": human_playback(robot, train_config(cfg, cfg.seed)),
            "united": info.get("subset", {}).get("united", 0)}


def g1_result(g: dict, rows: list[dict]) -> dict | None:
    """The G1 part from its grid rows."""
    if not rows:
        return None
    for r in rows:
        r["overlap_mined_random"] = r.pop("target_share")
    return {"rows": rows, "pool_samples": g["pool_samples"], "pool_valid": g["pool_valid"],
            "pool_episodes": g["pool_episodes"], "pool_tasks": g["pool_tasks"],
            "test_episodes": g["test_episodes"], "test_samples": g["heldout"].n_samples,
            "subset_cap": g.get("subset_cap"), "united": g.get("united", {}),
            "human_playback": g.get("human_playback", {}),
            "draw_per_seed": g.get("draw_per_seed", False)}


def _job(job: tuple) -> dict:
    """One unit of the benchmark's single work list: ``("cell", task)`` or
    ``("flywheel", task)`` (picklable)."""
    kind, task = job
    return _flywheel_task(task) if kind == "flywheel" else _cell(task)


def _job_cost(job: tuple) -> float:
    kind, task = job
    if kind == "flywheel":  # its rounds' trainings, each like the grid's mined cell
        return _config(task[1]).flywheel_rounds * _cell_cost(task[:3] + (task[6],))
    return _cell_cost(task)


def results_file(work: str | Path, cached_only: bool = False) -> Path:
    """Where a run's results go: ``results.json``; a ``cached_only`` view of the cache goes
    to ``results-cached.json``, so it never replaces the record (times included) of the run
    that trained the cells."""
    return Path(work) / ("results-cached.json" if cached_only else "results.json")


def run_benchmark(work: str | Path, cfg: CotrainConfig, data_dir: Path = G1_DATA,
                  cached_only: bool = False) -> dict:
    """The grid, the flywheel and the G1 row; returns everything the section shows.

    Their trainings are one work list on ``cfg.workers`` processes, longest first, so no
    worker idles while another part's last training finishes. ``cached_only``: train nothing;
    show the cells already in ``work``'s cache and name the others in ``missing`` (a run cut
    short keeps what it finished). Written to :func:`results_file`."""
    work = Path(work)
    t0 = time.perf_counter()
    data = prepare(work, cfg, cached_only)
    g = prepare_g1(work, cfg, data_dir, cached_only)
    prep_s = time.perf_counter() - t0
    cfg_g1 = replace(cfg, seeds=cfg.g1_seeds)
    g_tasks, g_meta = grid_tasks(work, cfg, data)
    f_tasks, f_scale = flywheel_tasks(work, cfg, data)
    g1_tasks, g1_meta = (grid_tasks(work / "g1", cfg_g1, g) if g is not None and g["scales"]
                         else ([], []))
    jobs = ([("cell", t) for t in g_tasks] + [("flywheel", t) for t in f_tasks]
            + [("cell", t) for t in g1_tasks])
    if cached_only:
        done = [_cached_flywheel(t) if k == "flywheel" else _cached(t) for k, t in jobs]
    else:
        done = _map(cfg, _job, jobs, _job_cost)
    grid_res = done[:len(g_tasks)]
    fly_res = done[len(g_tasks):len(g_tasks) + len(f_tasks)]
    g1_res = done[len(g_tasks) + len(f_tasks):]
    missing: list = []
    cells = grid_rows(cfg, g_tasks, g_meta, grid_res, missing)
    fly = flywheel_result(f_tasks, f_scale, data, fly_res, g_tasks, grid_res, missing)
    g1 = None
    if g is not None:
        miss: list = []
        g1 = g1_result(g, grid_rows(cfg_g1, g1_tasks, g1_meta, g1_res, miss))
        missing += [f"G1 {m}" for m in miss]
        missing += [f"G1 {n} episodes (all arms)" for n in cfg.g1_train if n not in g["scales"]]

    def busy(results: list, key: str) -> float:  # worker seconds this invocation spent
        return float(sum(r.get(key, 0.0) for r in results
                         if r is not None and not r.get("cached")))

    out = {"config": asdict(cfg), "prep_s": prep_s, "grid_s": busy(grid_res, "train_s"),
           "flywheel_s": busy(fly_res, "flywheel_s"), "g1_s": busy(g1_res, "train_s"),
           "train_wall_s": time.perf_counter() - t0 - prep_s,
           "missing": missing, "cached_only": cached_only,
           "cells": cells, "flywheel": fly, "g1": g1,
           "total_s": time.perf_counter() - t0, "load_avg": os.getloadavg()[0],
           "pool_samples": data["pool"].n_samples, "heldout_samples": data["heldout"].n_samples}
    atomic_write_bytes(results_file(work, cached_only), json.dumps(out, indent=1).encode())
    return out


# -- statistics -------------------------------------------------------------------------------
def t_interval(x, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and two-sided ``level`` t-interval of a sample ``x`` (n ≥ 2; NaN bounds else)."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    m = float(x.mean())
    if len(x) < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return m, m - h, m + h


def paired_gain(cells: list[dict], metric: str, scale, better: str = "robot + mined",
                worse: str = "robot + random") -> dict:
    """Per-seed relative gain (%) of ``better`` over ``worse`` at one scale (same seeds)."""
    by = {c["stream"]: c for c in cells if c["scale"] == scale}
    if worse not in by or better not in by:
        return None

    def per_seed(row: dict) -> dict:
        return dict(zip(row.get("seeds_used", range(len(row[f"{metric}_seeds"]))),
                        row[f"{metric}_seeds"], strict=True))

    wa, wb = per_seed(by[worse]), per_seed(by[better])
    common = sorted(set(wa) & set(wb))
    if not common:
        return None
    a = np.array([wa[k] for k in common])
    b = np.array([wb[k] for k in common])
    g = 100.0 * (a - b) / a
    m, lo, hi = t_interval(g)
    diff = a - b
    return {"gain": m, "lo": lo, "hi": hi, "seeds": g.tolist(), "seed_ids": common,
            "diff_mean": float(diff.mean()),
            "diff_sd": float(diff.std(ddof=1)) if len(diff) > 1 else 0.0,
            "beyond_std": bool(diff.mean() > max(by[worse][metric][1], by[better][metric][1])),
            "wins": int((diff > 0).sum()), "n": len(diff)}


def crossing(scales: np.ndarray, errs: np.ndarray, target: float) -> float:
    """The scale at which the error curve ``errs`` (over ``scales``, ascending) first falls to
    ``target``, linear in log2(scale); inf if it never does, 0 if it starts below."""
    x = np.log2(scales)
    if errs[0] <= target:
        return 0.0
    for i in range(len(x) - 1):
        if errs[i + 1] <= target:
            f = (errs[i] - target) / (errs[i] - errs[i + 1])
            return float(2 ** (x[i] + f * (x[i + 1] - x[i])))
    return float("inf")


def robot_saving(cells: list[dict], metric: str = HEADLINE, at: float = 0.5,
                 n_boot: int = 2000, seed: int = 0) -> dict | None:
    """How much robot data robot + random needs to match robot + mined at ``at``×.

    The saving factor is ``s* / at``, where ``s*`` is where the seed-mean robot + random curve
    reaches robot + mined's seed-mean error at ``at``. Its interval: a bootstrap over seeds
    (seed indices resampled with replacement, the same for both arms, since a seed is paired),
    percentiles 2.5 and 97.5 (order statistics, so a bound among the curves that never reach
    the target is infinite, not an interpolation between infinities); a curve that never
    reaches the target counts as infinite.
    """
    by = {(c["scale"], c["stream"]): c for c in cells}
    scales = np.array(sorted(s for s, st in by if st == "robot + random"))
    if (at, "robot + mined") not in by or len(scales) < 2:
        return None

    def per_seed(row: dict) -> dict:
        return dict(zip(row.get("seeds_used", range(len(row[f"{metric}_seeds"]))),
                        row[f"{metric}_seeds"], strict=True))

    rows = [per_seed(by[(s, "robot + random")]) for s in scales]
    m_row = per_seed(by[(at, "robot + mined")])
    common = sorted(set(m_row).intersection(*[set(r) for r in rows]))
    if not common:
        return None
    rnd = np.array([[r[k] for k in common] for r in rows])                     # (S, n)
    mined = np.array([m_row[k] for k in common])                                # (n,)
    point = crossing(scales, rnd.mean(1), float(mined.mean())) / at
    rng = np.random.default_rng(seed)
    n = rnd.shape[1]
    boot = []
    for _ in range(n_boot):
        i = rng.integers(0, n, n)
        boot.append(crossing(scales, rnd[:, i].mean(1), float(mined[i].mean())) / at)
    boot = np.array(boot)
    per_seed = [crossing(scales, rnd[:, j], float(mined[j])) / at for j in range(n)]
    lo, hi = np.quantile(boot, [0.025, 0.975], method="inverted_cdf")
    return {"factor": point, "lo": float(lo), "hi": float(hi), "per_seed": per_seed,
            "max_factor": float(scales[-1] / at), "min_factor": float(scales[0] / at),
            "at": at, "metric": metric}


# -- the section ------------------------------------------------------------------------------
def _cache_counts(res: dict) -> tuple[int, int, int, int]:
    """``(cached, n)`` grid and G1 models, then ``(cached, n)`` flywheels, of a run: those
    taken from the cell cache, and all."""
    rows = res["cells"] + (res["g1"]["rows"] if res.get("g1") else [])
    fly = (res.get("flywheel") or {"seeds": []})["seeds"]
    return (sum(r.get("cached", 0) for r in rows), sum(r["n_seeds"] for r in rows),
            sum(bool(s.get("cached")) for s in fly), len(fly))


def _train_total(res: dict) -> float:
    """Training and scoring seconds summed over every model of a run, cached ones at the time
    their own training took."""
    rows = res["cells"] + (res["g1"]["rows"] if res.get("g1") else [])
    total = sum(r.get("train_s_sum", r["train_s"] * r["n_seeds"]) for r in rows)
    fly = res.get("flywheel") or {"seeds": []}
    return total + sum(s.get("flywheel_s", 0.0) for s in fly["seeds"])


def _cached_line(res: dict) -> str:
    """How many models this invocation trained, and the training time summed over all."""
    total, fly = _train_total(res), res.get("flywheel") or {"seeds": []}
    cached, n, cached_fly, _ = _cache_counts(res)
    if not cached and not cached_fly:
        return f"Training and scoring time summed over all models: {total:.0f} s."
    return (f"{cached} of {n} grid and G1 models and {cached_fly} of {len(fly['seeds'])} "
            "flywheels were trained by an earlier invocation on the same --work with the same "
            "settings and inputs (the cell cache), so the times above are this invocation's; "
            f"training and scoring time summed over all models: {total:.0f} s.")


def _wall(res: dict) -> str:
    # results written before the single work list timed the parts one after another
    wall = res.get("train_wall_s", res["grid_s"] + res["flywheel_s"] + res["g1_s"])
    return f"{wall:.0f}"


def _fs(sav: dict, key: str) -> str:
    return _factor(sav[key], sav["max_factor"], sav["min_factor"])


def _pm(v: tuple[float, float], mult: float = 1e3) -> str:
    return f"{v[0] * mult:.3f} ± {v[1] * mult:.3f}"


def _factor(x: float, cap: float, floor: float = 0.25) -> str:
    """A saving factor; beyond the grid as a bound (``cap``: largest scale / 0.5; ``floor``:
    smallest scale / 0.5, where random already matches at the smallest scale)."""
    if np.isinf(x):
        return f"> {cap:g}×"
    if x == 0:
        return f"≤ {floor:g}×"
    return f"{x:.2f}×"


def _table_rows(cells: list[dict], scale_label) -> list[dict]:
    rows = []
    for r in cells:
        rows.append({
            "robot eps": r["episodes"], "scale": scale_label(r), "arm": r["stream"],
            "human samples": r["human_samples"],
            "steps used (early stops)": f"{r['steps'][0]:.0f} ({r['stopped_early']}/"
                                        f"{r['n_seeds']})",
            "validation": "/".join(r["val_rule"]),
            "42-D MSE 1 sample": _pm(r["mse_shared"]),
            "42-D MSE mean of K": _pm(r["mse_mean_shared"]),
            "42-D energy score": _pm(r["es_shared"], 1e2),
            "42-D const. mean / held state": f"{r['baseline_mean_shared'][0] * 1e3:.3f} / "
                                             f"{r['baseline_hold_shared'][0] * 1e3:.3f}",
            "88-D MSE mean of K": _pm(r["mse_mean_all"]),
            "88-D const. mean / held state": f"{r['baseline_mean_all'][0] * 1e3:.2f} / "
                                             f"{r['baseline_hold_all'][0] * 1e3:.2f}"})
    return rows


def _beats_baselines(cells: list[dict], metric: str, base: str) -> tuple[int, int, list[str]]:
    """Cells whose mean ``metric`` is below both trivial baselines: ``(count, n, the others
    named as "arm at scale")``."""
    below = [c[metric][0] < min(c[f"baseline_mean_{base}"][0], c[f"baseline_hold_{base}"][0])
             for c in cells]
    return sum(below), len(cells), [f"{c['stream']} at {c['scale']:g}x"
                                    for c, b in zip(cells, below, strict=True) if not b]


def targets(res: dict) -> list[dict]:
    """The issue's targets, each met or not from the measured numbers."""
    cells = res["cells"]
    scales = sorted({c["scale"] for c in cells})
    by = {(c["scale"], c["stream"]): c for c in cells}
    out = []
    ok42, n, not42 = _beats_baselines(cells, HEADLINE, "shared")
    ok88, _, not88 = _beats_baselines(cells, "mse_mean_all", "all")
    out.append({"target": "every trained arm beats both trivial baselines",
                "measured": f"42-D mean-of-K MSE below both at {ok42}/{n} cells; 88-D at "
                            f"{ok88}/{n}"
                            + (f" (not below: 42-D {', '.join(not42) or 'none'}; 88-D "
                               f"{', '.join(not88) or 'none'})" if not42 or not88 else ""),
                "met": "met" if ok42 == n and ok88 == n else "not met"})
    all_scales = tuple(res["config"]["scales"])
    ro_s = [s for s in scales if (s, "robot only") in by]
    ro = [by[(s, "robot only")][HEADLINE][0] for s in ro_s]
    falls = sum(b < a for a, b in zip(ro, ro[1:], strict=False))
    whole = len(ro_s) == len(all_scales)
    out.append({"target": f"robot-only error falls from {all_scales[0]:g}x to "
                          f"{all_scales[-1]:g}x",
                "measured": ", ".join(f"{v * 1e3:.3f} ({s:g}x)" for s, v in zip(ro_s, ro,
                                                                               strict=True))
                            + f" (x1e3); falls at {falls}/{len(ro) - 1} steps"
                            + ("" if whole else "; not every scale finished"),
                "met": "met" if whole and ro[-1] < ro[0] and falls >= len(ro) - 2
                       else "not met"})
    pg = {s: p for s in scales if (p := paired_gain(cells, HEADLINE, s)) is not None}
    beyond = [s for s in pg if pg[s]["beyond_std"]]
    # beside it, not instead: the paired reading, which removes what both arms of a seed share
    # (its draw of demonstrations)
    paired = [s for s in pg if pg[s]["diff_mean"] > pg[s]["diff_sd"] > 0]
    out.append({"target": "mined beats random beyond one std at every scale",
                "measured": f"at {len(beyond)} of {len(all_scales)} scales "
                            f"({', '.join(f'{s:g}x' for s in beyond) or 'none'}; "
                            f"{len(pg)} measured); the mean paired difference beyond the std "
                            f"of the paired differences at {len(paired)} "
                            f"({', '.join(f'{s:g}x' for s in paired) or 'none'})",
                "met": "met" if len(beyond) == len(all_scales) else "not met"})
    low, high = ([pg[s]["gain"] for s in side] for side in rq2_sides(pg))
    if low and high:
        gl, gh = float(np.mean(low)), float(np.mean(high))
        measured = f"{gl:+.1f}% against {gh:+.1f}%"
        noise = False
        if (d := rq2_per_seed(pg)) is not None:
            noise = d[1] <= 0 <= d[2]
            measured += (f" (per seed, the gain at ≤ 0.5x less the gain at ≥ 2x: "
                         f"{d[0]:+.1f} points [{d[1]:+.1f}, {d[2]:+.1f}], 95% t-interval"
                         + (", so the order is within seed noise" if noise else "")
                         + ")")
        why = rq2_against_robot_only(cells)
        if gl <= gh and why is not None:
            (ml, mh), (rl, rh) = why["robot + mined"], why["robot + random"]
            measured += (f"; why, against robot only (paired by seed, mean over scales): "
                         f"mined {ml:+.1f}% at ≤ 0.5x and {mh:+.1f}% at ≥ 2x, random "
                         f"{rl:+.1f}% and {rh:+.1f}%"
                         + (f": the gap is wider at ≥ 2x because random's gain falls by more "
                            f"({rl - rh:.1f} points) than mined's ({ml - mh:.1f})"
                            if rl - rh > ml - mh else "")
                         + (", random data being worse than none there" if rh < 0 else "")
                         + ("; against robot only, mined data does help most where robot "
                            "data is scarce, but the paper's baseline is equal random human "
                            "data" if ml > mh else ""))
        out.append({"target": "gain at ≤ 0.5x above gain at ≥ 2x (RQ2)",
                    "measured": measured,
                    "met": ("not met" if gl <= gh else
                            "met by the means, within seed noise" if noise else "met")})
    sav = robot_saving(cells)
    if sav:
        out.append({"target": "robot-data saving factor measured",
                    "measured": f"{_fs(sav, 'factor')} (95% bootstrap "
                                f"{_fs(sav, 'lo')} – "
                                f"{_fs(sav, 'hi')}); paper 4×",
                    "met": "met"})
    fly = res.get("flywheel")
    if fly:
        last = max((r for s in fly["seeds"] for r in s["scores"] if r.startswith("round")),
                   key=lambda k: int(k.split()[1]))
        a = np.array([s["scores"][last][HEADLINE] for s in fly["seeds"] if last in s["scores"]])
        b = np.array([s["scores"]["one-shot"][HEADLINE] for s in fly["seeds"]
                      if last in s["scores"]])
        met = a.mean() <= b.mean()
        measured = (f"{last}: {a.mean() * 1e3:.3f} against {b.mean() * 1e3:.3f} (x1e3), "
                    f"adaptive lower on {(a <= b).sum()}/{len(a)} seeds")
        eff = budget_effect(fly)
        if not met and eff is not None:
            measured += (f"; why: the whole budget against half of it (one-shot against "
                         f"round 1) {eff[0]:+.1f}% [{eff[1]:+.1f}, {eff[2]:+.1f}]"
                         + (", so the half that round 2 re-allocates has no effect "
                            "distinguishable from seed noise here" if eff[1] <= 0 else ""))
        out.append({"target": "adaptive ≤ one-shot at equal budget after 2 rounds",
                    "measured": measured, "met": "met" if met else "not met"})
    g1 = res.get("g1")
    n_g1 = len(res["config"]["g1_train"]) * 3
    out.append({"target": "the G1 row is filled",
                "measured": (f"{len(g1['rows'])} of {n_g1} (size, arm) rows"
                             if g1 else "not run"),
                "met": "met" if g1 and len(g1["rows"]) == n_g1 else "not met"})
    counts = _cache_counts(res)
    cached, minutes = counts[0] + counts[2], res["total_s"] / 60
    total, workers = _train_total(res), res["config"]["workers"]
    default = json.dumps(_read_as_now(res["config"])) == json.dumps(
        asdict(replace(CotrainConfig(), workers=res["config"]["workers"])))
    out.append({"target": "the whole default run ≤ 45 min on this machine",
                "measured": (f"{minutes:.1f} min" if default and not cached else
                             f"{minutes:.1f} min, not a default run's time: "
                             + (f"{cached} of its trainings came from the cell cache "
                                f"(their own recorded times sum to {total:.0f} s: "
                                f"{total / workers / 60:.0f} min on {workers} fully busy "
                                "processes)"
                                if cached else "other settings")),
                "met": "met" if default and not cached and minutes <= 45 else "not met"})
    return out


def reading(res: dict) -> list[str]:
    """Sentences that read the measured numbers (written from them, not by hand)."""
    cells = res["cells"]
    scales = sorted({c["scale"] for c in cells})
    by = {(c["scale"], c["stream"]): c for c in cells}
    lines = []
    ro_s = [s for s in scales if (s, "robot only") in by]
    ro = [by[(s, "robot only")][HEADLINE][0] for s in ro_s]
    falls = sum(b < a for a, b in zip(ro, ro[1:], strict=False))
    lines.append("- Scarcity axis: robot-only 42-D error (mean of K) "
                 + " → ".join(f"{v * 1e3:.3f}" for v in ro) + f" (x1e3) from {ro_s[0]:g}x to "
                 f"{ro_s[-1]:g}x"
                 + f"; it falls at {falls} of {len(ro) - 1} steps"
                 + ((" and overall, so more robot data helps"
                     + (", if not at every step." if falls < len(ro) - 1 else "."))
                    if ro[-1] < ro[0] else
                    " and not overall, so the axis does not make robot data scarce here."))
    stops = sum(c["stopped_early"] for c in cells)
    total = sum(c["n_seeds"] for c in cells)
    best = {st: ", ".join(f"{by[(s, st)]['best_step'][0]:.0f}" if (s, st) in by else "–"
                          for s in scales) for st in STREAMS}
    cap = res['config']['max_steps']
    lines.append(f"- Convergence: {stops} of {total} cells ended by early stopping"
                 + (f", the rest at the {cap}-step cap" if stops < total else
                    f", none at the {cap}-step cap") + ". The kept (best validation) "
                 f"step, mean over seeds, from the smallest to the largest scale: robot only "
                 f"{best['robot only']}; + random {best['robot + random']}; + mined "
                 f"{best['robot + mined']}."
                 + (" Robot only keeps an earlier step than robot + mined at most scales: its "
                    "validation loss on held-out robot data turns up sooner (the policy "
                    "overfits a few demonstrations quickly), and the human stream delays that."
                    if sum(by[(s, "robot only")]["best_step"][0]
                           < by[(s, "robot + mined")]["best_step"][0] for s in scales
                           if (s, "robot only") in by and (s, "robot + mined") in by)
                    > len(scales) / 2 else ""))
    capped = [s for s in scales if any((s, st) in by and by[(s, st)]["stopped_early"]
                                       < by[(s, st)]["n_seeds"] for st in STREAMS)]
    if capped:
        def n_cap(s, st):
            c = by.get((s, st))
            return 0 if c is None else c["n_seeds"] - c["stopped_early"]

        lines.append("- The cap ended training at " + ", ".join(
            f"{s:g}x (robot only {n_cap(s, 'robot only')}, + random "
            f"{n_cap(s, 'robot + random')}, + mined {n_cap(s, 'robot + mined')} of "
            f"{len(res['config']['seeds'])} seeds)"
            for s in capped)
            + ". A gain read at those scales is provisional: an arm cut by the cap might "
            "still have improved, and the arm with the more varied data (random) needs the "
            "more steps. A rerun with a higher --max-steps settles it.")
    r42 = [c[HEADLINE][0] / min(c["baseline_mean_shared"][0], c["baseline_hold_shared"][0])
           for c in cells]
    r88 = [c["mse_mean_all"][0] / min(c["baseline_mean_all"][0], c["baseline_hold_all"][0])
           for c in cells]
    lines.append(f"- Trivial baselines: a trained arm's 42-D error is {min(r42):.2f}–"
                 f"{max(r42):.2f}× the better trivial predictor's on the same entries, its 88-D "
                 f"error {min(r88):.2f}–{max(r88):.2f}×"
                 + (" (below 1 = the model is better)." if min(r42) < 1 or min(r88) < 1
                    else ".")
                 + " The held state is the strong one on the 88 dims: over a 1 s chunk the "
                 "commanded joints stay near the measured ones. "
                 + (f"Each arm regresses the chunk relative to the held state, so a policy at "
                    f"its target's mean predicts the held state; the ratio shows what the "
                    f"{sum(x < 1 for x in r42)} of {len(r42)} (42-D) and "
                    f"{sum(x < 1 for x in r88)} of {len(r88)} (88-D) cells below 1 learnt "
                    f"beyond it, and where it is above 1, that the policy's errors from a few "
                    f"demonstrations outweigh what it learnt."
                    if res["config"].get("target", "absolute") == "relative" else
                    "The policy predicts the chunk in absolute normalised units with no path "
                    "that copies the state, so it has to learn that near-identity from a few "
                    "demonstrations.")
                 + " Gains between arms compare policies that holding the state would beat "
                 "wherever the ratio is above 1.")
    pg = {s: p for s in scales if (p := paired_gain(cells, HEADLINE, s)) is not None}
    lines.append("- RQ1, mined against random (paired by seed, 42-D mean of K): "
                 + ", ".join(f"{pg[s]['gain']:+.1f}% [{pg[s]['lo']:+.1f}, {pg[s]['hi']:+.1f}] "
                             f"at {s:g}x" for s in pg)
                 + f"; mined lower on {sum(p['wins'] for p in pg.values())} of "
                 f"{sum(p['n'] for p in pg.values())} paired seeds.")
    vs_ro = {s: paired_gain(cells, HEADLINE, s, worse="robot only") for s in scales}
    vs_rr = {s: paired_gain(cells, HEADLINE, s, better="robot + random", worse="robot only")
             for s in scales}

    def g(p: dict | None) -> str:
        return "–" if p is None else f"{p['gain']:+.1f}%"

    lines.append("- Against robot only: mined "
                 + ", ".join(g(vs_ro[s]) for s in scales)
                 + "; random " + ", ".join(g(vs_rr[s]) for s in scales)
                 + f" (at {', '.join(f'{s:g}x' for s in scales)}; positive = lower error than "
                 "robot only).")
    sav = robot_saving(cells)
    if sav:
        lines.append(f"- Robot-data saving: robot + random reaches robot + mined's 0.5x error "
                     f"at {_fs(sav, 'factor')} the robot data (bootstrap "
                     f"95%: {_fs(sav, 'lo')} to "
                     f"{_fs(sav, 'hi')}; per seed "
                     + ", ".join(_factor(f, sav["max_factor"], sav["min_factor"])
                                 for f in sav["per_seed"])
                     + "). The paper reports 4×. A factor above "
                     f"{sav['max_factor']:g}× would mean random never catches up within the "
                     "grid.")
    lines.append("- The 88-D error is dominated by the 46 robot dims (joint commands), which "
                 "human samples do not carry (masked), so the human stream moves it much less "
                 "than the 42 shared dims.")
    return lines


def rq2_sides(scales) -> tuple[list, list]:
    """RQ2's two sides of ``scales``: those where robot data is scarce (≤ 0.5x) and those
    where it is plentiful (≥ 2x), each in the given order."""
    scales = list(scales)
    return [s for s in scales if s <= 0.5], [s for s in scales if s >= 2]


def rq2_per_seed(pg: dict) -> tuple[float, float, float] | None:
    """RQ2 per seed: each seed's mean gain (%) at the scales ≤ 0.5x less its mean gain at those
    ≥ 2x, from :func:`paired_gain` per scale (``pg``: scale -> its result); mean and 95 %
    t-interval over the seeds measured at every one of those scales, None with fewer than 2.
    With a draw of demonstrations per seed, a seed is one replicate of the whole grid."""
    low, high = rq2_sides(pg)
    if not low or not high:
        return None
    per = [dict(zip(pg[s]["seed_ids"], pg[s]["seeds"], strict=True)) for s in low + high]
    common = sorted(set(per[0]).intersection(*per[1:]))
    if len(common) < 2:
        return None
    d = [np.mean([p[k] for p in per[:len(low)]]) - np.mean([p[k] for p in per[len(low):]])
         for k in common]
    return t_interval(d)


def rq2_against_robot_only(cells: list[dict]) -> dict | None:
    """Each human arm's paired gain (%) over robot only, the mean over the scales ≤ 0.5x and over
    those ≥ 2x: ``{arm: (low, high)}``, or None where a side has no scale. RQ2 compares mined
    with random; this splits that gap into what each arm does against no human data."""
    scales = sorted({c["scale"] for c in cells})
    out = {}
    for arm in ("robot + mined", "robot + random"):
        g = {s: p["gain"] for s in scales
             if (p := paired_gain(cells, HEADLINE, s, better=arm, worse="robot only"))}
        low, high = ([g[s] for s in side] for side in rq2_sides(g))
        if not low or not high:
            return None
        out[arm] = (float(np.mean(low)), float(np.mean(high)))
    return out


def budget_effect(fly: dict) -> tuple[float, float, float] | None:
    """What the second half of the human budget is worth at the flywheel's scale: the paired
    gain (%) of the one-shot arm (whole budget) over round 1 (the same rule, half of it), mean
    and 95 % t-interval over seeds; None without both. Round 2 only re-allocates that half, so
    an interval around 0 bounds what any allocation of it can show."""
    have = [s for s in fly["seeds"] if "round 1" in s["scores"] and "one-shot" in s["scores"]]
    if len(have) < 2:
        return None
    half = np.array([s["scores"]["round 1"][HEADLINE] for s in have])
    whole = np.array([s["scores"]["one-shot"][HEADLINE] for s in have])
    return t_interval(100 * (half - whole) / half)


def _flywheel_md(fly: dict) -> list[str]:
    seeds = fly["seeds"]
    keys = sorted({k for s in seeds for k in s["scores"] if k.startswith("round")},
                  key=lambda k: int(k.split()[1]))
    rows = []
    one = np.array([s["scores"]["one-shot"][HEADLINE] for s in seeds])
    for k in keys:
        have = [s for s in seeds if k in s["scores"]]
        a = np.array([s["scores"][k][HEADLINE] for s in have])
        samples = int(np.mean([s["scores"][k]["samples"] for s in have]))
        row = {"arm": f"adaptive, {k}", "human samples": samples,
               "42-D MSE mean of K (x1e3)": _pm((a.mean(), a.std(ddof=1) if len(a) > 1
                                                 else 0.0)),
               "42-D energy score (x1e2)": _pm(
                   (np.mean([s["scores"][k]["es_shared"] for s in have]),
                    np.std([s["scores"][k]["es_shared"] for s in have], ddof=1)
                    if len(have) > 1 else 0.0), 1e2)}
        if k == keys[-1]:
            b = np.array([s["scores"]["one-shot"][HEADLINE] for s in have])
            g = t_interval(100 * (b - a) / b)
            row["paired gain over one-shot (%)"] = f"{g[0]:+.1f} [{g[1]:+.1f}, {g[2]:+.1f}]"
        elif k == "round 1":
            row["paired gain over one-shot (%)"] = "round 1 is one-shot at half the budget"
        rows.append(row)
    rows.append({"arm": "one-shot (uniform, whole budget)",
                 "human samples": int(np.mean([s["budget"] for s in seeds])),
                 "42-D MSE mean of K (x1e3)": _pm((one.mean(), one.std(ddof=1)
                                                   if len(one) > 1 else 0.0)),
                 "42-D energy score (x1e2)": _pm(
                     (np.mean([s["scores"]["one-shot"]["es_shared"] for s in seeds]),
                      np.std([s["scores"]["one-shot"]["es_shared"] for s in seeds], ddof=1)
                      if len(seeds) > 1 else 0.0), 1e2)})
    from simdex.bench import table

    spread = [r.get("weight_max_over_mean") for s in seeds for r in s["rounds"][1:]]
    stopped = [s["stopped"] for s in seeds if s["stopped"]]
    return [f"**Flywheel** at {fly['scale']:g}x ({fly['episodes']} episodes per skill; "
            f"`simdex.train.flywheel`, {len(keys)} rounds, seeds {[s['seed'] for s in seeds]}): "
            "round 1 spends half the budget with every anchor alike; round 2 scores the round-1 "
            "policy on the held-out validation windows of the robot training data and gives "
            "each anchor a share of the other half in proportion to the error of its nearest "
            "held-out window. One-shot: one uniform round with the whole budget, from the same "
            "candidate lists. Each model trains to convergence like the grid's cells. "
            + (f"Round-2 anchor weights: the largest is {np.mean(spread):.1f}× the mean "
               "(mean over seeds). " if spread and all(v is not None for v in spread) else "")
            + (f"Stopped early: {'; '.join(stopped)}." if stopped else ""), "",
            table(rows), ""]


def _g1_subset_words(g1: dict, batch: int, per_anchor: int) -> list[str]:
    """The G1 row's mined subset: the pool-share cap and how often the human stream repeats."""
    cap, united = g1.get("subset_cap"), g1.get("united") or {}
    if cap is None or not united:
        return []
    human = [r["human_samples"] for r in g1["rows"] if r["stream"] == "robot + mined"]
    bound = [f"{n} eps ({u:,})" for n, u in sorted(united.items(), key=lambda kv: int(kv[0]))
             if u > cap]
    least = min(human)
    return [f"Mined per anchor: {per_anchor}; the subset holds at most {cap:,} samples "
            f"({cap / g1['pool_samples']:.0%} of the pool: `max_pool_share`, the `mine` "
            "default), and the anchors' lists unite to more at "
            + (", ".join(bound) if bound else "no size") + ". The human stream is half of "
            f"each batch (1:1 streams), so each of {least:,} human samples is drawn about "
            f"{1000 * batch / 2 / least:,.0f} times per 1,000 steps."]


def _g1_vs_robot_words(by: dict, sizes: list) -> list[str]:
    """At which sizes each human arm's mean-of-K error is below robot only's."""
    parts = []
    for arm in ("robot + mined", "robot + random"):
        for metric, label in (("mse_mean_all", "88-D"), ("mse_mean_shared", "42-D")):
            below = [n for n in sizes if (n, arm) in by and (n, "robot only") in by
                     and by[(n, arm)][metric][0] < by[(n, "robot only")][metric][0]]
            parts.append(f"{arm} {label} at " + (", ".join(f"{n}" for n in below) + " eps"
                                                  if below else "no size"))
    return ["Below robot only (mean of K, mean over seeds): " + "; ".join(parts) + ".", ""]


def _g1_val_words(by: dict, sizes: list) -> list[str]:
    """What the early-stopping validation loss says about each arm of the G1 row."""
    if not all("val_loss" in r and np.isfinite(r["val_loss"][0]) for r in by.values()):
        return []
    arms = ("robot only", "robot + random", "robot + mined")
    per = "; ".join(f"{n} eps " + " / ".join(f"{by[(n, a)]['val_loss'][0]:.2f}" for a in arms
                                             if (n, a) in by) for n in sizes)
    worse = all(by[(n, a)]["val_loss"][0] > by[(n, "robot only")]["val_loss"][0]
                for n in sizes for a in arms[1:] if (n, a) in by and (n, arms[0]) in by)
    words = [f"Validation loss (flow matching on the held-out windows of each size's own G1 "
             f"training episodes, the same windows for every arm; robot only / + random / + "
             f"mined): {per}."]
    both = [n for n in sizes if (n, arms[1]) in by and (n, arms[2]) in by]
    lower = sum(by[(n, arms[2])]["val_loss"][0] < by[(n, arms[1])]["val_loss"][0] for n in both)
    words.append(f"Mined ends below random at {lower} of {len(both)} sizes.")
    if worse:
        words.append("Both human arms end above robot only at every size: the human stream "
                     "pulls the policy away from the robot's own data.")
    return [" ".join(words), ""]


def _g1_md(g1: dict, batch: int, per_anchor: int) -> list[str]:
    from simdex.bench import table

    rows = []
    for r in g1["rows"]:
        rows.append({"G1 episodes": r["episodes"], "arm": r["stream"],
                     "human samples": r["human_samples"],
                     "steps (early stops)": f"{r['steps'][0]:.0f} ({r['stopped_early']}/"
                                            f"{r['n_seeds']})",
                     "validation": "/".join(r["val_rule"]),
                     "validation loss": _pm(r["val_loss"], 1) if "val_loss" in r else "",
                     "88-D MSE mean of K (x1e3)": _pm(r["mse_mean_all"]),
                     "88-D const. mean / held state": f"{r['baseline_mean_all'][0] * 1e3:.2f}"
                                                      f" / {r['baseline_hold_all'][0] * 1e3:.2f}",
                     "42-D MSE mean of K (x1e3)": _pm(r["mse_mean_shared"]),
                     "42-D const. mean / held state":
                         f"{r['baseline_mean_shared'][0] * 1e3:.3f} / "
                         f"{r['baseline_hold_shared'][0] * 1e3:.3f}",
                     "mined ∩ random": f"{r['overlap_mined_random']:.0%}"
                     if r["stream"] != "robot only" else ""})
    sizes = sorted({r["episodes"] for r in g1["rows"]})
    pg42 = {n: p for n in sizes if (p := paired_gain(g1["rows"], HEADLINE, n)) is not None}
    pg88 = {n: p for n in sizes if (p := paired_gain(g1["rows"], "mse_mean_all", n))
            is not None}
    by = {(r["episodes"], r["stream"]): r for r in g1["rows"]}
    ro = [by[(n, "robot only")]["mse_mean_all"][0] for n in sizes if (n, "robot only") in by]
    rates = sorted((g1.get("human_playback") or {}).items(), key=lambda kv: int(kv[0]))
    return [f"**Real robot (G1 + Inspire)**: the bundled episodes, trained on "
            f"{'/'.join(str(n) for n in sizes)} of them (a seeded order of the other "
            f"{100 - len(g1['test_episodes'])}"
            + (", each seed its own order" if g1.get("draw_per_seed") else "")
            + f"), tested on {len(g1['test_episodes'])} fixed "
            f"held-out episodes (ids {g1['test_episodes'][0]}–{g1['test_episodes'][-1]}, "
            f"{g1['test_samples']:,} windows); human: mined (Stage I + II, aligned, time "
            f"scales auto) from the bundled real EgoDex pool ({g1['pool_samples']:,} windows, "
            f"{g1['pool_valid']:,} with a valid hand) against an equal random draw"
            + (", its windows played slower by each training store's fitted speed ratio "
               "(`--human-playback auto`, so a human chunk covers what a robot chunk does: "
               + ", ".join(f"{r:.2f}× at {n} eps" for n, r in rates)
               + (", the mean over the seeds' draws" if g1.get("draw_per_seed") else "") + ")"
               if rates else "")
            + ". Errors in G1 units.", "", table(rows), "",
            *_g1_subset_words(g1, batch, per_anchor), "",
            "Paired gain of mined over random: 88-D "
            + ", ".join(f"{pg88[n]['gain']:+.1f}% [{pg88[n]['lo']:+.1f}, {pg88[n]['hi']:+.1f}]"
                        f" at {n} eps" for n in pg88) + "; 42-D "
            + ", ".join(f"{pg42[n]['gain']:+.1f}% [{pg42[n]['lo']:+.1f}, {pg42[n]['hi']:+.1f}]"
                        for n in pg42) + ". Robot-only 88-D error "
            + " → ".join(f"{v * 1e3:.2f}" for v in ro) + " (x1e3).", "",
            *_g1_vs_robot_words(by, sizes),
            *_g1_val_words(by, sizes),
            "What the small pool limits: the real EgoDex sample has "
            f"{g1['pool_valid']:,} windows with a valid hand in {g1['pool_episodes']} episodes "
            f"({g1['pool_tasks']}), so mined and random both draw from those few episodes "
            "(the `mined ∩ random` column: the share of samples in both) and a mined set "
            "cannot be much more relevant than a random one. The row shows whether human "
            "data of this kind helps or hurts the real robot's policy at each robot-data size; "
            "it cannot show the size of a mined-over-random gain at the paper's pool scale.",
            ""]


def _ema_words(c: dict) -> str:
    if not c.get("ema"):
        return "the best check's parameters are kept"
    return (f"the checks score a moving average of the parameters (decay {c['ema']:g}), and "
            "the best check's average is kept and scored")


def _target_words(c: dict) -> str:
    return ("relative to the held state (a − s on the pose dims, the wrist deltas as they are)"
            if c.get("target", "absolute") == "relative" else "in absolute units")


def _patch_words(patch: int) -> str:
    return ("one chunk timestep per action token" if patch == 1 else
            f"{patch} chunk timesteps per action token ({HORIZON // patch} action tokens)")


TITLE = ("## Co-training against robot-data scale: robot only, + random, + mined "
         "(`simdex bench cotrain`)")
"""The section's heading in docs/benchmarks.md."""


def cotrain_markdown(res: dict, figures: bool = True) -> str:
    """The ``cotrain`` section of docs/benchmarks.md (and its figure)."""
    from simdex.bench import table

    c, cells = _read_as_now(res["config"]), res["cells"]
    scales = sorted({x["scale"] for x in cells})
    gain_rows = []
    for s in scales:
        if paired_gain(cells, HEADLINE, s) is None:
            continue
        row = {"scale": f"{s:g}x"}
        for m, label in METRICS.items():
            p = paired_gain(cells, m, s)
            row[f"{label} (%)"] = f"{p['gain']:+.1f} [{p['lo']:+.1f}, {p['hi']:+.1f}]"
        p = paired_gain(cells, HEADLINE, s)
        row["beyond 1 std"] = "yes" if p["beyond_std"] else "no"
        row["mined share of target skills"] = next(x["target_share"] for x in cells
                                                    if x["scale"] == s)
        gain_rows.append(row)
    out = [TITLE, "",
           f"Robot: Shadow-hand demos of {', '.join(bd.TARGETS)}, base {c['base_episodes']} "
           f"episodes per skill at 1x, nested over scales ("
           + (f"each training seed s its own draw of demonstrations, synthetic seed "
              f"{c['seed'] + 1} + {DRAW_STRIDE}·s, and its own random human draw, so the "
              f"spread over seeds includes which demonstrations were collected"
              if c.get("draw_per_seed") else
              f"one draw, seed {c['seed'] + 1}, for every training seed")
           + "), scales "
           f"{', '.join(f'{s:g}x' for s in scales)}; test store {c['heldout_episodes']} other "
           f"episodes per skill (seed {c['seed'] + 2}, {res['heldout_samples']:,} windows, "
           f"{c['eval_samples']} scored per model with K = {c['k_samples']} samples each). Pool: "
           f"{res['pool_samples']:,} synthetic samples (seed {c['seed']}). Policy d_model "
           f"{c['d_model']}, {c['n_layers']} layers, "
           f"{_patch_words(c.get('patch', 1))}"
           + (f", dropout {c['dropout']:g}" if c.get("dropout") else "")
           + f", batch {c['batch_size']}, lr {c['lr']:g}, "
           f"seeds {list(c['seeds'])}, one torch thread per run, {c['workers']} runs at a time. "
           f"Each cell trains to convergence: early stopping on a validation split of its own "
           f"robot training data (a fifth of its episodes, evenly spaced, when it has ≥ 5; else "
           f"the fallback, marked `windows`: the last 10 % of each episode's windows, the 30 "
           f"overlapping ones before them dropped from training"
           + _refit_words(c.get("refit"))
           + f"), checked every "
           f"{c['val_every']} steps, patience {c['patience']}, cap {c['max_steps']} steps; "
           f"{_ema_words(c)}. Mined = Stage I + II, top {c['per_anchor']} per "
           f"anchor; random = equal count. Every arm normalises with the robot data's "
           f"statistics and regresses the chunk {_target_words(c)}; the proprio state holds "
           f"the fingertips, the measured joints and the wrist's last motion d_(t-1) "
           f"(`simdex.train.data`). Test-store scores in original units, mean ± sample std "
           f"(ddof 1) over seeds, MSE x1e3, energy score x1e2; beside them the trivial "
           f"predictors on the same entries (constant training mean; held state: the pose "
           f"held, the wrist still). Times: inputs {res['prep_s']:.0f} s; the trainings, "
           f"one work list on {c['workers']} processes, {_wall(res)} s (worker time: grid "
           f"{res['grid_s']:.0f} s, flywheel {res['flywheel_s']:.0f} s, G1 "
           f"{res['g1_s']:.0f} s); whole benchmark {res['total_s']:.0f} s "
           f"({res['total_s'] / 60:.1f} min); load average at the end {res['load_avg']:.1f}"
           f"{' (other jobs shared the cores)' if res['load_avg'] > c['workers'] + 0.5 else ''}"
           f". {_cached_line(res)}", "",
           table(_table_rows(cells, lambda r: f"{r['scale']:g}x")), "",
           "**Paired gain of mined over random** ((random − mined) / random per seed, mean "
           "[95% t-interval over seeds]; positive = mined better):", "",
           table(gain_rows), ""]
    if res.get("missing"):
        out += [f"**Not finished** ({len(res['missing'])} of this configuration's trainings "
                "are not in the work directory's cache; every number above is from a finished "
                "cell, and a run on the same --work without --cached-only trains only these): "
                + ", ".join(res["missing"]) + ".", ""]
    if res.get("flywheel"):
        out += _flywheel_md(res["flywheel"])
    if res.get("g1"):
        out += _g1_md(res["g1"], c["batch_size"], c["g1_per_anchor"])
    out += ["**Targets** (headline score: 42-D MSE of the mean of K samples):", "",
            table(targets(res)), "", "**Reading.**", "", *reading(res), ""]
    if figures:
        from simdex.bench.plots import FIGURES, scale_figure

        scale_figure(cells, FIGURES / "cotrain_scale.png",
                     keys=(("mse_mean_shared", "shared 42 dims, mean of K"),
                           ("mse_mean_all", "all 88 dims, mean of K")),
                     baselines=(("baseline_hold_shared", "held state"),
                                ("baseline_hold_all", "held state")))
        out += ["![error vs robot-data scale](figures/cotrain_scale.png)", ""]
    return "\n".join(out)


def _refit_words(refit: str | None) -> str:
    """The caption's words for ``CotrainConfig.refit`` (None: a results file from before it)."""
    if refit == "always":
        return ("; after either split the validation only picks the step, and the kept policy "
                "is trained again on every robot training window to that step with the same "
                "seed, initial parameters and schedule, as scikit-learn refits the chosen "
                "model on the whole training set, marked `+ refit`")
    if refit == "fallback":
        return ("; there the validation only picks the step, and the kept policy is trained "
                "again on every window to that step with the same seed and schedule, marked "
                "`windows + refit`")
    return ""


def register(sub) -> None:
    from simdex.cli.common import fraction

    # the design before issue 41 (its section `cotrain` stays as published); ``simdex bench
    # cotrain`` is now the haystack design (simdex.bench.cotrain_saving)
    p = sub.add_parser("cotrain-v1", help="the earlier co-training design (2026-12-21): "
                       "robot-only / random / mined at a proportional budget")
    add_result_args(p, "out/bench/cotrain")
    p.add_argument("--seeds", type=int, default=None,
                   help="training seeds per cell, each on its own draw of demonstrations "
                   "(default 3; 5 tightens the intervals, about 53 min)")
    p.add_argument("--one-draw", action="store_true",
                   help="every seed on the same draw of demonstrations (the runs before "
                   "2026-12-21): the spread is then the training noise alone")
    p.add_argument("--max-steps", type=int, default=None,
                   help="step cap per trained model (early stopping ends training first)")
    p.add_argument("--base-episodes", type=int, default=None,
                   help="robot episodes per skill at 1x (default 8)")
    p.add_argument("--dropout", type=fraction, default=None,
                   help="attention and residual dropout of every cell's policy (default 0)")
    p.add_argument("--refit", choices=REFITS, default=None,
                   help="train each cell again on all its robot windows to the validated step: "
                   "after every split (always: simdex train's default, better at 2 demos per "
                   "skill and on G1, about 50 min), after the fallback split of < 5 episodes "
                   "only (fallback, the default here: 35 min), or never")
    p.add_argument("--large", action="store_true",
                   help="a larger run (5 seeds, 3 on G1, 512 scored windows, patience 6, "
                   "d_model 64, one timestep per action token, refit always): hours, not the "
                   "default run's half hour")
    p.add_argument("--cached-only", action="store_true",
                   help="train and build nothing: show the cells already trained in --work and "
                   "name the others (a run cut short); results go to results-cached.json, "
                   "never over the run's results.json")
    p.add_argument("--parts", default="grid,flywheel,g1",
                   help="comma-separated parts to run (default all: grid,flywheel,g1); the grid "
                   "always runs")
    p.add_argument("--data", default=str(G1_DATA),
                   help="folder with g1_inspire_pick_bottle/ and egodex_sample/ (G1 row)")
    p.set_defaults(func=_run)


def config_from_args(args) -> CotrainConfig:
    """The :class:`CotrainConfig` that ``simdex bench cotrain``'s flags ask for."""
    cfg = QUICK if args.quick else CotrainConfig()
    if args.large:
        cfg = replace(cfg, seeds=tuple(range(5)), g1_seeds=(0, 1, 2), eval_samples=512,
                      patience=6, d_model=64, d_ff=256, patch=1, refit="always")
    cfg = replace(cfg, workers=args.workers)
    if args.seeds:
        cfg = replace(cfg, seeds=tuple(range(args.seeds)))
    if args.max_steps:
        cfg = replace(cfg, max_steps=args.max_steps)
    if args.base_episodes:
        cfg = replace(cfg, base_episodes=args.base_episodes)
    parts = {p.strip() for p in args.parts.split(",")}
    if "flywheel" not in parts:
        cfg = replace(cfg, flywheel_rounds=0)
    if "g1" not in parts:
        cfg = replace(cfg, g1_train=())
    if args.one_draw:
        cfg = replace(cfg, draw_per_seed=False)
    if args.dropout is not None:
        cfg = replace(cfg, dropout=args.dropout)
    if args.refit is not None:
        cfg = replace(cfg, refit=args.refit)
    return cfg


def _run(args) -> int:
    cfg = config_from_args(args)
    return run_and_publish(args, "cotrain",
                           lambda: run_benchmark(args.work, cfg, Path(args.data),
                                                 args.cached_only),
                           cotrain_markdown,
                           results=results_file(args.work, args.cached_only
                                                and not args.report_only))
