"""Closed-loop, adaptive mining: mine, train, score, mine again where the policy is worst.

The one-shot cascade gives every robot anchor the same share of the human budget. The flywheel
spends the same budget in rounds:

1. The cascade runs once (``MineConfig``, ``per_anchor · depth`` kept per anchor), which gives
   each anchor a ranked list of pool samples (``candidates/``).
2. Round 1 spends ``budget / rounds`` samples with every anchor weighted alike, and trains a
   policy (early stopping on a validation split of the robot training data,
   :func:`simdex.train.data.validation_split`).
3. Round ``r > 1`` scores the round ``r − 1`` policy on the **held-out robot windows** (that
   validation split: never trained on, never test data): the error of the mean of ``K`` sampled
   chunks on the 42 shared dims, the dims human data supervises. Each anchor takes the error of
   the held-out window nearest to it (42-D normalised action chunk), and the next
   ``budget / rounds`` samples are shared out in proportion to it, so the worst-served anchors
   get the larger share. A sample already used is skipped, not counted twice; an anchor whose
   list runs out passes its share on to the others. The policy is trained again, from scratch,
   on all samples so far.
4. A round that finds nothing new stops the flywheel early with a warning.

Every round's run (``round-N/human``) and model (``round-N/model``) are kept, and each model's
``model.json`` names its lineage: the run that fed it and the model whose errors chose that run.
The total number of distinct human samples equals the budget, the one-shot arm's: by default the
samples one round with uniform weights takes at ``per_anchor`` per anchor, written as the
comparison arm ``one-shot/human`` (the same allocation rule, one round, the whole budget).

Layout of ``out``::

    candidates/            the cascade's run (ranked lists per anchor)
    one-shot/human/        the one-shot arm at the same budget (a run directory)
    round-N/human/         the samples used up to round N (a run directory; kind "flywheel")
    round-N/model/         the model trained on them (model.json "lineage")
    flywheel.json          budget, per-round counts and anchor-weight summaries (written last)
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.io import atomic_write_json
from simdex.store import Store
from simdex.train.loop import TrainConfig

log = logging.getLogger(__name__)


def _default_mine():
    from simdex.cascade.mine import MineConfig

    return MineConfig(stages=("recall", "rank"))


@dataclass(frozen=True)
class FlywheelConfig:
    """Settings of :func:`flywheel`.

    rounds : mining rounds (1 is the one-shot cascade with a trained model)
    budget : total distinct human samples; None: the one-shot count at ``per_anchor``
    per_anchor : one-shot samples per anchor that set the default budget
    depth : candidate list length per anchor, in units of ``per_anchor``
    k_samples : sampled chunks per held-out window when scoring
    """

    rounds: int = 2
    budget: int | None = None
    per_anchor: int = 10
    depth: int = 3
    k_samples: int = 8
    mine: object = field(default_factory=_default_mine)   # simdex.cascade.mine.MineConfig
    train: TrainConfig = field(default_factory=lambda: TrainConfig(patience=4))

    def __post_init__(self):
        if self.rounds < 1 or self.per_anchor < 1 or self.depth < 1:
            raise SimdexError("flywheel: rounds, per_anchor and depth must be at least 1")
        if self.budget is not None and self.budget < 1:
            raise SimdexError(f"flywheel: budget must be at least 1, not {self.budget}")
        if self.train.patience < 1:
            raise SimdexError("flywheel: the policy is scored on the validation split early "
                              "stopping holds out; set train.patience ≥ 1")


@dataclass
class FlywheelResult:
    out: Path
    budget: int
    rounds: list[dict]        # per round: samples new / total, model, run, weights summary
    one_shot: Path            # the one-shot arm's run at the same budget
    stopped: str = ""         # why it stopped before the last round ("" if it did not)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out"], d["one_shot"] = str(self.out), str(self.one_shot)
        return d


def anchor_lists(run: str | Path, pool: Store) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Each anchor's ranked candidate list at the run's final stage.

    Returns
    -------
    anchor_episode, anchor_frame : int64 arrays of shape (A,), anchors in (episode, frame) order
    lists : A int64 arrays of pool sample ids, best first
    """
    from simdex.cascade.run import Run

    cand = Run.open(run).candidates
    if cand is None:
        raise SimdexError(f"{run}: the run has no candidates.parquet")
    stage = final_stage_name(cand)
    col = {k: cand.column(k).to_numpy() for k in ("anchor_episode", "anchor_frame", "episode",
                                                  "start_frame", "rank")}
    keep = np.asarray(cand.column("stage").to_pylist()) == stage
    ae, af = col["anchor_episode"][keep].astype(np.int64), col["anchor_frame"][keep]
    sample = pool.sample_id(col["episode"][keep].astype(np.int64),
                            col["start_frame"][keep].astype(np.int64))
    order = np.lexsort((col["rank"][keep], af, ae))
    ae, af, sample = ae[order], af[order].astype(np.int64), sample[order].astype(np.int64)
    key = ae * (1 << 32) + af
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    lists = np.split(sample, starts[1:])
    return ae[starts], af[starts], lists


def final_stage_name(cand) -> str:
    """The last stage that ran, from a candidates table's ``stage`` column."""
    stages = set(cand.column("stage").to_pylist())
    return max(stages, key=["recall", "rank", "rerank"].index)


def _shares(total: int, weights: np.ndarray) -> np.ndarray:
    """``total`` split in proportion to ``weights`` (largest remainder; ties to the lower id)."""
    w = np.asarray(weights, dtype=np.float64)
    if total <= 0 or w.sum() <= 0:
        return np.zeros(len(w), dtype=np.int64)
    raw = total * w / w.sum()
    q = np.floor(raw).astype(np.int64)
    rest = total - int(q.sum())
    if rest:
        q[np.argsort(-(raw - q), kind="stable")[:rest]] += 1
    return q


def allocate(lists: list[np.ndarray], weights: np.ndarray, budget: int,
             used: set[int]) -> tuple[np.ndarray, np.ndarray]:
    """Spend ``budget`` new samples over the anchors' lists in proportion to ``weights``.

    Each anchor takes its share from the top of its list, skipping samples in ``used`` or taken
    already this round; the share of an anchor whose list runs out goes to the others (again by
    weight, or evenly where the rest weigh 0). Anchors are served in id order, so the result is
    deterministic.

    Returns
    -------
    samples : int64 array of shape (k,), k ≤ budget — the new sample ids, in the order taken
    ranks : int64 array of shape (k,) — each one's 1-based rank in the list it came from
    """
    taken: set[int] = set(used)
    pos = np.zeros(len(lists), dtype=np.int64)
    got: list[int] = []
    ranks: list[int] = []
    w = np.asarray(weights, dtype=np.float64)
    need = budget
    while need > 0:
        live = np.array([pos[a] < len(lst) for a, lst in enumerate(lists)])
        if not live.any():
            break
        lw = np.where(live, w, 0.0)
        quota = _shares(need, lw if lw.sum() > 0 else live.astype(np.float64))
        before = len(got)
        for a in np.flatnonzero(quota).tolist():
            lst, q = lists[a], int(quota[a])
            while q > 0 and pos[a] < len(lst):
                s = int(lst[pos[a]])
                pos[a] += 1
                if s not in taken:
                    taken.add(s)
                    got.append(s)
                    ranks.append(int(pos[a]))
                    q -= 1
        need = budget - len(got)
        if len(got) == before and not any(pos[a] < len(lists[a]) for a in range(len(lists))):
            break
    return np.array(got, dtype=np.int64), np.array(ranks, dtype=np.int64)


def write_run(out: Path, pool: Store, samples: np.ndarray, ranks: np.ndarray, info: dict) -> Path:
    """A run directory (mined schema, ``kind`` "flywheel") holding ``samples`` (k,)."""
    import pyarrow as pa

    from simdex.cascade.mine import publish_run, store_checksum
    from simdex.outdir import claim

    s = np.asarray(samples, dtype=np.int64)
    ep = pool.sample_episode[s]
    table = pa.table({
        "sample": pa.array(s, pa.int64()),
        "episode": pa.array(ep.astype(np.int32), pa.int32()),
        "start_frame": pa.array(pool.sample_frame(s).astype(np.int32), pa.int32()),
        "task": pa.array(pool.column("task")[ep].tolist() if len(s) else [], pa.string()),
        "best_rank": pa.array(np.asarray(ranks, np.int32), pa.int32()),
        "n_anchors": pa.array(np.ones(len(s), np.int32), pa.int32()),
        "score": pa.array(1.0 / np.maximum(np.asarray(ranks, np.float64), 1.0), pa.float64()),
    })
    run = {"format": "simdex-run", "version": 1, "kind": "flywheel", "config": info,
           "inputs": {"pool": {"path": str(pool.path.resolve()),
                               "sha256": store_checksum(pool)}},
           "counts": {"mined": len(s), "pool_samples": pool.n_samples}}
    with claim(out, "run", overwrite=True):
        publish_run(out, {"mined.parquet": table}, run)
    return out


def anchor_weights(model: Path, robot: Store, anchor_ep: np.ndarray, anchor_frame: np.ndarray,
                   val_samples: np.ndarray, k_samples: int, seed: int) -> tuple[np.ndarray, dict]:
    """Each anchor's weight: the error of ``model`` on the held-out window nearest to it.

    Returns
    -------
    weights : float64 array of shape (A,)
    summary : mean / max held-out error and the weights' spread (for flywheel.json)
    """
    from simdex.layout import SHARED_DIM
    from simdex.train.data import ChunkSource
    from simdex.train.evaluate import item_errors
    from simdex.train.loop import batch_tensors, load_policy

    # the validated run's own parameters: a refit on every window trained on these windows
    policy, norm, _ = load_policy(model, refit=False)
    val = ChunkSource(robot, val_samples)
    err = item_errors(policy, norm, val, k_samples=k_samples, seed=seed)         # (V,)
    err = np.where(np.isfinite(err), err, np.nanmean(err))
    anchors = robot.sample_id(anchor_ep, anchor_frame)

    def feats(src: ChunkSource) -> np.ndarray:
        a, _, _ = batch_tensors(src.gather(np.arange(len(src))), norm)
        return a.numpy()[..., :SHARED_DIM].reshape(len(src), -1).astype(np.float64)

    fa, fv = feats(ChunkSource(robot, anchors)), feats(val)                      # (A, E), (V, E)
    d = (fa ** 2).sum(1)[:, None] + (fv ** 2).sum(1)[None, :] - 2 * fa @ fv.T    # (A, V)
    w = err[np.argmin(d, axis=1)]
    return w, {"val_windows": len(val), "val_error_mean": float(err.mean()),
               "val_error_max": float(err.max()),
               "weight_max_over_mean": float(w.max() / max(w.mean(), 1e-12))}


def flywheel(robot: str | Path, pool: str | Path, out: str | Path,
             config: FlywheelConfig | None = None) -> FlywheelResult:
    """Adaptive mining in ``config.rounds`` rounds at the one-shot arm's budget (module doc).

    Parameters
    ----------
    robot : robot store directory (its own windows are anchors and, held out, the scoring set)
    pool : pool store directory
    out : flywheel directory (layout in the module docstring); rerunning resumes
    """
    from simdex.cascade.mine import mine
    from simdex.train.data import validation_split
    from simdex.train.loop import open_robot, train

    c = config or FlywheelConfig()
    out = Path(out)
    robot_store, pool_store = open_robot(robot), Store.open(pool)
    cand_dir = out / "candidates"
    # by path: mine opens it as a robot store, so its alignment is applied (and checked
    # against this pool) as `simdex mine` applies it
    mine(robot_store.path, pool_store, cand_dir,
         replace(c.mine, per_anchor=c.per_anchor * c.depth))
    ae, af, lists = anchor_lists(cand_dir, pool_store)
    uniform = np.ones(len(lists))
    one_shot, one_ranks = allocate([lst[:c.per_anchor] for lst in lists], uniform,
                                   c.budget or 10**12, set())
    budget = c.budget or len(one_shot)
    if c.budget is not None:  # the one-shot arm at a given budget: one uniform round
        one_shot, one_ranks = allocate(lists, uniform, budget, set())
    one_dir = write_run(out / "one-shot" / "human", pool_store, one_shot, one_ranks,
                        {"rule": "one-shot", "budget": budget, "anchors": len(lists)})
    split = validation_split(robot_store, c.train.val_frac)
    used: list[int] = []
    used_ranks: list[int] = []
    rounds: list[dict] = []
    stopped, parent = "", None
    for r in range(1, c.rounds + 1):
        need = int(round(budget * r / c.rounds)) - len(used)
        if parent is None:
            weights, summary = uniform, {"weights": "uniform"}
        else:
            weights, summary = anchor_weights(parent, robot_store, ae, af, split.val,
                                              c.k_samples, c.train.seed)
        new, ranks = allocate(lists, weights, need, set(used))
        if len(new) == 0:
            stopped = (f"round {r} mines nothing new: every anchor's {c.per_anchor * c.depth} "
                       f"candidates are used ({len(used)} samples); stopping after round "
                       f"{r - 1}")
            log.warning("%s: %s", out, stopped)
            break
        used += new.tolist()
        used_ranks += ranks.tolist()
        rdir = out / f"round-{r}"
        run = write_run(rdir / "human", pool_store, np.array(used), np.array(used_ranks),
                        {"rule": "flywheel", "round": r, "budget": budget,
                         "weights_from": str(parent) if parent else "uniform"})
        lineage = {"flywheel": str(out.resolve()), "round": r,
                   "human_run": str(run.resolve()),
                   "parent_model": str(parent.resolve()) if parent else None,
                   "new_samples": len(new), "total_samples": len(used), "budget": budget}
        res = train(robot_store.path, rdir / "model", human=run, config=c.train, lineage=lineage)
        rounds.append({"round": r, "new": len(new), "total": len(used),
                       "shortfall": need - len(new),
                       "model": str(rdir / "model"), "run": str(run), "steps": res.step,
                       "best_step": res.best_step, "val_loss": res.val_loss, **summary})
        parent = rdir / "model"
    result = FlywheelResult(out, budget, rounds, one_dir, stopped)
    atomic_write_json(out / "flywheel.json", result.to_dict())
    return result
