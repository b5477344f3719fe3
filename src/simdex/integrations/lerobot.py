"""Co-training a LeRobot policy on a simdex export (``simdex export lerobot``): the two weighted
streams and the masked loss of SiMDex §3.3, for LeRobot's own training loop.

    >>> from simdex.integrations.lerobot import stream_sampler, masked_loss   # doctest: +SKIP
    >>> ds = LeRobotDataset("simdex-export", root="out/lerobot",
    ...                     delta_timestamps={"action": [k / 30 for k in range(30)],
    ...                                       "mask.action": [k / 30 for k in range(30)]})
    >>> loader = DataLoader(ds, batch_size=32, sampler=stream_sampler("out/lerobot"))
    >>> loss = masked_loss(policy_prediction, batch)          # human rows: shared dims only

Nothing here imports ``lerobot``: the sampler reads the export's parquet files, and the loss works
on the batch dicts LeRobot's ``DataLoader`` yields (``action``, ``mask.action``,
``action_is_pad``), so the same code serves any trainer that reads the export.

- **Streams.** :func:`stream_weights` gives every frame that starts a simdex sample
  (``sample_start``) a draw weight: the robot stream's weight (1) and the human stream's
  (``human_weight``, 1 in the paper) split evenly over each stream's starts; other frames get 0.
  A uniform sampler would draw human frames in proportion to their count (2.4 % of a G1 export).
- **Loss.** :func:`masked_loss` is the mean squared error over the entries ``mask.action`` marks
  real and that are not padding: human rows supervise only the 42 shared dims, and masked dims
  get exactly zero gradient.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROBOT, HUMAN = 0, 1  # the export's ``source`` codes (simdex.train.data.STREAM_NAMES)


def export_columns(root: str | Path, columns: tuple[str, ...] = ("source", "sample_start")
                   ) -> dict[str, np.ndarray]:
    """Columns of an export's frames, in dataset order (its ``data/`` parquet files)."""
    import pyarrow.parquet as pq

    from simdex.errors import InputError

    files = sorted((Path(root) / "data").rglob("*.parquet"))
    if not files:
        raise InputError(str(root), "no data/*.parquet: not a LeRobot v3.0 dataset")
    tables = [pq.read_table(f, columns=["index", *columns]) for f in files]
    out = {}
    index = np.concatenate([t.column("index").to_numpy() for t in tables])
    order = np.argsort(index, kind="stable")
    for c in columns:
        col = np.concatenate([np.asarray(t.column(c).to_pylist()).reshape(len(t), -1)[:, 0]
                              for t in tables])
        out[c] = col[order]
    return out


def stream_weights(source: np.ndarray, sample_start: np.ndarray, human_weight: float = 1.0
                   ) -> np.ndarray:
    """Per-frame draw weights ``(n,)`` float64 for the two streams.

    Parameters
    ----------
    source : int (n,) 0 robot, 1 human;  sample_start : bool (n,) a sample starts here
    human_weight : the human stream's weight against the robot stream's 1

    Returns
    -------
    Weights summing to ``1 + human_weight`` (or 1 when a stream is empty), 0 off sample starts.
    """
    source = np.asarray(source).reshape(-1)
    start = np.asarray(sample_start, bool).reshape(-1)
    w = np.zeros(len(source))
    for code, weight in ((ROBOT, 1.0), (HUMAN, float(human_weight))):
        rows = start & (source == code)
        if rows.any():
            w[rows] = weight / rows.sum()
    return w


def stream_sampler(export: str | Path, human_weight: float = 1.0, num_samples: int | None = None,
                   seed: int = 0):
    """A ``torch.utils.data.WeightedRandomSampler`` over an export's frames (see the module
    docstring); ``num_samples`` defaults to the number of sample starts."""
    import torch

    cols = export_columns(export)
    w = stream_weights(cols["source"], cols["sample_start"], human_weight)
    g = torch.Generator().manual_seed(seed)
    return torch.utils.data.WeightedRandomSampler(
        torch.as_tensor(w, dtype=torch.float64), num_samples or int((w > 0).sum()),
        replacement=True, generator=g)


def masked_loss(pred, batch: dict, key: str = "action", mask_key: str = "mask.action",
                pad_key: str = "action_is_pad", error: str = "mse"):
    """Mean squared (or absolute, ``error="l1"``, ACT's loss) error over real, unpadded entries.

    Parameters
    ----------
    pred : tensor (B, T, 88) or (B, 88), the policy's prediction of ``batch[key]``
    batch : a LeRobot batch with ``key`` and ``mask_key`` of the same shape, and optionally
        ``pad_key`` (B, T) (LeRobot's padding past an episode's end)

    error : "mse" (squared error) or "l1" (absolute error)

    Returns
    -------
    A scalar tensor: ``sum(m · (pred − target)²) / sum(m)`` (``|pred − target|`` for l1);
    masked entries contribute nothing and get no gradient.
    """
    import torch

    if error not in ("mse", "l1"):
        raise ValueError(f"error={error!r}: 'mse' or 'l1'")

    target = batch[key].to(pred.dtype)
    m = batch[mask_key].to(torch.bool)
    if pad_key in batch and m.ndim == 3:
        m = m & ~batch[pad_key].to(torch.bool)[..., None]
    m = m.to(pred.dtype)
    err = torch.where(m > 0, pred - target, torch.zeros_like(pred))
    err = err * err if error == "mse" else err.abs()
    return (err * m).sum() / m.sum().clamp_min(1.0)
