"""The co-training benchmark's score: errors that weigh the motion, not only the grip.

Of the 42-D held-state error, fingertips are 92 %, wrist rotation 7 % and wrist translation 1 %
(issue 41), so the 42-D MSE mostly measures grip shape. The headline here
(:data:`HEADLINE`) is the mean of four errors of the mean of ``K`` sampled chunks, each divided
by the scored robot data's spread for that group (its variance about its per-dim mean over the
same entries), so each counts alike and 1.0 is the error of predicting the group's mean:

- ``wrist_trans``: the wrists' per-step translation deltas (6 dims);
- ``wrist_rot``: their rotation deltas (6 dims);
- ``tips``: the fingertips in the wrist frame (30 dims);
- ``traj``: the wrist-position trajectory over the chunk, the deltas composed in the frame of
  the chunk's first step (per hand, items whose 30 deltas are all valid).

The 42-D and 88-D MSE of the mean of K (the earlier headline) are kept as secondary columns;
the held-state predictor (pose held, wrists still) is scored on the same entries.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from simdex.layout import ACTION_DIM, HORIZON, SHARED_DIM, delta_slice, tips_slice

HEADLINE = "motion"
GROUPS = ("wrist_trans", "wrist_rot", "tips", "traj")
TRANS = np.r_[delta_slice(0)][:3].tolist() + np.r_[delta_slice(1)][:3].tolist()
ROT = np.r_[delta_slice(0)][3:].tolist() + np.r_[delta_slice(1)][3:].tolist()
TIPS = np.r_[tips_slice(0)].tolist() + np.r_[tips_slice(1)].tolist()


def trajectory(chunk: np.ndarray) -> np.ndarray:
    """Wrist positions over a chunk from its deltas, in the frame of its first step.

    Parameters
    ----------
    chunk : float array of shape (n, 30, >= 12), original units

    Returns
    -------
    float64 array of shape (n, 2, 30, 3): the position after each step, per hand
    """
    from scipy.spatial.transform import Rotation

    n = len(chunk)
    out = np.zeros((n, 2, HORIZON, 3))
    for h in range(2):
        d = np.asarray(chunk[:, :, delta_slice(h)], np.float64)          # (n, 30, 6)
        R = Rotation.identity(n)
        p = np.zeros((n, 3))
        for t in range(HORIZON):
            p = p + R.apply(d[:, t, :3])    # the delta is in the wrist frame of step t
            R = R * Rotation.from_rotvec(d[:, t, 3:])
            out[:, h, t] = p
    return out


class _Sums:
    """Squared errors and the truth's moments per group, summed over scored entries."""

    def __init__(self, names: tuple[str, ...]):
        self.err = {k: {g: 0.0 for g in GROUPS} for k in names}
        self.n = dict.fromkeys(GROUPS, 0)
        self.mom: dict[str, list] = {}   # per group and dim: count, Σ y, Σ y²

    def add_truth(self, g: str, y: np.ndarray, m: np.ndarray) -> None:
        """``y``, ``m``: (..., D) truth and mask of one group; moments per dim."""
        y2 = np.where(m, y, 0.0).reshape(-1, y.shape[-1])
        mm = m.reshape(-1, y.shape[-1])
        s = self.mom.setdefault(g, [np.zeros(y.shape[-1]), np.zeros(y.shape[-1]),
                                    np.zeros(y.shape[-1])])
        s[0] += mm.sum(0)
        s[1] += y2.sum(0)
        s[2] += (y2 ** 2).sum(0)

    def spread(self, g: str) -> float:
        c, s1, s2 = self.mom[g]
        var = np.where(c > 0, s2 / np.maximum(c, 1) - (s1 / np.maximum(c, 1)) ** 2, 0.0)
        return float((var * c).sum() / max(c.sum(), 1))


def score(model: str | Path, store: str | Path, n_samples: int = 192, k_samples: int = 16,
          seed: int = 0, batch_size: int = 128) -> dict:
    """Score a trained model on a test robot store (see the module docstring).

    Returns
    -------
    dict with ``motion`` (the headline), ``wrist_trans``, ``wrist_rot``, ``tips``, ``traj``
    (each normalised by the store's spread), ``mse_mean_shared`` and ``mse_mean_all`` (original
    units), the held-state predictor's ``hold_<name>`` for each, ``spread_<group>``,
    ``n_samples``, and ``episodes``: per test episode scored, its squared-error sums and entry
    counts per group (``{"episode": [e], "n": {g: [..]}, "err": {g: [..]},
    "hold_err": {g: [..]}}``), from which :func:`headline_of` recomputes the headline over any
    resample of the test episodes (the spreads held at the store's)
    """
    import torch

    from simdex.train.data import MOTION_DIMS, ChunkSource, held_state
    from simdex.train.flow import sample_chunk
    from simdex.train.loop import batch_tensors, load_policy, open_robot

    policy, norm, _ = load_policy(model)
    source = ChunkSource(open_robot(store))
    rng = np.random.default_rng(seed)
    idx = np.arange(len(source))
    if n_samples < len(idx):
        idx = np.sort(rng.choice(len(idx), size=n_samples, replace=False))
    gen = torch.Generator().manual_seed(seed)
    sums = _Sums(("model", "hold"))
    # per test episode: squared-error sums and entry counts per group, for the bootstrap over
    # test episodes (windows of one episode are not independent; episodes are)
    ep_of = np.asarray(source.store.sample_episode)[source.samples[idx]]
    eps, ep_pos = np.unique(ep_of, return_inverse=True)
    per = {k: {g: np.zeros(len(eps)) for g in GROUPS} for k in ("n", "model", "hold")}
    mse = {k: np.zeros(2) for k in ("model", "hold")}
    count = np.zeros(2)
    with torch.no_grad():
        for i in range(0, len(idx), batch_size):
            batch = source.gather(idx[i:i + batch_size])
            _, _, obs = batch_tensors(batch, norm)
            shape = (len(batch), HORIZON, ACTION_DIM)
            preds = np.stack([sample_chunk(policy, obs, shape, gen).numpy()
                              for _ in range(max(1, k_samples))])             # (K, b, 30, 88)
            m = batch.mask & (batch.state_mask | MOTION_DIMS)[:, None, :]     # (b, 30, 88)
            y = batch.actions.astype(np.float64)
            hold = np.broadcast_to(held_state(batch.state)[:, None, :], y.shape)
            guesses = {"model": norm.decode_chunk(preds, batch.state).mean(0), "hold": hold}
            pos = ep_pos[i:i + batch_size]
            for k, p in guesses.items():
                e = np.where(m, p - y, 0.0) ** 2
                mse[k] += e[..., :SHARED_DIM].sum(), e.sum()
                for g, dims in (("wrist_trans", TRANS), ("wrist_rot", ROT), ("tips", TIPS)):
                    sums.err[k][g] += float(e[..., dims].sum())
                    np.add.at(per[k][g], pos, e[..., dims].sum(axis=(1, 2)))
            count += m[..., :SHARED_DIM].sum(), m.sum()
            for g, dims in (("wrist_trans", TRANS), ("wrist_rot", ROT), ("tips", TIPS)):
                sums.add_truth(g, y[..., dims], m[..., dims])
            # trajectories: per hand, items whose 30 deltas are all valid
            ok = np.stack([m[:, :, delta_slice(h)].all(axis=(1, 2)) for h in range(2)], 1)
            ty = trajectory(np.where(m, y, 0.0))                                # (b, 2, 30, 3)
            tm = np.broadcast_to(ok[:, :, None, None], ty.shape)
            sums.add_truth("traj", ty.reshape(-1, HORIZON * 3),
                           tm.reshape(-1, HORIZON * 3))
            for k, p in guesses.items():
                tp = trajectory(np.where(m, p, 0.0))
                te = np.where(tm, tp - ty, 0.0) ** 2
                sums.err[k]["traj"] += float(te.sum())
                np.add.at(per[k]["traj"], pos, te.sum(axis=(1, 2, 3)))
            sums.n["traj"] += int(tm.sum())
            np.add.at(per["n"]["traj"], pos, tm.sum(axis=(1, 2, 3)))
            for g, dims in (("wrist_trans", TRANS), ("wrist_rot", ROT), ("tips", TIPS)):
                sums.n[g] += int(m[..., dims].sum())
                np.add.at(per["n"][g], pos, m[..., dims].sum(axis=(1, 2)))
    out: dict = {"n_samples": int(len(idx)), "k_samples": int(k_samples)}
    for g in GROUPS:
        out[f"spread_{g}"] = sums.spread(g)
    for k, prefix in (("model", ""), ("hold", "hold_")):
        for g in GROUPS:
            mean_err = sums.err[k][g] / max(sums.n[g], 1)
            out[prefix + g] = mean_err / out[f"spread_{g}"] if out[f"spread_{g}"] > 0 else \
                float("nan")
        out[prefix + HEADLINE] = float(np.mean([out[prefix + g] for g in GROUPS]))
        out[prefix + "mse_mean_shared"] = float(mse[k][0] / max(count[0], 1))
        out[prefix + "mse_mean_all"] = float(mse[k][1] / max(count[1], 1))
    out["episodes"] = {"episode": eps.tolist(),
                       "n": {g: per["n"][g].astype(int).tolist() for g in GROUPS},
                       "err": {g: per["model"][g].tolist() for g in GROUPS},
                       "hold_err": {g: per["hold"][g].tolist() for g in GROUPS}}
    return out


def headline_of(scored: dict, weights: np.ndarray, which: str = "err") -> np.ndarray:
    """The headline of one scored model over resamples of its test episodes.

    Parameters
    ----------
    scored : a :func:`score` result (with ``episodes``)
    weights : float array of shape (B, n_episodes): how often each of its episodes is drawn
        in each of ``B`` resamples (all ones: the store as scored)
    which : ``"err"`` (the model) or ``"hold_err"`` (the held state)

    Returns
    -------
    float64 array of shape (B,): the mean over groups of the error, per entry, over the
    resampled episodes, divided by the store's spread for the group
    """
    ep = scored["episodes"]
    w = np.atleast_2d(np.asarray(weights, np.float64))
    parts = []
    for g in GROUPS:
        n = w @ np.asarray(ep["n"][g], np.float64)
        e = w @ np.asarray(ep[which][g], np.float64)
        parts.append(e / np.maximum(n, 1) / scored[f"spread_{g}"])
    return np.mean(parts, axis=0)
