"""The PNG of ``simdex robot check``: each hand's skeleton in the canonical wrist frame.

Per hand two views of the canonical wrist frame (metres, the wrist at the origin): the palm
plane (x toward the middle knuckle, z toward the index side) and the side (x, y out of the palm).
The robot at rest is drawn in black, at a few dataset frames (most open, median, most closed by
mean wrist-to-tip distance) in colour, and a human hand from the pool (its frame nearest the
pool's median fingertips; the pool stores no knuckles, so wrist-to-tip rays) in grey.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from simdex.layout import FINGERS, HANDS

VIEWS = (("palm plane", 0, 2, "z: toward the index side (m)"),
         ("side", 0, 1, "y: out of the palm (m)"))
FRAME_COLOURS = ("tab:blue", "tab:orange", "tab:green")


def _segments(kn: dict | None, tips: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """Line segments of a skeleton (wrist at the origin): palm outline and fingers."""
    o = np.zeros(3)
    k = {n: np.asarray(v) for n, v in (kn or {}).items()}
    row = [k[n] for n in ("index", "middle", "ring", "little") if n in k]
    if not row:  # no knuckles (a human from the pool, a frame from a body's axes): rays
        return [(o, np.asarray(t)) for t in tips.values()]
    segs = [(o, row[0])] + list(zip(row[:-1], row[1:], strict=True)) + [(row[-1], o)]
    if "ring" not in k and "middle" in k and "little" in k:
        k["ring"] = (k["middle"] + k["little"]) / 2
    return segs + [(k.get(f, o), np.asarray(t)) for f, t in tips.items()]


def _draw(ax, segs, a: int, b: int, **kw) -> None:
    """One line artist per skeleton (segments NaN-separated): a few artists draw fast."""
    xs = [v for p, q in segs for v in (p[a], q[a], np.nan)]
    ys = [v for p, q in segs for v in (p[b], q[b], np.nan)]
    ax.plot(xs, ys, **kw)


def _dataset_frames(res, emb, fk, cols) -> dict[str, list[tuple[str, dict, dict]]]:
    """Per hand [(label, knuckles, tips)] in the canonical frame at three dataset frames."""
    from simdex.robot.check import points, set_pose

    out: dict[str, list] = {s: [] for s in res.hands}
    if fk is None or cols is None or not res.hands:
        return out
    adr, q = fk.joint_values(cols)
    wrist, tips = fk.run(adr, q)  # (n, 2, 4, 4), (n, 2, 5, 3) in the base frame
    d = np.linalg.norm(tips - wrist[:, :, None, :3, 3], axis=-1) * fk.tip_mask[None]
    score = d.sum(axis=(1, 2))
    order = np.argsort(score, kind="stable")
    picks = [("most closed", order[0]), ("median", order[len(order) // 2]),
             ("most open", order[-1])]
    for label, t in picks:
        set_pose(fk, adr, q[t])
        for side, rep in res.hands.items():
            if rep.axes is None:
                continue
            M = np.asarray(rep.axes)  # the rest pose's, as on import
            kn, tp = points(fk, emb.hands[side])
            out[side].append((f"{label} ({_where(res, int(t))})",
                              {k: M.T @ v for k, v in kn.items()},
                              {f: M.T @ v for f, v in tp.items()}))
    set_pose(fk)
    return out


def _where(res, t: int) -> str:
    """"episode E, frame F" of row ``t`` of the concatenated episodes the check read."""
    ends = np.cumsum(res.episode_lengths)
    k = int(np.searchsorted(ends, t, side="right"))
    return f"episode {res.episodes_read[k]}, frame {t - (ends[k - 1] if k else 0)}"


def _human(pool) -> dict[str, dict]:
    """Per hand the fingertips of the pool frame nearest the median fingertips."""
    from simdex.layout import tips_slice
    from simdex.pool import Pool

    p = Pool.open(pool)
    valid = np.asarray(p.valid)
    out = {}
    for h, side in enumerate(HANDS):
        rows = np.flatnonzero(valid & (1, 2)[h])
        if not len(rows):
            continue
        t = np.asarray(p.action[rows][:, tips_slice(h)], np.float64).reshape(-1, 5, 3)
        k = int(np.argmin(np.linalg.norm(t - np.median(t, axis=0), axis=(1, 2))))
        out[side] = {f: t[k, i] for i, f in enumerate(FINGERS)}
    return out


def plot_check(res, emb, fk, cols, pool, out: str | Path) -> Path:
    """Write the PNG (atomically) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simdex.io import atomic_write_bytes

    out = Path(out)
    frames = _dataset_frames(res, emb, fk, cols)
    human = _human(pool) if pool is not None else {}
    sides = [s for s in HANDS if s in res.hands] or list(HANDS)
    fig, axes = plt.subplots(len(sides), 2, figsize=(11, 4.6 * len(sides)), squeeze=False)
    for r, side in enumerate(sides):
        rep = res.hands.get(side)
        for c, (title, a, b, ylabel) in enumerate(VIEWS):
            ax = axes[r, c]
            if side in human:
                _draw(ax, _segments(None, human[side]), a, b, color="0.6", ls="--", lw=1.5,
                      label="human (pool)")
                for f, p in human[side].items() if c == 0 else ():
                    ax.annotate(f[0], (p[a], p[b]), fontsize=7, color="0.45", xytext=(2, -8),
                                textcoords="offset points")
            for (label, kn, tp), colour in zip(frames.get(side, []), FRAME_COLOURS,
                                               strict=False):
                _draw(ax, _segments(kn, tp), a, b, color=colour, lw=1.2, label=label)
            if rep is not None and rep.tips is not None:
                _draw(ax, _segments(rep.knuckles, rep.tips), a, b, color="k", lw=2.2,
                      label="robot at rest")
                for f, p in rep.tips.items() if c == 0 else ():
                    ax.annotate(f, (p[a], p[b]), fontsize=8, xytext=(3, 3),
                                textcoords="offset points")
            else:
                why = ("no rest pose: kinematics = 'poses'" if emb is None or
                       emb.kinematics == "poses" else "no canonical frame\n(see the check's "
                                                      "errors)")
                ax.text(0.5, 0.5, why,
                        transform=ax.transAxes, ha="center", va="center", color="tab:red")
            ax.plot([0], [0], "k^", ms=8)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            ax.set_title(f"{side} hand: {title}")
            ax.set_xlabel("x: forward, toward the middle knuckle (m)")
            ax.set_ylabel(ylabel)
            if r == 0 and c == 0 and ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8, loc="best")
    fig.suptitle(f"simdex robot check: {res.embodiment}", fontsize=12)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, buf.getvalue())
    return out
