"""Matplotlib figures of the retrieval and co-training benchmarks (PNG, ``docs/figures/``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIGURES = Path(__file__).resolve().parents[3] / "docs" / "figures"
KS = (1, 10, 100)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def precision_figure(panels: dict[str, dict[str, dict]], random_p: float,
                     path: str | Path) -> Path:
    """Grouped bars of precision@1/10/100 per configuration, one panel per variant.

    Parameters
    ----------
    panels : variant title -> configuration name -> {"p": {k: precision}}
    random_p : precision of random sampling (a dashed line)
    path : the PNG to write
    """
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False,
                             gridspec_kw={"width_ratios": [max(len(v), 1) for v in
                                                           panels.values()]})
    for ax, (title, rows) in zip(axes[0], panels.items(), strict=True):
        names = list(rows)
        x = np.arange(len(names))
        for j, k in enumerate(KS):
            vals = [rows[n]["p"].get(k, rows[n]["p"].get(str(k), np.nan)) for n in names]
            ax.bar(x + (j - 1) * 0.27, vals, 0.27, label=f"p@{k}")
        ax.axhline(random_p, color="k", ls="--", lw=1, label="random")
        ax.set_xticks(x, [n.replace(" + ", "\n+ ").replace(": ", ":\n") for n in names],
                      fontsize=7)
        ax.set_ylim(0, 1.22)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("precision (anchor's skill)")
    axes[0][0].legend(fontsize=8, loc="upper left", ncol=4)
    fig.tight_layout()
    return _save(fig, path)


def scale_figure(cells: list[dict], path: str | Path) -> Path:
    """Held-out error against robot-data scale, one line per human stream, 42 and 88 dims.

    ``cells`` rows: ``scale``, ``stream``, ``mse_shared`` and ``mse_all`` as (mean, std),
    original units.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, title in ((axes[0], "mse_shared", "shared 42 dims"),
                           (axes[1], "mse_all", "all 88 dims")):
        for stream in sorted({c["stream"] for c in cells}):
            rows = sorted((c for c in cells if c["stream"] == stream), key=lambda c: c["scale"])
            s = [c["scale"] for c in rows]
            m = [c[key][0] for c in rows]
            e = [c[key][1] for c in rows]
            ax.errorbar(s, m, yerr=e, marker="o", capsize=3, label=stream)
        ax.set_xscale("log", base=2)
        scales = sorted({c["scale"] for c in cells})
        ax.set_xticks(scales, [f"{x:g}x" for x in scales])
        ax.set_xlabel("robot data (x base size)")
        ax.set_ylabel("held-out action-chunk MSE")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    import io

    from simdex.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path
