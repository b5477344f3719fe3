"""``simdex bench cotrain``: how much robot data does mining save? (issue 41; RQ1, RQ2)

The design (:mod:`simdex.bench.cotrain_design`): a haystack pool in which each of the three
target skills is about 1 % of the episodes, beside near-confusers of each target; robot
demonstrations of the targets at 0.25× … 4× a base of 16 episodes per skill, each draw its own
demonstrations (nested over scales within a draw), 30 draws at ≤ 0.5× and 10 at ≥ 1×; four arms
(robot only, + random, + mined, + ideal) at one human budget fixed across scales, a human:robot
sweep at 0.5× (its first 10 draws), and today's proportional rule as a secondary arm (at 0.5×,
where its saving is read): 480 cells in the default. Every cell trains to
convergence with :func:`simdex.train.loop.train` (the settings of :mod:`simdex.bench.cotrain`)
and is scored with :func:`simdex.bench.cotrain_metric.score`.

Two test stores: *dev* (every choice) and *final*, built and scored only in the ``final``
phase (:func:`simdex.bench.cotrain_design.open_test_store`); a ``dev`` phase run never opens
it and never writes the benchmarks document. The settings are frozen into ``results.json``
with the RQ2 contrast they declare. Each store holds 16 episodes per skill; a score keeps its
test episodes' error sums, so the intervals resample the test episodes as well as the draws
(:func:`episode_reps`), and a new ``final_round`` draws a new final store once one has been read.

The section is rendered by :mod:`simdex.bench.cotrain_report`. Units: a cell writes
``cells/<name>-<key>.json`` when it is done, keyed by everything its result depends on, so a
killed run resumes without training a finished cell again.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, run_and_publish
from simdex.bench import cotrain_design as cd
from simdex.bench import data as bd
from simdex.bench.cotrain_metric import GROUPS, HEADLINE, headline_of
from simdex.errors import SimdexError
from simdex.io import atomic_write_json, read_json

log = logging.getLogger(__name__)

DESIGN = {"design": "cotrain-saving", "version": 1}
"""Written to ``<work>/design.json``; a work directory without it that holds the earlier
design's runs is refused."""
DRAW_STRIDE = 1000
FINAL_ROUND_STRIDE = 1_000_000
"""Seed offset between the final store's rounds (far from the draws' ``DRAW_STRIDE``)."""
NAME = "cotrain_saving"
"""The section of docs/benchmarks.md this design writes (the earlier design's is ``cotrain``)."""


@dataclass(frozen=True)
class SavingConfig:
    """Sizes and settings of the benchmark (defaults: the published run, sized for ≤ 150
    min on two cores; :data:`QUICK`: ≤ 15 min)."""

    profile: str = "default"
    base_episodes: int = 16              # robot episodes per target skill at 1x
    scales: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
    draws_small: int = 30                # draws at scales <= 0.5x (cheap cells)
    draws_large: int = 10                # draws at scales >= 1x
    pool_samples: int = 2_000_000
    target_share: float = 0.01           # each target skill's share of the pool's episodes
    confuser_share: float = 0.04         # each near-confuser's
    test_episodes: int = 16              # per skill, in the dev and in the final store: the
    #                                      first run's 4 left the test episodes the largest
    #                                      uncertainty (the stores' savings disagreed)
    final_round: int = 1                 # the final store's draw: a new round draws new
    #                                      episodes, once a published reading has read the
    #                                      last (round 0: the 4-episode store of 2026-12-22)
    budget_factor: float = 1.1           # human budget: this x the robot samples at 1x
    sweep_at: float = 0.5
    ratios: tuple[float, ...] = (1.0, 3.0, 10.0)   # human:robot at sweep_at
    sweep_draws: int = 10                # draws at sweep_at that also run the sweep
    per_anchor: int = 10                 # the proportional arm's rule
    proportional: bool = True            # at sweep_at only, where its saving is read
    recall_k: int = 1000                 # Stage I list per anchor; Stage II keeps twice
    #                                      the per_anchor the largest budget needs (the 10:1
    #                                      sweep: ~100 distinct windows per anchor)
    rq2_low: float = 0.5                 # declared before the run: the gain of + mined over
    rq2_high: float = 2.0                #   robot only at <= rq2_low less that at >= rq2_high
    # training and scoring (the fields simdex.bench.cotrain.train_config reads)
    max_steps: int = 1500                # the cosine schedule's length, so a cell at the cap
    #                                      ends a whole schedule; set by the 150-minute budget
    #                                      (480 cells at the measured ~15 ms a step), not by a
    #                                      score; the run reports how many cells reach it
    patience: int = 4
    val_every: int = 50
    val_draws: int = 4
    lr: float = 1e-3
    batch_size: int = 32
    d_model: int = 48
    n_layers: int = 2
    d_ff: int = 192
    patch: int = 3
    target: str = "relative"
    ema: float = 0.99
    refit: str = "fallback"
    dropout: float = 0.0
    eval_samples: int = 288              # test windows scored, ~6 per test episode
    k_samples: int = 16
    seed: int = 0
    g1: bool = True                      # the real-data check (simdex.bench.cotrain's G1 row)
    workers: int = 2
    phase: str = "final"


QUICK = replace(SavingConfig(), profile="quick", base_episodes=4, scales=(0.5, 1.0, 2.0),
                draws_small=4, draws_large=3, pool_samples=200_000, target_share=0.02,
                test_episodes=2, ratios=(1.0, 3.0), proportional=False, max_steps=2000,
                patience=2, eval_samples=64, k_samples=8, g1=False)
"""The quick profile: a smaller haystack (2 % per target), 4 / 3 draws, no proportional arm.
Its first run (2026-12-22, max_steps 400) ended every cell at the cap, 84 of 85 no better than
the held state: the cap is now 2,000 so that early stopping, not the cap, ends a cell. Its
second, on a quiet machine (5 / 3 draws, the proportional arm), took 16.9 min: 85 cells of
1,884 s worker time, of which the proportional arm 259 s and the fifth draw at 0.5x about 370 s,
so both were cut for the 15 minutes."""

RUNTIME = ("workers", "phase", "g1")
"""Fields that change no cell: left out of the frozen settings' digest."""


def episodes(cfg: SavingConfig, scale: float) -> int:
    return max(1, int(round(cfg.base_episodes * scale)))


def draws_at(cfg: SavingConfig, scale: float) -> range:
    return range(cfg.draws_small if scale <= 0.5 else cfg.draws_large)


def frozen(cfg: SavingConfig) -> dict:
    """The settings a published run is scored under, and their digest."""
    from simdex.build import digest

    d = {k: v for k, v in asdict(cfg).items() if k not in RUNTIME}
    rq2 = {"gain": "+ mined over robot only, (robot only - mined) / robot only per draw",
           "contrast": f"mean gain at <= {cfg.rq2_low}x less mean gain at >= {cfg.rq2_high}x",
           "interval": "95 % Welch t-interval over draws"}
    return {"settings": d, "digest": digest(d)[:12], "rq2_declared": rq2}


# -- inputs -----------------------------------------------------------------------------------
def check_work(work: Path) -> None:
    """Refuse a work directory of the earlier design (it would mix its cells and stores)."""
    marker = work / "design.json"
    if marker.exists():
        if read_json(marker) != DESIGN:
            raise SimdexError(f"{marker}: a work directory of another design "
                              f"({read_json(marker)}); pass a new --work")
        return
    old = [p for p in ("runs", "heldout", "cells", "results.json") if (work / p).exists()]
    if old:
        raise SimdexError(f"{work}: a work directory of the earlier cotrain design "
                          f"(2026-12-21: it holds {', '.join(old)} and no design.json); the "
                          "haystack design keeps its own: pass a new --work")
    work.mkdir(parents=True, exist_ok=True)
    atomic_write_json(marker, DESIGN)


def prepare(work: Path, cfg: SavingConfig) -> dict:
    """The pool, the dev store (and in the final phase the final store), and every draw's
    robot stores, mining runs and human streams."""
    from simdex.bench.cotrain import _map
    from simdex.synth import synth_pool

    pool = synth_pool(work / "pool", cfg.pool_samples,
                      cd.haystack_config(cfg.seed, cfg.target_share, cfg.confuser_share),
                      workers=cfg.workers)
    n = cfg.test_episodes
    dev = bd.robot_store(work, f"test_dev_{n}", bd.TARGETS, n, cfg.seed + 2, video=False)
    stores = {"dev": str(dev.path)}
    if cfg.phase == "final":  # built, like opened, in the final phase only
        fin = bd.robot_store(work, f"test_final_{n}_r{cfg.final_round}", bd.TARGETS, n,
                             cfg.seed + 3 + FINAL_ROUND_STRIDE * cfg.final_round, video=False)
        stores["final"] = str(fin.path)
    ref = bd.robot_store(work, f"robot_{episodes(cfg, 1.0)}_d0", bd.TARGETS,
                         episodes(cfg, 1.0), cfg.seed + 1, video=False)
    budget = cd.human_budget(ref.n_samples, cfg.budget_factor)
    units = [(str(work), asdict(cfg), s, d, budget) for s in cfg.scales for d in draws_at(cfg, s)]
    built = _map(cfg, _prepare_unit, units, cost=lambda u: u[2])
    ok = cd.eligible(pool)
    return {"pool": pool, "stores": stores, "budget": budget, "robot_1x": ref.n_samples,
            "units": {(u[2], u[3]): b for u, b in zip(units, built, strict=True)},
            "world": {"shares": cd.world_shares(pool, ok), "eligible": int(ok.sum()),
                      "pool_samples": pool.n_samples,
                      "relevant": float(sum(v for k, v in cd.world_shares(pool, ok).items()
                                            if k in bd.TARGETS))}}


def sweep_draws(cfg: SavingConfig) -> range:
    """The draws at ``sweep_at`` that run the human:robot sweep (the first ``sweep_draws``)."""
    return range(min(cfg.sweep_draws, len(draws_at(cfg, cfg.sweep_at))))


def _tags(cfg: SavingConfig, scale: float, robot_samples: int, budget: int,
          n_anchors: int, draw: int | None = None) -> dict[str, int]:
    """The human budgets of draw ``draw`` at ``scale`` (None: of the scale's fullest draw):
    ``fixed``; at ``sweep_at``, the sweep's ``r<ratio>`` (its first ``sweep_draws`` draws) and
    the proportional rule's ``prop`` (mined only). The sweep and the proportional arm are read
    at ``sweep_at`` only, so the other scales do not train them (240 of the 720 cells the
    default would otherwise have, docs/notes/cotrain_saving.md)."""
    tags = {"fixed": budget}
    if scale == cfg.sweep_at and (draw is None or draw in sweep_draws(cfg)):
        tags |= {f"r{r:g}": int(round(r * robot_samples)) for r in cfg.ratios}
    if cfg.proportional and scale == cfg.sweep_at:
        tags["prop"] = cfg.per_anchor * n_anchors
    return tags


def _prepare_unit(unit: tuple) -> dict:
    """One draw at one scale (picklable): its robot store, its mining run (Stage I + II), and
    the human streams of each budget, each kept when already built."""
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.pool import Pool

    work, cfg_d, scale, d, budget = unit
    work, cfg = Path(work), _config(cfg_d)
    n = episodes(cfg, scale)
    pool = Pool.open(work / "pool")
    robot = bd.robot_store(work, f"robot_{n}_d{d}", bd.TARGETS, n,
                           cfg.seed + 1 + d * DRAW_STRIDE, video=False)
    run = work / "runs" / f"mine_{n}_d{d}"
    if not (run / "run.json").exists():
        mcfg = MineConfig(stages=("recall", "rank"), max_pool_share=None, threads=1,
                          recall=RecallConfig(recall_k=cfg.recall_k))
        # Stage II keeps 2 x per_anchor candidates per anchor, one per pool episode: deep
        # enough lists that the anchors' lists unite to the largest budget asked of them
        anchors = max(1, robot.n_samples // mcfg.anchor_stride)
        need = max(_tags(cfg, scale, robot.n_samples, budget, anchors).values())
        per = min(cfg.recall_k, max(cfg.per_anchor, -(-2 * need // anchors)))
        mine(robot, pool, run, replace(mcfg, per_anchor=per))
    pairs = cd.ranked_pairs(run, robot, pool)
    n_anchors = int(read_json(run / "run.json")["counts"]["anchors"])
    ok = cd.eligible(pool)
    out = {"robot": str(robot.path), "robot_samples": robot.n_samples, "anchors": n_anchors,
           "streams": {}}
    tags = _tags(cfg, scale, robot.n_samples, budget, n_anchors, d)
    for i, (tag, b) in enumerate(tags.items()):
        samples, skills = cd.mined_stream(pairs, b)
        seed = cfg.seed + d * DRAW_STRIDE + 10 * (i + 1)  # each budget its own random draw
        base = {"draw": d, "scale": scale, "budget": b, "tag": tag}
        streams = {"+ mined": cd.write_stream(pool, samples, work / "runs" /
                                              f"mined_{tag}_{n}_d{d}", "mined-budget",
                                              base | {"source": str(run)})}
        info = {"count": int(len(samples)), "precision": cd.precision(pool, samples, skills),
                "mined_relevant": cd.relevant_share(pool, samples)}
        if tag != "prop":
            rnd = cd.random_stream(ok, len(samples), seed)
            ideal = cd.ideal_stream(pool, ok, skills, seed + 1)
            streams["+ random"] = cd.write_stream(pool, rnd, work / "runs" /
                                                  f"random_{tag}_{n}_d{d}", "random",
                                                  base | {"seed": seed})
            streams["+ ideal"] = cd.write_stream(pool, ideal, work / "runs" /
                                                 f"ideal_{tag}_{n}_d{d}", "ideal",
                                                 base | {"seed": seed + 1})
            info |= {"random_relevant": cd.relevant_share(pool, rnd),
                     "ideal_precision": cd.precision(pool, ideal, skills)}
        out["streams"][tag] = info | {"runs": {k: str(v) for k, v in streams.items()}}
    return out


def _config(cfg_d: dict) -> SavingConfig:
    return SavingConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_d.items()})


# -- cells ------------------------------------------------------------------------------------
TRAIN_FIELDS = ("max_steps", "patience", "val_every", "val_draws", "lr", "batch_size",
                "d_model", "n_layers", "d_ff", "patch", "target", "ema", "refit", "dropout")
SCORE_FIELDS = ("eval_samples", "k_samples")


def cell_tasks(work: Path, cfg: SavingConfig, data: dict) -> list[tuple]:
    """Every cell: ``(work, cfg, robot, human run or None, stores, seed, name, meta)``."""
    tasks = []
    for scale in cfg.scales:
        for d in draws_at(cfg, scale):
            u = data["units"][(scale, d)]
            arms: list[tuple[str, str, str | None]] = [("robot only", "", None)]
            for tag, info in u["streams"].items():
                for arm, run in info["runs"].items():
                    arms.append((cd.PROPORTIONAL if tag == "prop" else arm, tag, run))
            for arm, tag, run in arms:
                slug = arm.replace("+ ", "").replace(" ", "_").replace("(", "").replace(")", "")
                name = f"{episodes(cfg, scale)}ep_{slug}{'_' + tag if tag else ''}_d{d}"
                meta = {"scale": scale, "draw": d, "arm": arm, "tag": tag or "none"}
                tasks.append((str(work), asdict(cfg), u["robot"], run, data["stores"], d, name,
                              meta))
    return tasks


def _keys(task: tuple) -> tuple[Path, Path, dict[str, str]]:
    """A cell's result file (keyed by training, scoring and inputs), its model directory
    (keyed by training and inputs: scoring on another store never retrains) and each test
    store's score key (scoring settings and the store's checksum)."""
    from simdex.build import digest
    from simdex.io import sha256_file
    from simdex.store import Store, store_checksum
    from simdex.train.loop import TRAINER_VERSION

    work, cfg_d, robot, human, stores, seed, name, _ = task
    train = [{k: cfg_d[k] for k in TRAIN_FIELDS}, TRAINER_VERSION, seed,
             store_checksum(Store.open(robot)),
             sha256_file(Path(human) / "mined.parquet") if human else None]
    per_store = {w: digest([{k: cfg_d[k] for k in SCORE_FIELDS},
                            store_checksum(Store.open(p))])[:12] for w, p in stores.items()}
    return (Path(work) / "cells" / f"{name}-{digest([train, sorted(per_store.items())])[:12]}"
            ".json", Path(work) / "models" / f"{name}-{digest(train)[:12]}", per_store)


def run_cell(task: tuple) -> dict:
    """Train one cell to convergence and score it on the phase's test stores (picklable).

    A trained model is recorded in ``<model>/cell_train.json`` and each store's score in
    ``<model>/score-<store>-<key>.json``, so the final phase scores the dev phase's models on
    the final store without training or scoring them on the dev store again."""
    import torch

    from simdex.bench.cotrain import train_config
    from simdex.bench.cotrain_metric import score
    from simdex.train.loop import train

    work, cfg_d, robot, human, stores, seed, name, meta = task
    cfg = _config(cfg_d)
    res_file, model, per_store = _keys(task)
    if (got := _read(res_file)) is not None:
        return got | {"cached": True}
    torch.set_num_threads(1)
    t = time.perf_counter()
    done = model / "cell_train.json"
    trained_now = (tr := _read(done)) is None
    if trained_now:
        r = train(robot, model, human=human, config=train_config(cfg, seed))
        tr = {"steps": r.step, "best_step": r.best_step, "stopped_early": r.stopped_early,
              "val_rule": r.validation["rule"], "train_samples": r.validation["train_samples"],
              "train_s": time.perf_counter() - t}
        atomic_write_json(done, tr)
    t_eval = time.perf_counter()
    scores = {}
    for which, path in sorted(stores.items()):
        f = model / f"score-{which}-{per_store[which]}.json"
        if (got := _read(f)) is None:
            store = cd.open_test_store(path, which, cfg.phase)
            got = score(model, store.path, cfg.eval_samples, cfg.k_samples, seed=0)
            atomic_write_json(f, got)
        scores[which] = got
    # train_s: the training's own time, when it ran (the final phase trains nothing)
    res = {"name": name, **meta, "seed": seed, **tr, "scores": scores,
           "trained_now": trained_now, "eval_s": time.perf_counter() - t_eval}
    atomic_write_json(res_file, res)
    return res


def _read(path: Path) -> dict | None:
    """A cached JSON record, or None (absent, or unreadable: named, and made again)."""
    if not path.exists():
        return None
    try:
        return read_json(path)
    except (OSError, ValueError) as e:
        log.warning("%s: unreadable cached record (%s); making it again", path, e)
        return None


def _job(job: tuple) -> dict:
    kind, task = job
    if kind == "g1":
        from simdex.bench.cotrain import _cell

        return _cell(task)
    return run_cell(task)


def _job_cost(job: tuple) -> float:
    kind, task = job
    from simdex.store import Store

    n = Store.open(task[2]).n_samples if task[2] else 0
    return n * (2.0 if task[3] is not None else 1.0)


# -- the run ----------------------------------------------------------------------------------
def results_file(work: str | Path, phase: str) -> Path:
    return Path(work) / ("results.json" if phase == "final" else "results-dev.json")


def run_benchmark(work: str | Path, cfg: SavingConfig, data_dir: Path | None = None) -> dict:
    """Build the world, train and score every cell (on ``cfg.workers`` processes, costliest
    first), analyse; written to :func:`results_file`."""
    from simdex.bench import cotrain as old
    from simdex.bench.cotrain import _map

    if cfg.phase not in cd.PHASES:
        raise SimdexError(f"phase must be one of {cd.PHASES}, not {cfg.phase!r}")
    work = Path(work)
    check_work(work)
    t0 = time.perf_counter()
    data = prepare(work, cfg)
    g1_prep = _g1_prepare(work, cfg, data_dir) if cfg.g1 else None
    prep_s = time.perf_counter() - t0
    tasks = cell_tasks(work, cfg, data)
    jobs = [("cell", t) for t in tasks] + [("g1", t) for t in (g1_prep or {}).get("tasks", [])]
    done = _map(cfg, _job, jobs, _job_cost)
    cells = done[:len(tasks)]
    g1 = None
    if g1_prep:
        rows = old.grid_rows(g1_prep["cfg"], g1_prep["tasks"], g1_prep["meta"], done[len(tasks):])
        g1 = old.g1_result(g1_prep["g"], rows)
    which = "final" if cfg.phase == "final" else "dev"
    streams = {f"{s}|{d}": {"robot_samples": u["robot_samples"], "anchors": u["anchors"],
                            "tags": {t: {k: v for k, v in i.items() if k != "runs"}
                                     for t, i in u["streams"].items()}}
               for (s, d), u in data["units"].items()}
    out = {"design": DESIGN, "phase": cfg.phase, "profile": cfg.profile, "config": asdict(cfg),
           "frozen": frozen(cfg), "scored_on": which, "budget": data["budget"],
           "robot_1x": data["robot_1x"], "world": data["world"], "streams": streams,
           "cells": cells, "analysis": analyse(cells, cfg, which, streams),
           "g1": g1, "prep_s": prep_s, "train_wall_s": time.perf_counter() - t0 - prep_s,
           "trained": int(sum(_trained_now(c) for c in cells)),
           "cell_s": float(sum(c["train_s"] * _trained_now(c) + c["eval_s"] for c in cells
                               if not c.get("cached"))),
           "total_s": time.perf_counter() - t0, "load_avg": os.getloadavg()[0]}
    if cfg.phase == "final":
        out["dev_run"] = dev_run(work, out["frozen"]["digest"])
    atomic_write_json(results_file(work, cfg.phase), out)
    return out


def _trained_now(cell: dict) -> bool:
    """Whether this invocation trained the cell (not read from the cache, nor a model of the
    dev phase scored again; records before ``trained_now`` count as trained unless cached)."""
    return not cell.get("cached") and cell.get("trained_now", True)


def dev_run(work: Path, digest: str) -> dict | None:
    """The timing record of the dev phase that trained the final phase's models
    (``results-dev.json``, under the same frozen settings), or None: the published run's time
    is the dev phase's (world, training, dev scores) plus the final phase's (final scores)."""
    f = results_file(work, "dev")
    try:
        r = read_json(f)
    except (OSError, ValueError):
        return None
    if r.get("frozen", {}).get("digest") != digest:
        log.warning("%s: its settings (digest %s) are not this run's (%s); its time is not "
                    "reported", f, r.get("frozen", {}).get("digest"), digest)
        return None
    keys = ("prep_s", "train_wall_s", "trained", "cell_s", "total_s", "load_avg")
    return {k: r[k] for k in keys} | {"cells": len(r["cells"])}


def _g1_prepare(work: Path, cfg: SavingConfig, data_dir: Path | None) -> dict | None:
    """The earlier design's G1 row as it was (its settings, inputs and cells under
    ``<work>/g1``): a check that real human data does not hurt."""
    from simdex.bench import cotrain as old

    ocfg = replace(old.CotrainConfig(), workers=cfg.workers, flywheel_rounds=0)
    g = old.prepare_g1(work, ocfg, Path(data_dir or old.G1_DATA))
    if g is None or not g["scales"]:
        return None
    ocfg_g1 = replace(ocfg, seeds=ocfg.g1_seeds)
    tasks, meta = old.grid_tasks(work / "g1", ocfg_g1, g)
    return {"g": g, "cfg": ocfg_g1, "tasks": tasks, "meta": meta}


# -- analysis ---------------------------------------------------------------------------------
def _by(cells: list[dict], which: str, metric: str = HEADLINE) -> dict:
    """``{(scale, arm, tag): {draw: score}}``."""
    out: dict = {}
    for c in cells:
        out.setdefault((c["scale"], c["arm"], c["tag"]), {})[c["draw"]] = \
            c["scores"][which][metric]
    return out


def episode_reps(cells: list[dict], which: str, n_boot: int = 2000,
                 seed: int = 0) -> dict | None:
    """``{(scale, arm, tag): {draw: (n_boot,) headline}}``: each cell's headline over
    ``n_boot`` resamples of the test episodes, the same resamples for every cell (they are
    scored on the same windows). None where a cell's score has no per-episode record (runs
    scored before 2026-12-22's second form) or the cells were scored on different windows."""
    recs = [c["scores"][which].get("episodes") for c in cells]
    if not recs or any(r is None for r in recs):
        return None
    first = recs[0]
    if any(r["episode"] != first["episode"] or r["n"] != first["n"] for r in recs):
        log.warning("the cells were scored on different test windows; the intervals resample "
                    "the draws only")
        return None
    w = cd.episode_weights(len(first["episode"]), n_boot, seed)
    out: dict = {}
    for c in cells:
        out.setdefault((c["scale"], c["arm"], c["tag"]), {})[c["draw"]] = \
            headline_of(c["scores"][which], w)
    return out


def analyse(cells: list[dict], cfg: SavingConfig, which: str, streams: dict) -> dict:
    """Savings, efficiencies, paired gains, the RQ2 contrast, the sweep and per-group limits,
    from the cells' results and the streams' sizes (``results.json``'s ``streams``), so a
    section is rendered again from ``results.json`` alone. Where the scores keep their
    per-episode records, the savings' intervals, the paired gains' ``lo_ep``/``hi_ep`` and the
    contrast's resample the test episodes as well as the draws."""
    by = _by(cells, which)
    reps = episode_reps(cells, which, seed=cfg.seed)
    at = cfg.sweep_at

    def sel(b: dict) -> tuple[dict, dict]:
        curve = {s: b[(s, "robot only", "none")] for s in cfg.scales}
        arms = {a: b[(at, a, "fixed")] for a in cd.HUMAN_ARMS}
        if cfg.proportional:
            arms[cd.PROPORTIONAL] = b[(at, cd.PROPORTIONAL, "prop")]
        return curve, arms

    curve, arms = sel(by)
    sav = cd.savings(curve, arms, at=at, seed=cfg.seed, reps=sel(reps) if reps else None)

    def pair(base: tuple, other: tuple) -> dict:
        g = cd.paired(by[base], by[other])
        if reps:
            g["lo_ep"], g["hi_ep"] = cd.paired_boot(reps[base], reps[other], cfg.seed)
        return g

    gains = {}
    for s in cfg.scales:
        ro, g = (s, "robot only", "none"), {}
        for a in cd.HUMAN_ARMS:
            g[f"{a} vs robot only"] = pair(ro, (s, a, "fixed"))
        g["+ mined vs + random"] = pair((s, "+ random", "fixed"), (s, "+ mined", "fixed"))
        g["+ mined vs + ideal"] = pair((s, "+ ideal", "fixed"), (s, "+ mined", "fixed"))
        gains[s] = g

    def rq2_gains(b: dict) -> dict:
        out = {}
        for s in cfg.scales:
            ro, mi = b[(s, "robot only", "none")], b[(s, "+ mined", "fixed")]
            out[s] = {d: (ro[d] - mi[d]) / ro[d] for d in set(ro) & set(mi)}
        return out

    rq2 = cd.contrast(rq2_gains(by), cfg.rq2_low, cfg.rq2_high)
    if reps:
        rq2["lo_ep"], rq2["hi_ep"] = cd.contrast_boot(rq2_gains(reps), cfg.rq2_low,
                                                      cfg.rq2_high, cfg.seed)
    sweep = {}
    for a in cd.HUMAN_ARMS:
        for r in cfg.ratios:
            v = by.get((at, a, f"r{r:g}"), {})
            sweep.setdefault(a, {})[f"{r:g}"] = list(cd.t_interval(list(v.values())))
    sweep["robot only"] = {"0": list(cd.t_interval(list(curve[at].values())))}
    sweep["human samples"] = {f"{r:g}": float(np.mean([
        streams[f"{at}|{d}"]["tags"][f"r{r:g}"]["count"] for d in sweep_draws(cfg)]))
        for r in cfg.ratios}
    table = []
    for (s, a, tag), v in sorted(by.items(), key=lambda kv: (kv[0][0], kv[0][2], kv[0][1])):
        row = {"scale": s, "arm": a, "tag": tag, "draws": len(v),
               HEADLINE: list(cd.t_interval(list(v.values())))}
        for m in (*GROUPS, "mse_mean_shared", "mse_mean_all", f"hold_{HEADLINE}"):
            row[m] = float(np.mean(list(_by(cells, which, m)[(s, a, tag)].values())))
        row["steps"] = float(np.mean([c["best_step"] or c["steps"] for c in cells
                                      if (c["scale"], c["arm"], c["tag"]) == (s, a, tag)]))
        table.append(row)
    return {"savings": sav, "gains": {str(s): g for s, g in gains.items()}, "rq2": rq2,
            "test_episodes": len(cells[0]["scores"][which]["episodes"]["episode"])
            if reps else None,
            "sweep": sweep, "table": table, "limits": limits(cells, cfg, which),
            "mining": mining_quality(streams, cfg)}


def limits(cells: list[dict], cfg: SavingConfig, which: str) -> dict:
    """Per error group, the share of robot only's gap between 0.5x and the largest scale that
    the ideal arm closes at 0.5x: where it closes little, no 42-D human stream reduces that
    part of the error (and the 88-D robot dims are never supervised by a human row)."""
    at, top = cfg.sweep_at, max(cfg.scales)
    out = {}
    for g in (*GROUPS, HEADLINE, "mse_mean_all"):
        b = _by(cells, which, g)
        r0 = np.mean(list(b[(at, "robot only", "none")].values()))
        r1 = np.mean(list(b[(top, "robot only", "none")].values()))
        ideal = np.mean(list(b[(at, "+ ideal", "fixed")].values()))
        out[g] = {"robot_at": float(r0), "robot_top": float(r1), "ideal_at": float(ideal),
                  "closed": float((r0 - ideal) / (r0 - r1)) if r0 != r1 else float("nan")}
    return out


def mining_quality(streams: dict, cfg: SavingConfig) -> dict:
    """Per scale: mined precision (the anchor's own skill) and relevant share, against random's
    relevant share, at the fixed budget (mean over draws)."""
    out = {}
    for s in cfg.scales:
        infos = [streams[f"{s}|{d}"]["tags"]["fixed"] for d in draws_at(cfg, s)]
        out[str(s)] = {k: float(np.mean([i[k] for i in infos])) for k in
                       ("count", "precision", "mined_relevant", "random_relevant",
                        "ideal_precision")}
    return out


# -- CLI --------------------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser("cotrain", help="robot-data saving of mined human data (haystack "
                       "world, four arms, dev/final test stores)")
    add_result_args(p, "out/bench/cotrain_saving")
    p.add_argument("--phase", choices=cd.PHASES, default="final",
                   help="dev: choose settings, scored on the dev store only, the document "
                   "untouched; final (default): the published run, also scored on the final "
                   "store")
    p.add_argument("--draws", type=int, nargs=2, default=None, metavar=("SMALL", "LARGE"),
                   help="draws at <= 0.5x and at >= 1x (default 30 10)")
    p.add_argument("--no-g1", action="store_true", help="leave out the G1 real-data check")
    p.add_argument("--data", default=None,
                   help="folder with g1_inspire_pick_bottle/ and egodex_sample/ (G1 check)")
    p.set_defaults(func=_run)


def config_from_args(args) -> SavingConfig:
    cfg = QUICK if args.quick else SavingConfig()
    cfg = replace(cfg, workers=args.workers, phase=args.phase)
    if args.draws:
        cfg = replace(cfg, draws_small=args.draws[0], draws_large=args.draws[1])
    if args.no_g1:
        cfg = replace(cfg, g1=False)
    return cfg


def _run(args) -> int:
    cfg = config_from_args(args)
    if cfg.phase == "dev":
        args.no_write = True  # a dev run chooses settings: it never publishes
    from simdex.bench.cotrain_report import markdown

    return run_and_publish(args, NAME,
                           lambda: run_benchmark(args.work, cfg,
                                                 Path(args.data) if args.data else None),
                           markdown, results=results_file(args.work, cfg.phase))

