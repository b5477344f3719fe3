"""The co-training benchmark's design: the haystack world, the human arms and budgets, the test
stores' phases, and the statistics of the robot-data saving (issue 41).

- **World** (:func:`haystack_config`): a synthetic pool in which each target skill is about 1 %
  of the episodes, beside near-confusers of each target (:data:`simdex.synth.skills.CONFUSERS`:
  the target's grip, place and orientation, another motion) and the other 11 library skills.
- **Arms** (:data:`ARMS`): robot only; + random, + mined, + ideal at the same human budget. The
  ideal arm is the oracle human stream: for every mined (anchor, sample) pair, one window of the
  anchor's own skill drawn from the generator's pool, so its count and skill mix are mined's and
  its masking is that of every human row. Random and ideal draw from the windows mining may
  return (a valid hand, not idle: :func:`eligible`).
- **Budgets** (:func:`human_budget`): fixed across robot scales at ``budget_factor`` × the robot
  samples at 1×; the human:robot sweep at 0.5×; the proportional rule (``per_anchor`` per
  anchor, the design before issue 41) as a secondary arm.
- **Test stores** (:func:`open_test_store`): a *dev* store for every choice and a *final* store,
  opened only in a run's ``final`` phase.
- **Statistics**: paired per-draw differences with t-intervals (:func:`paired`), the saving
  against robot only interpolated on a log scale with a bootstrap interval over draws
  (:func:`savings`), mining efficiency, and the RQ2 contrast declared in the config.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from simdex.bench.data import TARGETS
from simdex.errors import SimdexError

log = logging.getLogger(__name__)

ARMS = ("robot only", "+ random", "+ mined", "+ ideal")
"""The four arms; the three human arms share one budget per cell."""
HUMAN_ARMS = ARMS[1:]
PROPORTIONAL = "+ mined (proportional)"
"""Secondary arm: the rule before issue 41, ``per_anchor`` mined samples per robot anchor."""
PHASES = ("dev", "final")


# -- world ------------------------------------------------------------------------------------
def haystack_weights(target_share: float = 0.01, confuser_share: float = 0.04
                     ) -> dict[str, float]:
    """Each pool skill's share of the episodes: ``target_share`` for each target,
    ``confuser_share`` for each near-confuser, the rest split evenly among the other skills."""
    from simdex.synth.skills import CONFUSERS, SKILLS

    others = [s for s in SKILLS if s not in TARGETS]
    rest = 1.0 - len(TARGETS) * target_share - len(CONFUSERS) * confuser_share
    if not (0 < target_share and rest > 0):
        raise SimdexError(f"target_share {target_share} and confuser_share {confuser_share} "
                          "leave no share for the other skills")
    return ({s: target_share for s in TARGETS} | {s: confuser_share for s in CONFUSERS}
            | {s: rest / len(others) for s in others})


def haystack_config(seed: int, target_share: float = 0.01, confuser_share: float = 0.04):
    """The pool generator's :class:`simdex.synth.SynthConfig` of the haystack world."""
    from simdex.synth import SynthConfig

    w = haystack_weights(target_share, confuser_share)
    return SynthConfig(seed=seed, skills=tuple(w), weights=tuple(w.values()))


def eligible(pool) -> np.ndarray:
    """Pool samples mining may return, bool ``(n_samples,)``: a valid hand and not idle (the
    default :class:`simdex.cascade.mine.MineConfig`'s :func:`simdex.cascade.mine.pool_include`)."""
    from simdex.cascade.mine import MineConfig, pool_include

    return (np.asarray(pool.sample_valid) > 0) & pool_include(pool, MineConfig())


def world_shares(pool, ok: np.ndarray) -> dict[str, float]:
    """Share of the eligible pool windows per skill (what random draws from)."""
    task = np.asarray(pool.column("task"))[pool.sample_episode[np.flatnonzero(ok)]]
    names, counts = np.unique(task, return_counts=True)
    return {str(k): float(c) / max(len(task), 1) for k, c in zip(names, counts, strict=True)}


# -- budgets ----------------------------------------------------------------------------------
def human_budget(robot_samples_1x: float, factor: float) -> int:
    """The fixed human budget: ``factor`` × the robot samples at 1× (the paper mines 1.49M
    for 1.35M robot samples, 1.1×), the same at every robot scale."""
    return max(1, int(round(factor * robot_samples_1x)))


# -- human streams ----------------------------------------------------------------------------
def ranked_pairs(run: Path, robot, pool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mining run's final-stage candidate lists as (anchor skill, sample, rank) arrays,
    ordered round-robin: every anchor's first candidate, then every anchor's second, …

    Returns
    -------
    skill : str array (n,), the anchor's true skill (:func:`simdex.bench.data.robot_truth`)
    sample : int64 array (n,), pool sample ids
    rank : int32 array (n,)
    """
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from simdex.bench.data import robot_truth
    from simdex.io import read_json

    t = pq.read_table(Path(run) / "candidates.parquet",
                      columns=["anchor_episode", "anchor_frame", "episode", "start_frame",
                               "stage", "rank"])
    last = read_json(Path(run) / "run.json")["config"]["stages"][-1]
    t = t.filter(pc.equal(t["stage"], last))
    ae = t["anchor_episode"].to_numpy().astype(np.int64)
    af = t["anchor_frame"].to_numpy().astype(np.int64)
    rank = t["rank"].to_numpy().astype(np.int32)
    sample = pool.sample_id(t["episode"].to_numpy().astype(np.int64),
                            t["start_frame"].to_numpy().astype(np.int64)).astype(np.int64)
    order = np.lexsort((af, ae, rank))  # by rank, then anchor: round-robin over anchors
    return robot_truth(robot)[ae[order]], sample[order], rank[order]


def mined_stream(pairs: tuple, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """The best ``budget`` distinct samples of the round-robin lists (:func:`ranked_pairs`):
    ``(samples, anchor skill of each)``; fewer when the lists hold fewer."""
    skill, sample, _ = pairs
    _, first = np.unique(sample, return_index=True)
    keep = np.sort(first)[:budget]  # each sample at its first (best) place
    return sample[keep], skill[keep]


def random_stream(ok: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``count`` eligible pool samples drawn without replacement."""
    cand = np.flatnonzero(ok)
    if count > len(cand):
        raise SimdexError(f"cannot draw {count} random windows from {len(cand)} eligible ones")
    return np.sort(np.random.default_rng(seed).choice(cand, count, replace=False))


def ideal_stream(pool, ok: np.ndarray, skills: np.ndarray, seed: int) -> np.ndarray:
    """The oracle stream: for each entry of ``skills`` (the anchor skill of each mined
    sample), an eligible pool window of that skill, drawn without replacement; int64
    ``(len(skills),)``, entry ``i`` of skill ``skills[i]``."""
    rng = np.random.default_rng(seed)
    task = np.asarray(pool.column("task"))[pool.sample_episode]
    out = np.zeros(len(skills), np.int64)
    for s in sorted(set(skills.tolist())):
        where = np.flatnonzero(skills == s)
        cand = np.flatnonzero(ok & (task == s))
        if len(where) > len(cand):
            raise SimdexError(f"the ideal arm needs {len(where)} windows of {s}; the pool has "
                              f"{len(cand)} eligible ones")
        out[where] = rng.choice(cand, len(where), replace=False)
    return out


def write_stream(pool, samples: np.ndarray, out: Path, kind: str, config: dict) -> Path:
    """A human stream as a run directory (``mined.parquet`` in the mined schema and
    ``run.json``) that :func:`simdex.train.loop.train` reads; kept when ``out`` already holds
    the same ``config``."""

    from simdex.cascade.mine import publish_run, unranked_table
    from simdex.io import read_json
    from simdex.store import store_checksum

    out = Path(out)
    if (out / "run.json").exists() and read_json(out / "run.json").get("config") == config:
        return out
    s = np.sort(np.asarray(samples, np.int64))
    table = unranked_table(pool, s)
    n = len(s)
    run = {"format": "simdex-run", "version": 1, "kind": kind, "config": config,
           "inputs": {"pool": {"path": str(pool.path.resolve()), "sha256": store_checksum(pool)}},
           "counts": {"mined": n, "pool_samples": pool.n_samples}}
    publish_run(out, {"mined.parquet": table}, run)
    return out


def precision(pool, samples: np.ndarray, skills: np.ndarray) -> float:
    """Share of mined samples whose pool skill is their anchor's skill."""
    task = np.asarray(pool.column("task"))[pool.sample_episode[np.asarray(samples, np.int64)]]
    return float(np.mean(task == skills)) if len(task) else float("nan")


def relevant_share(pool, samples: np.ndarray) -> float:
    """Share of ``samples`` whose pool skill is one of the targets."""
    task = np.asarray(pool.column("task"))[pool.sample_episode[np.asarray(samples, np.int64)]]
    return float(np.isin(task, TARGETS).mean()) if len(task) else float("nan")


# -- test stores ------------------------------------------------------------------------------
FINAL_OPENS: list[str] = []
"""Every final store this process opened (the test reads it: none in a dev phase)."""


def open_test_store(path: str | Path, which: str, phase: str):
    """The dev or final test store. The final store is opened here only, and only in a run's
    ``final`` phase: every setting is chosen on the dev store, so nothing chosen has seen it."""
    from simdex.store import Store

    if phase not in PHASES:
        raise SimdexError(f"phase must be one of {PHASES}, not {phase!r}")
    if which == "final":
        if phase != "final":
            raise SimdexError(f"{path}: the final test store is scored only in the final phase "
                              f"(this is the {phase} phase, where settings are chosen)")
        FINAL_OPENS.append(str(path))
    elif which != "dev":
        raise SimdexError(f"test store must be 'dev' or 'final', not {which!r}")
    return Store.open(path)


# -- statistics -------------------------------------------------------------------------------
def t_interval(x, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and two-sided ``level`` t-interval of ``x`` (NaN bounds below 2 values)."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    if len(x) < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return m, m - h, m + h


def paired(base: dict[int, float], other: dict[int, float]) -> dict:
    """Relative gain ``(base − other) / base`` per draw present in both (positive: ``other``
    lower), with its mean and 95 % t-interval, and on how many draws ``other`` is lower."""
    draws = sorted(set(base) & set(other))
    g = np.array([(base[d] - other[d]) / base[d] for d in draws])
    m, lo, hi = t_interval(g)
    return {"mean": m, "lo": lo, "hi": hi, "n": len(draws), "lower": int(np.sum(g > 0)),
            "per_draw": g.tolist()}


def crossing(scales: np.ndarray, errs: np.ndarray, target: float) -> float:
    """The robot scale at which the robot-only curve ``errs`` (over ``scales``) first falls to
    ``target``, interpolated linearly in log scale; ``inf`` when it never does, the smallest
    scale when it starts below."""
    x = np.log(np.asarray(scales, np.float64))
    y = np.asarray(errs, np.float64)
    if y[0] <= target:
        return float(scales[0])
    for i in range(1, len(y)):
        if y[i] <= target:
            f = (y[i - 1] - target) / (y[i - 1] - y[i])
            return float(np.exp(x[i - 1] + f * (x[i] - x[i - 1])))
    return float("inf")


def savings(curve: dict[float, dict[int, float]], arms: dict[str, dict[int, float]],
            at: float = 0.5, n_boot: int = 2000, seed: int = 0,
            reps: tuple[dict, dict] | None = None) -> dict:
    """The robot-data saving of each human arm: the robot data robot only needs to reach the
    arm's mean error at ``at``, over ``at`` (interpolated in log scale), with a 95 % bootstrap
    interval; and each arm's efficiency against ``"+ ideal"``, (S − 1)/(S_ideal − 1).

    ``curve``: robot only, per scale, error per draw; ``arms``: per arm, error per draw at
    ``at``. Each bootstrap resample draws with replacement the draws of the scales at or below
    ``at`` (the arms' and robot only's together, so they stay paired) and, separately, those
    of the larger scales. ``reps``: the same two dicts with an array of ``n_boot`` errors in
    place of each error, each one a resample of the test episodes (:func:`episode_weights`,
    the same resample for every cell); resample ``i`` then reads them, so the interval
    (``lo``, ``hi``) covers the test episodes as well as the draws, and ``lo_draws``,
    ``hi_draws`` keep the draws-only interval beside it. A saving beyond the largest scale
    reads ``inf``."""
    scales = np.array(sorted(curve))
    low = sorted(set.intersection(*(set(curve[s]) for s in scales if s <= at),
                                  *(set(v) for v in arms.values())))
    high = sorted(set.intersection(*(set(curve[s]) for s in scales if s > at))) if any(
        scales > at) else []

    def one(lo_d: list, hi_d: list, cv: dict, ar: dict, i: int | None = None
            ) -> dict[str, float]:
        def at_i(x):  # an error, or its test-episode resample i
            return x if i is None else x[i]

        ys = np.array([np.mean([at_i(cv[s][d]) for d in (lo_d if s <= at else hi_d)])
                       for s in scales])
        return {a: crossing(scales, ys, np.mean([at_i(v[d]) for d in lo_d])) / at
                for a, v in ar.items()}

    def boot(cv: dict | None, ar: dict | None) -> list[dict]:
        rng = np.random.default_rng(seed)  # the same draw resamples for both intervals
        out = []
        for i in range(n_boot):
            lo_d = [low[j] for j in rng.integers(len(low), size=len(low))]
            hi_d = [high[j] for j in rng.integers(len(high), size=len(high))] if high else []
            out.append(one(lo_d, hi_d, curve, arms) if cv is None else
                       one(lo_d, hi_d, cv, ar, i))
        return out

    def q(b: np.ndarray, p: float) -> float:
        # inverted_cdf: no interpolation, so a bound beyond the top scale stays inf
        return float(np.quantile(b, p, method="inverted_cdf"))

    point = one(low, high, curve, arms)
    by_draws = boot(None, None)
    boots = boot(*reps) if reps is not None else by_draws
    out = {}
    for a in arms:
        b = np.array([x[a] for x in boots])
        bd = np.array([x[a] for x in by_draws])
        out[a] = {"S": point[a], "lo": q(b, 0.025), "hi": q(b, 0.975),
                  "lo_draws": q(bd, 0.025), "hi_draws": q(bd, 0.975),
                  "resamples": "draws and test episodes" if reps is not None else "draws",
                  "n_low": len(low), "n_high": len(high)}
    if "+ ideal" in arms:
        for a in arms:
            if a == "+ ideal":
                continue
            e = [_eff(x[a], x["+ ideal"]) for x in boots]
            e = np.array([v for v in e if np.isfinite(v)])
            out[a]["efficiency"] = _eff(point[a], point["+ ideal"])
            out[a]["eff_lo"] = float(np.quantile(e, 0.025)) if len(e) else float("nan")
            out[a]["eff_hi"] = float(np.quantile(e, 0.975)) if len(e) else float("nan")
    return out


def episode_weights(n_episodes: int, n_boot: int = 2000, seed: int = 0) -> np.ndarray:
    """``n_boot`` resamples of ``n_episodes`` test episodes with replacement.

    Returns
    -------
    float64 array of shape (n_boot, n_episodes): how often each episode is drawn
    """
    rng = np.random.default_rng([seed, 41])
    w = np.zeros((n_boot, n_episodes))
    for i in range(n_boot):
        np.add.at(w[i], rng.integers(n_episodes, size=n_episodes), 1.0)
    return w


def paired_boot(base: dict[int, np.ndarray], other: dict[int, np.ndarray],
                seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of the mean relative gain ``(base − other) / base`` over
    resamples of the draws and, per resample ``i``, the test-episode resample ``i`` that the
    arrays hold (``{draw: (n_boot,)}``; see :func:`savings`' ``reps``)."""
    draws = sorted(set(base) & set(other))
    if len(draws) < 2:
        return float("nan"), float("nan")
    b = np.stack([base[d] for d in draws])                         # (n_draws, B)
    g = (b - np.stack([other[d] for d in draws])) / b
    rng = np.random.default_rng(seed)
    n, nb = g.shape
    pick = rng.integers(n, size=(nb, n))                           # (B, n_draws)
    m = g[pick, np.arange(nb)[:, None]].mean(1)
    return float(np.quantile(m, 0.025)), float(np.quantile(m, 0.975))


def contrast_boot(gains: dict[float, dict[int, np.ndarray]], low: float, high: float,
                  seed: int = 0) -> tuple[float, float]:
    """The RQ2 contrast's 95 % percentile interval over resamples of each side's draws and the
    test episodes (``gains``: per scale, ``{draw: (n_boot,)}``, resample ``i`` of the episodes
    in entry ``i``); :func:`contrast` gives the declared t-interval over draws."""
    rng = np.random.default_rng(seed)

    def side(sel) -> np.ndarray:
        ss = [s for s in gains if sel(s)]
        if not ss:
            return np.zeros((0, 0))
        draws = sorted(set.intersection(*(set(gains[s]) for s in ss)))
        return np.stack([np.mean([gains[s][d] for s in ss], axis=0) for d in draws])

    a, b = side(lambda s: s <= low), side(lambda s: s >= high)
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan")
    nb = a.shape[1]
    col = np.arange(nb)[:, None]
    d = (a[rng.integers(len(a), size=(nb, len(a))), col].mean(1)
         - b[rng.integers(len(b), size=(nb, len(b))), col].mean(1))
    return float(np.quantile(d, 0.025)), float(np.quantile(d, 0.975))


def _eff(s: float, s_ideal: float) -> float:
    """(S − 1)/(S_ideal − 1); NaN where the ideal arm saves nothing or either is unbounded."""
    if not (np.isfinite(s) and np.isfinite(s_ideal)) or s_ideal <= 1.0:
        return float("nan")
    return (s - 1.0) / (s_ideal - 1.0)


def contrast(gains: dict[float, dict[int, float]], low: float, high: float) -> dict:
    """The declared RQ2 contrast: the mean over draws of the per-draw gain averaged over the
    scales ≤ ``low``, less the same over the scales ≥ ``high``, with a 95 % Welch t-interval
    (the two sides' draws are not the same set: 30 draws at ≤ 0.5×, 10 at ≥ 1×)."""
    from scipy import stats

    def side(sel) -> np.ndarray:
        ss = [s for s in gains if sel(s)]
        if not ss:
            return np.zeros(0)
        draws = sorted(set.intersection(*(set(gains[s]) for s in ss)))
        return np.array([np.mean([gains[s][d] for s in ss]) for d in draws])

    a, b = side(lambda s: s <= low), side(lambda s: s >= high)
    if len(a) < 2 or len(b) < 2:
        return {"diff": float("nan"), "lo": float("nan"), "hi": float("nan"),
                "low": float(a.mean()) if len(a) else float("nan"),
                "high": float(b.mean()) if len(b) else float("nan"), "n": [len(a), len(b)]}
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = np.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1)) if se > 0 else 1
    h = float(stats.t.ppf(0.975, dof) * se)
    d = float(a.mean() - b.mean())
    return {"diff": d, "lo": d - h, "hi": d + h, "low": float(a.mean()),
            "high": float(b.mean()), "n": [len(a), len(b)]}
