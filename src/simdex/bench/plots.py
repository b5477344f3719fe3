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


def scale_figure(cells: list[dict], path: str | Path,
                 keys: tuple = (("mse_shared", "shared 42 dims"), ("mse_all", "all 88 dims")),
                 baselines: tuple | None = None) -> Path:
    """Held-out error against robot-data scale, one line per human stream, one panel per key.

    ``cells`` rows: ``scale``, ``stream`` and each of ``keys``' scores as (mean, std), original
    units; ``keys``: two (score, panel title) pairs; ``baselines``: per panel, the cells' key
    of a trivial predictor's score drawn as a dashed line (e.g. the held state).
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for i, (ax, (key, title)) in enumerate(zip(axes, keys, strict=True)):
        if baselines:
            name, label = baselines[i]
            rows = sorted((c for c in cells if name in c), key=lambda c: c["scale"])
            ax.plot([c["scale"] for c in rows], [c[name][0] for c in rows], "k--", lw=1,
                    label=label)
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


def robustness_figure(res: dict, path: str | Path) -> Path:
    """Motion-only Stage II p@10 against the size of each corruption, as is and aligned
    (``simdex bench robustness``); the clean value dashed."""
    plt = _plt()
    fams = [f for f in ("offset", "rotation", "scale", "slower")
            if any(r["family"] == f for r in res["rows"])]
    fig, axes = plt.subplots(1, len(fams), figsize=(3.6 * len(fams), 3.4), squeeze=False)
    clean = next(r["p"]["rank"][10] for r in res["rows"] if r["corruption"] == "clean"
                 and r["variant"] == "as is" and r["config"] == "motion only")
    units = {"offset": "wrist offset (cm)", "rotation": "wrist rotation (°)",
             "scale": "hand scale (×)", "slower": "demos slower (×)"}
    for ax, fam in zip(axes[0], fams, strict=True):
        for variant, style in (("as is", "o-"), ("aligned", "s-"),
                               ("aligned + time scales", "^--")):
            pts = sorted((r["size"], r["p"]["rank"][10]) for r in res["rows"]
                         if r["family"] == fam and r["variant"] == variant
                         and r["config"] == "motion only")
            if fam == "offset":  # one point per size: the worst direction
                worst: dict[float, float] = {}
                for x, y in pts:
                    worst[x] = min(worst.get(x, 1.0), y)
                pts = sorted(worst.items())
            if pts:
                ax.plot(*zip(*pts, strict=True), style, label=variant, ms=4)
        ax.axhline(clean, color="k", ls=":", lw=1, label="clean")
        ax.axhline(0.9 * clean, color="r", ls=":", lw=0.8, label="0.9 × clean")
        ax.set_xlabel(units[fam])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("p@10, motion only, Stage II")
    axes[0][0].legend(fontsize=7, loc="lower left")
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
