"""Action-chunk error of a policy on held-out robot samples, sampled through the flow.

For each sample the policy integrates a chunk from noise in 10 Euler steps; the error is the masked
MSE ``Σ m (â − a)² / Σ m`` against the ground-truth chunk, in normalised units (the training
statistics) and in original units, on all 88 dims and on the 42 shared dims.

Two trivial predictors are scored on the same samples and entries, in original units, so that a
gain is read only against a model that beats them: the **constant mean** (the training
statistics' per-dim mean for every row) and the **held state** (every row of the chunk equal to
the input state: the fingertips and measured joints held, the wrist still).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.layout import ACTION_DIM, HORIZON, SHARED_DIM
from simdex.train.data import ChunkSource, NormStats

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

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_policy(policy, norm: NormStats, source: ChunkSource, n_samples: int | None = 512,
                    batch_size: int = 128, seed: int = 0) -> EvalResult:
    """Score ``policy`` on (a seeded subset of) ``source``.

    Parameters
    ----------
    policy : anything with ``velocity(x_tau, tau, obs)`` (:class:`simdex.train.model.Policy`)
    norm : the statistics the policy was trained with
    source : held-out robot samples
    n_samples : score this many samples, drawn without replacement by ``seed``; None for all
    batch_size : samples per forward pass
    seed : picks the samples and the starting noise
    """
    import torch

    from simdex.train.flow import sample_chunk
    from simdex.train.loop import batch_tensors

    rng = np.random.default_rng(seed)
    idx = np.arange(len(source))
    if n_samples is not None and n_samples < len(idx):
        idx = np.sort(rng.choice(len(idx), size=n_samples, replace=False))
    gen = torch.Generator().manual_seed(seed)
    sums = np.zeros((4, 2))  # [normalised, original, mean, hold] x [all, shared]
    counts = np.zeros(2, dtype=np.int64)
    for i in range(0, len(idx), batch_size):
        batch = source.gather(idx[i:i + batch_size])
        actions, mask, obs = batch_tensors(batch, norm)
        pred = sample_chunk(policy, obs, (len(batch), HORIZON, ACTION_DIM), gen).numpy()
        m = batch.mask                                                        # (b, 30, 88)
        err_n = np.where(m, pred - actions.numpy(), 0.0) ** 2
        err_o = np.where(m, norm.denormalize(pred) - batch.actions, 0.0) ** 2
        err_mean = np.where(m, norm.mean - batch.actions, 0.0) ** 2
        err_hold = np.where(m, batch.state[:, None, :] - batch.actions, 0.0) ** 2
        for j, err in enumerate((err_n, err_o, err_mean, err_hold)):
            sums[j] += err.sum(), err[..., :SHARED_DIM].sum()
        counts += m.sum(), m[..., :SHARED_DIM].sum()
    mse = sums / np.maximum(counts, 1)
    return EvalResult(float(mse[0, 0]), float(mse[0, 1]), float(mse[1, 0]), float(mse[1, 1]),
                      len(idx), int(counts[0]), int(counts[1]), seed,
                      float(mse[2, 0]), float(mse[2, 1]), float(mse[3, 0]), float(mse[3, 1]))


def evaluate(model: str | Path, robot: str | Path, n_samples: int | None = 512,
             batch_size: int = 128, seed: int = 0) -> EvalResult:
    """Score a trained model directory on a held-out robot store (see :func:`evaluate_policy`)."""
    import torch

    from simdex.train.loop import load_policy, open_robot

    policy, norm, meta = load_policy(model)
    cfg = meta["policy"]
    source = ChunkSource(open_robot(robot), images=bool(cfg.get("image")),
                         image_size=int(cfg.get("image_size", 64)))
    with torch.no_grad():
        result = evaluate_policy(policy, norm, source, n_samples, batch_size, seed)
    log.info("%s on %s: %s", model, robot, result)
    return result
