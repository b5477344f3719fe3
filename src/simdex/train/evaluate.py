"""Action-chunk error of a policy on held-out robot samples, sampled through the flow.

For each sample the policy integrates ``K`` chunks (default 8) from independent noise in 10 Euler
steps. Three scores, each on all 88 dims and on the 42 shared dims:

- **single-sample MSE** ``Σ m (â₁ − a)² / Σ m`` of the first chunk against the ground truth, in
  normalised units (the training statistics) and in original units. It also counts the spread of
  the samples: a policy that samples widely scores worse even when its mean is right.
- **mean-of-K MSE**: the same error of the mean of the ``K`` chunks (the point prediction).
- **energy score** (original and normalised units), a proper scoring rule for samples: per item
  ``ES = (1/K) Σ_k ‖x_k − y‖ − 1/(2K(K−1)) Σ_{k≠l} ‖x_k − x_l‖`` over the item's valid entries
  (:func:`energy_score`), averaged over items; lower is better, and it is minimised in
  expectation only by sampling from the true conditional distribution.

Two trivial predictors are scored on the same samples and entries, in original units, so that a
gain is read only against a model that beats them: the **constant mean** (the training
statistics' per-dim mean for every row) and the **held state** (every row of the chunk equal to
the input state: the fingertips and measured joints held, the wrist still). Every score counts
the entries where the held state is defined, whichever target (absolute, or relative to the
held state: :data:`simdex.train.data.TARGETS`) the model regressed; the normalised scores are in
the model's own target units.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.layout import ACTION_DIM, HORIZON, SHARED_DIM
from simdex.train.data import MOTION_DIMS, ChunkSource, NormStats, held_state

log = logging.getLogger(__name__)


@dataclass
class EvalResult:
    """Masked MSE of sampled chunks; ``*_norm`` in normalised units, others in original units."""

    mse_all_norm: float
    mse_shared_norm: float
    mse_all: float
    mse_shared: float
    n_samples: int
    n_entries_all: int      # valid (row, dim) entries scored
    n_entries_shared: int
    seed: int
    baseline_mean_all: float = float("nan")
    baseline_mean_shared: float = float("nan")
    baseline_hold_all: float = float("nan")
    baseline_hold_shared: float = float("nan")
    k_samples: int = 1
    mse_mean_all: float = float("nan")        # error of the mean of the K samples
    mse_mean_shared: float = float("nan")
    es_all: float = float("nan")              # energy score, original units
    es_shared: float = float("nan")
    es_all_norm: float = float("nan")         # energy score, normalised units
    es_shared_norm: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)


def energy_score(samples: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Energy score of each item's samples against its target, over its valid entries.

    ``ES = (1/K) Σ_k ‖x_k − y‖ − 1/(2K(K−1)) Σ_{k≠l} ‖x_k − x_l‖`` (the unbiased form; with
    ``K = 1`` the second term is 0 and ES is the error's norm).

    Parameters
    ----------
    samples : float array of shape (K, n, ...) — K samples of n items
    target : float array of shape (n, ...)
    mask : bool array of shape (n, ...); entries outside it count in no norm

    Returns
    -------
    float64 array of shape (n,)
    """
    x = np.asarray(samples, dtype=np.float64)
    k, n = x.shape[:2]
    m = np.asarray(mask, dtype=bool).reshape(n, -1)
    x = np.where(m, x.reshape(k, n, -1), 0.0)                          # (K, n, E)
    y = np.where(m, np.asarray(target, dtype=np.float64).reshape(n, -1), 0.0)
    fit = np.sqrt(((x - y) ** 2).sum(-1)).mean(0)                      # (n,)
    if k < 2:
        return fit
    # pairwise distances from each item's Gram matrix: one batched product, not K² passes
    # (centred per item first: distances do not change, and the Gram form's cancellation
    # shrinks to the spread's own scale, so identical samples are exactly 0 apart)
    xt = x.transpose(1, 0, 2)                                          # (n, K, E)
    xt = xt - xt.mean(1, keepdims=True)
    sq = (xt ** 2).sum(-1)                                             # (n, K)
    d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * (xt @ xt.transpose(0, 2, 1))   # (n, K, K)
    iu = np.triu_indices(k, 1)
    spread = np.sqrt(np.maximum(d2[:, iu[0], iu[1]], 0.0)).sum(-1)     # (n,) over pairs
    return fit - spread / (k * (k - 1))  # Σ_{k≠l} counts each pair twice: 2·spread / (2K(K−1))


def evaluate_policy(policy, norm: NormStats, source: ChunkSource, n_samples: int | None = 512,
                    batch_size: int = 128, seed: int = 0, k_samples: int = 8) -> EvalResult:
    """Score ``policy`` on (a seeded subset of) ``source``.

    Parameters
    ----------
    policy : anything with ``velocity(x_tau, tau, obs)`` (:class:`simdex.train.model.Policy`)
    norm : the statistics the policy was trained with
    source : held-out robot samples
    n_samples : score this many samples, drawn without replacement by ``seed``; None for all
    batch_size : samples per forward pass
    seed : picks the samples and the starting noise
    k_samples : chunks sampled per item (the first gives the single-sample MSE)
    """
    import torch

    from simdex.train.flow import sample_chunk
    from simdex.train.loop import batch_tensors

    rng = np.random.default_rng(seed)
    idx = np.arange(len(source))
    if n_samples is not None and n_samples < len(idx):
        idx = np.sort(rng.choice(len(idx), size=n_samples, replace=False))
    gen = torch.Generator().manual_seed(seed)
    k_samples = max(1, int(k_samples))
    sums = np.zeros((5, 2))  # [normalised, original, mean, hold, mean of K] x [all, shared]
    es = np.zeros((2, 2))    # [original, normalised] x [all, shared], summed over items
    counts = np.zeros(2, dtype=np.int64)
    shared = np.zeros(ACTION_DIM, dtype=bool)
    shared[:SHARED_DIM] = True
    for i in range(0, len(idx), batch_size):
        batch = source.gather(idx[i:i + batch_size])
        actions, mask, obs = batch_tensors(batch, norm)
        shape = (len(batch), HORIZON, ACTION_DIM)
        preds = np.stack([sample_chunk(policy, obs, shape, gen).numpy()
                          for _ in range(k_samples)])                        # (K, b, 30, 88)
        # every score on the entries the held state defines (mask), so that models of either
        # target and both baselines are scored on the same entries
        m = batch.mask & (batch.state_mask | MOTION_DIMS)[:, None, :]         # (b, 30, 88)
        orig = norm.decode_chunk(preds, batch.state)                          # (K, b, 30, 88)
        target = actions.numpy()                                              # normalised
        err_n = np.where(m, preds[0] - target, 0.0) ** 2
        err_o = np.where(m, orig[0] - batch.actions, 0.0) ** 2
        err_mean = np.where(m, norm.mean - batch.actions, 0.0) ** 2
        err_hold = np.where(m, held_state(batch.state)[:, None, :] - batch.actions,
                            0.0) ** 2
        err_k = np.where(m, orig.mean(0) - batch.actions, 0.0) ** 2
        for j, err in enumerate((err_n, err_o, err_mean, err_hold, err_k)):
            sums[j] += err.sum(), err[..., :SHARED_DIM].sum()
        counts += m.sum(), m[..., :SHARED_DIM].sum()
        for j, (x, y) in enumerate(((orig, batch.actions), (preds, target))):
            es[j] += (energy_score(x, y, m).sum(),
                      energy_score(x, y, m & shared).sum())
    mse = sums / np.maximum(counts, 1)
    es /= max(len(idx), 1)
    return EvalResult(float(mse[0, 0]), float(mse[0, 1]), float(mse[1, 0]), float(mse[1, 1]),
                      len(idx), int(counts[0]), int(counts[1]), seed,
                      float(mse[2, 0]), float(mse[2, 1]), float(mse[3, 0]), float(mse[3, 1]),
                      k_samples, float(mse[4, 0]), float(mse[4, 1]),
                      float(es[0, 0]), float(es[0, 1]), float(es[1, 0]), float(es[1, 1]))

def evaluate(model: str | Path, robot: str | Path, n_samples: int | None = 512,
             batch_size: int = 128, seed: int = 0, k_samples: int = 8) -> EvalResult:
    """Score a trained model directory on a held-out robot store (see :func:`evaluate_policy`)."""
    import torch

    from simdex.train.loop import load_policy, open_robot

    policy, norm, meta = load_policy(model)
    cfg = meta["policy"]
    source = ChunkSource(open_robot(robot), images=bool(cfg.get("image")),
                         image_size=int(cfg.get("image_size", 64)))
    with torch.no_grad():
        result = evaluate_policy(policy, norm, source, n_samples, batch_size, seed, k_samples)
    log.info("%s on %s: %s", model, robot, result)
    return result


def item_errors(policy, norm: NormStats, source: ChunkSource, k_samples: int = 8,
                batch_size: int = 128, seed: int = 0, shared_only: bool = True) -> np.ndarray:
    """Per-item error of the mean of ``k_samples`` sampled chunks, in normalised units.

    Returns
    -------
    float64 array of shape (len(source),): masked MSE of each item over the 42 shared dims
    (``shared_only``) or all 88; NaN where an item has no valid entry
    """
    import torch

    from simdex.train.flow import sample_chunk
    from simdex.train.loop import batch_tensors

    gen = torch.Generator().manual_seed(seed)
    out = np.full(len(source), np.nan)
    dims = SHARED_DIM if shared_only else ACTION_DIM
    with torch.no_grad():
        for i in range(0, len(source), batch_size):
            idx = np.arange(i, min(i + batch_size, len(source)))
            batch = source.gather(idx)
            actions, mask, obs = batch_tensors(batch, norm)
            shape = (len(idx), HORIZON, ACTION_DIM)
            pred = np.mean([sample_chunk(policy, obs, shape, gen).numpy()
                            for _ in range(k_samples)], axis=0)                 # (b, 30, 88)
            m = mask.numpy()[..., :dims]
            err = np.where(m, pred[..., :dims] - actions.numpy()[..., :dims], 0.0) ** 2
            n = m.reshape(len(idx), -1).sum(1)
            out[idx] = np.where(n > 0, err.reshape(len(idx), -1).sum(1) / np.maximum(n, 1),
                                np.nan)
    return out
