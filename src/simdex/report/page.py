"""A static HTML report of a mining run: what was mined, and why (SiMDex Fig. 4).

    >>> from simdex.report.page import write_report                         # doctest: +SKIP
    >>> write_report("out/run", "out/report")                          # → out/report/index.html

The page needs no server and no network: inline CSS, no scripts, and every figure a PNG file
next to ``index.html`` (``fig-*.png``; stale ones from an earlier report are removed). Sections:

1. summary: pool, robot store, anchors, counts, time and peak memory per stage, the config;
2. anchors: for a few anchors per robot task (preferring episodes with video) the anchor beside
   the top candidate after each stage that ran (recall, rank, rerank): wrist paths, fingertip
   paths, speed waveforms (see :mod:`simdex.report.plots`), video frames, and every stage's rank
   and score of each shown candidate;
3. composition of the mined subset: human tasks per robot task, episodes per task, how many
   anchors share a sample;
4. score distributions per stage;
5. skipped or flagged inputs: the stores' ``errors.parquet``, the run's ``flagged_videos`` and
   videos this report could not read.

The same run gives byte-identical files.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from html import escape
from pathlib import Path

import numpy as np

from simdex.cascade.run import Run
from simdex.errors import InputError, SimdexError
from simdex.io import atomic_write_bytes
from simdex.layout import FPS
from simdex.report.plots import (
    Panel,
    bar_figure,
    hist_figure,
    motion_figure,
    score_figure,
    video_strip,
    window_motion,
)
from simdex.store import Store

log = logging.getLogger(__name__)

STAGE_ORDER = ("recall", "rank", "rerank")
SCORE_MEANING = {
    "recall": "fused RRF score (higher is better)",
    "rank": "rank sum r_tr+r_rot+r_fg+r_ee (lower is better)",
    "rerank": "optical-flow cosine similarity (higher is better)",
}


@dataclass
class _Ctx:
    """Everything the sections read, and the figures they write."""

    run: Run
    pool: Store
    robot: Store | None
    out: Path
    cand: dict[str, np.ndarray] | None
    stages: list[str]
    images: dict[str, bytes] = field(default_factory=dict)
    unreadable: dict[str, str] = field(default_factory=dict)
    hubs: list[int] = field(default_factory=list)  # :func:`_hub_samples`, found once

    def mined_rows(self, rows: np.ndarray) -> np.ndarray:
        """The final-stage rows among ``rows`` that made the mined subset: the run's ``mined``
        flags (hubs capped), or, for runs written before them, the top ``per_anchor``."""
        c = self.cand
        rows = rows[c["stage"][rows] == self.stages[-1]]
        if "mined" in c:
            return rows[c["mined"][rows]]
        return rows[c["rank"][rows] <= int(self.run.info["config"].get("per_anchor", 10))]

    def image(self, name: str, png: bytes, alt: str) -> str:
        """Keep ``png`` as ``fig-<name>.png``; the ``<img>`` tag that shows it."""
        fname = f"fig-{name}.png"
        self.images[fname] = png
        return f'<img src="{fname}" alt="{escape(alt)}">'


def _open_stores(run: Run, pool: str | Path | None, robot: str | Path | None
                 ) -> tuple[Store, Store | None]:
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    inputs = run.info.get("inputs", {})
    p = Pool.open(pool or inputs["pool"]["path"])
    r_path = robot or inputs.get("robot", {}).get("path")
    return p, (RobotStore.open(r_path) if r_path else None)


def _columns(run: Run) -> dict[str, np.ndarray] | None:
    if run.candidates is None:
        return None
    return {c: run.candidates.column(c).to_numpy(zero_copy_only=False)
            for c in run.candidates.column_names}


def write_report(run_dir: str | Path, out_dir: str | Path,
                 anchors: int | Sequence[tuple[int, int]] | None = None, per_task: int = 3, *,
                 pool: str | Path | None = None, robot: str | Path | None = None,
                 progress=None, recording: str | Path | bool | None = None) -> Path:
    """Write the HTML report of the run at ``run_dir`` into ``out_dir``.

    Parameters
    ----------
    run_dir : str or Path
        A finished run directory (``simdex mine`` or ``simdex sample-random``).
    out_dir : str or Path
        Where ``index.html`` and its PNGs go (created if missing).
    anchors : int, sequence of (robot episode, anchor frame), or None
        Anchors shown in detail: None for ``per_task`` per robot task, an int for that many
        in all (spread over the robot tasks), or explicit anchors of the run.
    per_task : int
        Anchors per robot task when ``anchors`` is None.
    pool, robot : str or Path, optional
        The stores, when they moved since the run (default: the paths in ``run.json``).
    progress : callable, optional
        Called as ``progress(anchors_drawn, anchors)`` while the detailed anchors are drawn.
    recording : path, True or None
        The run's Rerun recording to link (``simdex view``): a path; True to write one into
        ``out_dir`` (``run.rrd``; needs ``simdex[view]``); None to link ``RUN.rrd`` beside the
        run directory if ``simdex view`` wrote it there.

    Returns
    -------
    Path
        ``out_dir / "index.html"``.
    """
    run = Run.open(run_dir)
    p, r = _open_stores(run, pool, robot)
    cand = _columns(run)
    if cand is not None and run.info.get("curation"):
        from simdex.curation import curated_subset, read_curation

        # the curated subset's rows, refilled as mined.parquet was (candidates.parquet keeps
        # the cascade's own flags)
        cur = curated_subset(run, p, read_curation(run.path))
        cand["mined"], cand["rejected"] = cur.flags, cur.rejected_rows
    stages = [s for s in STAGE_ORDER if cand is not None and s in set(cand["stage"])]
    ctx = _Ctx(run, p, r, Path(out_dir), cand, stages)
    ctx.hubs = _hub_samples(ctx)
    ctx.out.mkdir(parents=True, exist_ok=True)
    log.info("report of %s: %d stages, writing %s", run.path, len(stages), ctx.out)
    rec = _recording(run.path, ctx.out, recording, cand is not None)
    body = [_summary(ctx, rec)]
    if cand is not None and r is not None:
        from simdex.report.clips import every_anchor_section

        chosen = choose_anchors(cand, r, anchors, per_task)
        body.append(_anchor_section(ctx, chosen, progress))
        body.append(_anchor_index(ctx))
        body.append(every_anchor_section(ctx, rec))
        body.append(_composition(ctx))
        body.append(_scores(ctx))
    else:
        body.append(section("anchors", "Anchors", "<p>Not a mining run (no candidates): "
                             "nothing to compare.</p>"))
    body.append(_skipped(ctx))
    for name, png in sorted(ctx.images.items()):
        atomic_write_bytes(ctx.out / name, png)
    for old in sorted(ctx.out.glob("fig-*.png")):
        if old.name not in ctx.images:
            old.unlink()
    title = f"simdex {run.info.get('kind', '')} run: {run.path}"
    from simdex.report.clips import CSS

    page = PAGE.format(title=escape(title), body="\n".join(body), clips_css=CSS)
    index = ctx.out / "index.html"
    atomic_write_bytes(index, page.encode())
    log.info("wrote %s (%d figures)", index, len(ctx.images))
    return index


def _recording(run_dir: Path, out: Path, recording, mined: bool) -> str | None:
    """The recording's path relative to the report (see :func:`write_report`), or None."""
    import os

    if recording is True and mined:
        from simdex.view import write_recording

        out.mkdir(parents=True, exist_ok=True)
        recording = write_recording(run_dir, out / "run.rrd").path
    elif recording is None:
        beside = run_dir.parent / f"{run_dir.resolve().name}.rrd"
        recording = beside if beside.exists() else None
    if not recording:
        return None
    return os.path.relpath(Path(recording), out)


# ---------------------------------------------------------------------------------------------
# Summary.


def _summary(ctx: _Ctx, recording: str | None = None) -> str:
    info = ctx.run.info
    counts = info.get("counts", {})
    pm = ctx.pool.manifest
    rows = [("run", str(ctx.run.path)), ("kind", info.get("kind", "?")),
            ("pool", f"{ctx.pool.path} — {pm['n_episodes']:,} episodes, "
                     f"{pm['n_samples']:,} samples, {pm['n_errors']:,} skipped inputs")]
    if ctx.robot is not None:
        rm = ctx.robot.manifest
        tasks = sorted(set(ctx.robot.column("task")))
        rows.append(("robot store", f"{ctx.robot.path} — {rm['n_episodes']:,} episodes, "
                                    f"{rm['n_samples']:,} samples, {len(tasks)} tasks"))
    rows += [(k.replace("_", " "), f"{v:,}") for k, v in sorted(counts.items())]
    if "recall_index" in info:
        rows.append(("recall index", info["recall_index"]))
    html = kv_table(rows)
    times, peaks = info.get("time_s", {}), info.get("peak_rss_bytes", {})
    if times:
        order = [s for s in ("index", *STAGE_ORDER) if s in times] + sorted(
            set(times) - {"index", *STAGE_ORDER})
        html += "<h3>Time and peak memory per stage</h3>" + table(
            ["stage", "time (s)", "peak RSS (MiB)"],
            [[s, f"{times[s]:.2f}", f"{peaks.get(s, 0) / 2**20:,.0f}"] for s in order]
            + [["total", f"{sum(times.values()):.2f}",
                f"{max(peaks.values(), default=0) / 2**20:,.0f}"]])
    html += _cascade_facts(ctx)
    html += "<h3>Config</h3>" + kv_table(_flat_config(info.get("config", {})))
    import os

    links = []
    for name in ("mined.parquet", "candidates.parquet", "run.json"):
        if (ctx.run.path / name).exists():
            rel = os.path.relpath(ctx.run.path / name, ctx.out)
            links.append(f'<a href="{escape(rel)}">{escape(name)}</a>')
    if recording:
        links.append(f'<a href="{escape(recording)}">Rerun recording</a> (<code>rerun '
                     f'{escape(recording)}</code>)')
    html += "<p>Run files: " + " · ".join(links) + "</p>"
    return section("summary", "Summary", html)


def _flat_config(cfg: dict, prefix: str = "") -> list[tuple[str, str]]:
    """The run's config as (key, value) rows, nested settings as ``recall.recall_k``."""
    rows: list[tuple[str, str]] = []
    for k in sorted(cfg):
        v = cfg[k]
        if isinstance(v, dict):
            rows += _flat_config(v, f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", json.dumps(v) if not isinstance(v, str) else v))
    return rows


def _cascade_facts(ctx: _Ctx) -> str:
    """Idle anchors, hubs, alignment and time scales of a mining run, as rows."""
    info = ctx.run.info
    rows = []
    idle = info.get("idle")
    if idle:
        rows.append(("idle anchors", f"{idle['idle_anchors']:,} of {idle['anchors_total']:,} "
                     + ("left out" if idle["skipped"] else "mined (--keep-idle)")))
        rows.append(("idle pool windows", f"{idle['idle_pool_samples']:,} "
                     + ("not indexed" if idle["skipped"] else "indexed")))
    hubs = info.get("hubness")
    if hubs:
        b, a = hubs["before"], hubs["after"]
        rows.append((f"hubs (top {hubs['k']} lists)",
                     f"most-chosen sample {b['top_sample']} served {b['top_anchors']:,} anchors "
                     f"({b['max_share']:.1%}), k-occurrence skewness {b['skewness']:.2f}; in the "
                     f"mined subset (cap {hubs['cap'] or 'none'}): {a['max_share']:.1%}, "
                     f"skewness {a['skewness']:.2f}"))
        corr = hubs.get("correction")
        if corr:
            u = corr.get("uncorrected")
            rows.append(("hub correction", (
                f"{corr['requested']} asked, too few anchors or pool samples for k "
                f"{corr['k']}: none" if corr.get("fallback") else
                f"{corr['method']} (k {corr['k']}, fitted on {corr['probe_anchors']:,} anchors)"
                + (f"; without it the top {hubs['k']} lists' largest share was "
                   f"{u['max_share']:.1%}, skewness {u['skewness']:.2f}" if u else ""))))
    sub = info.get("subset")
    if sub:
        capped = sub["cap"] is not None and sub["united"] > sub["cap"]
        rows.append(("mined subset", f"{sub['kept']:,} samples, {sub['pool_share']:.1%} of the "
                     "pool" + (f" (the anchors' lists unite to {sub['united']:,}; the cap keeps "
                               f"the best-ranked {sub['cap']:,})" if capped else "")))
    cur = info.get("curation")
    if cur:
        rows.append(("curation", f"{cur['rejected_samples']:,} of {cur['uncurated_mined']:,} "
                     f"mined samples rejected ({cur['rejections']:,} rejections in "
                     f"curation.json); {cur['rejected_places']:,} anchor places lost, "
                     f"{cur['refilled_places']:,} taken by the anchors' next candidates "
                     f"({cur['new_samples']:,} samples new to the subset): {cur['mined']:,} "
                     "samples"))
    aligned = info.get("inputs", {}).get("robot", {}).get("aligned_to")
    rows.append(("robot store read", f"aligned to {aligned}" if aligned else "as imported"))
    if "time_scales" in info:
        rows.append(("time scales", ", ".join(f"{r:g}" for r in info["time_scales"])))
    return "<h3>What the cascade did</h3>" + kv_table(rows) if rows else ""


# ---------------------------------------------------------------------------------------------
# Anchors.


def choose_anchors(cand: dict[str, np.ndarray], robot: Store,
                   anchors: int | Sequence[tuple[int, int]] | None = None,
                   per_task: int = 3) -> list[tuple[int, int]]:
    """Anchors to show, as (robot episode, anchor frame) pairs, deterministic.

    Per robot task, anchors are taken one episode at a time (episodes with video first, then by
    id), each episode's anchor nearest its middle first (episode starts are often still).
    ``anchors`` None: ``per_task`` per task; an int: that many, round robin over the tasks
    (sorted by name); a sequence: those anchors, checked to be in the run.
    """
    pairs = sorted(set(zip(cand["anchor_episode"].tolist(), cand["anchor_frame"].tolist(),
                           strict=True)))
    if anchors is not None and not isinstance(anchors, int | np.integer):
        chosen = [(int(e), int(f)) for e, f in anchors]
        missing = sorted(set(chosen) - set(pairs))
        if missing:
            raise SimdexError(f"anchors {missing} are not anchors of this run")
        return chosen
    by_ep: dict[int, list[int]] = {}
    for e, f in pairs:
        by_ep.setdefault(e, []).append(f)
    tasks, video = robot.column("task"), robot.column("has_video")
    prefs: dict[str, list[tuple[int, int]]] = {}
    for e in sorted(by_ep, key=lambda e: (not video[e], e)):
        prefs.setdefault(str(tasks[e]), []).append(e)
    lists = {t: _round_robin([_middle_first(by_ep[e], e) for e in eps])
             for t, eps in sorted(prefs.items())}
    if anchors is None:
        return [a for t in sorted(lists) for a in lists[t][:per_task]]
    return _round_robin(list(lists.values()))[:int(anchors)]


def _middle_first(frames: list[int], episode: int) -> list[tuple[int, int]]:
    mid = (len(frames) - 1) / 2
    order = sorted(range(len(frames)), key=lambda i: (abs(i - mid), i))
    return [(episode, frames[i]) for i in order]


def _round_robin(lists: list[list]) -> list:
    out = []
    for k in range(max((len(x) for x in lists), default=0)):
        out += [x[k] for x in lists if k < len(x)]
    return out


def _anchor_rows(cand: dict[str, np.ndarray], episode: int, frame: int) -> np.ndarray:
    return np.flatnonzero((cand["anchor_episode"] == episode) & (cand["anchor_frame"] == frame))


def _tops(ctx: _Ctx, rows: np.ndarray) -> list[tuple[str, int, int, dict]]:
    """Per stage the top candidate (stage, pool episode, start frame, stage → (rank, score))."""
    c = ctx.cand
    out = []
    for stage in ctx.stages:
        mine = rows[c["stage"][rows] == stage]
        if not len(mine):
            continue
        best = mine[np.lexsort((c["start_frame"][mine], c["episode"][mine], c["rank"][mine]))[0]]
        ep, fr = int(c["episode"][best]), int(c["start_frame"][best])
        same = rows[(c["episode"][rows] == ep) & (c["start_frame"][rows] == fr)]
        scores = {str(c["stage"][i]): (int(c["rank"][i]), float(c["score"][i])) for i in same}
        out.append((stage, ep, fr, scores))
    return out


def _video_of(store: Store, episode: int) -> tuple[Path | None, int]:
    """(video file, frame offset of the episode in it), as Stage III finds it."""
    rel = store.episodes.column("video")[episode].as_py()
    if not rel:
        return None, 0
    meta = json.loads(store.episodes.column("metadata")[episode].as_py() or "{}")
    offset = int(round(float(meta.get("video_from", 0.0) or 0.0) * FPS))
    return Path(store.manifest.get("source_root", "")) / rel, offset


def _strip(ctx: _Ctx, store: Store, episode: int, frame: int, name: str, label: str) -> str:
    """A labelled strip of video frames of one window, or a line saying why there is none."""
    path, offset = _video_of(store, episode)
    if path is None:
        return f'<p class="strip">{escape(label)}: <span class="muted">no video</span></p>'
    try:
        png = video_strip(path, offset + frame)
    except InputError as e:
        log.warning("report: no frames from %s: %s", path, e.reason)
        ctx.unreadable[str(path)] = e.reason
        return (f'<p class="strip">{escape(label)}: <span class="muted">video unreadable: '
                f'{escape(e.reason)}</span></p>')
    img = ctx.image(name, png, f"video frames of {path.name} from frame {offset + frame}")
    return f'<p class="strip">{escape(label)} ({escape(path.name)})</p>{img}'


def _one_anchor(ctx: _Ctx, k: int, episode: int, frame: int) -> str:
    robot, pool = ctx.robot, ctx.pool
    tops = _tops(ctx, _anchor_rows(ctx.cand, episode, frame))
    a_sample = int(robot.sample_id(np.array([episode]), np.array([frame]))[0])
    panels = [Panel(f"anchor: robot {episode}:{frame}", window_motion(robot, a_sample))]
    for stage, ep, fr, _ in tops:
        s = int(pool.sample_id(np.array([ep]), np.array([fr]))[0])
        panels.append(Panel(f"{stage} top: human {ep}:{fr}", window_motion(pool, s)))
    log.info("report: anchor %d:%d (%d panels)", episode, frame, len(panels))
    fig = ctx.image(f"anchor{k:02d}-motion", motion_figure(panels),
                    f"motion of anchor {episode}:{frame} and its top candidates")
    r_task = str(robot.column("task")[episode])
    rows = [["anchor", f"robot {episode}:{frame}", escape(r_task),
             escape(str(robot.column("instruction")[episode])), *["" for _ in ctx.stages]]]
    strips = [_strip(ctx, robot, episode, frame, f"anchor{k:02d}-video-anchor",
                     f"anchor, robot {episode}:{frame}")]
    for stage, ep, fr, scores in tops:
        rows.append([f"{stage} top", f"human {ep}:{fr}", escape(str(pool.column("task")[ep])),
                     escape(str(pool.column("instruction")[ep])),
                     *[_score_cell(scores.get(s)) for s in ctx.stages]])
        strips.append(_strip(ctx, pool, ep, fr, f"anchor{k:02d}-video-{stage}",
                             f"{stage} top, human {ep}:{fr}"))
    head = ["", "episode:frame", "task", "instruction",
            *[f"{s} rank / score" for s in ctx.stages]]
    chosen, chosen_strips = _mined_list(ctx, k, episode, frame)
    return (f'<h3 id="anchor-{k}">Anchor {k + 1}: robot episode {episode}, frame {frame} '
            f'— {escape(r_task)}</h3>{fig}' + table(head, rows, raw=True)
            + "<h4>What was mined for this anchor (final stage, in order)</h4>" + chosen
            + "<h4>Video frames +0, +10, +20, +30 of each window: the anchor, each stage's top, "
              "then the mined samples</h4>" + "".join(strips) + "".join(chosen_strips))


MINED_SHOWN = 3
"""Mined samples of each detailed anchor shown with their clips."""


def _clip_source(store: Store, episode: int, frame: int) -> str:
    """Source file and frame range of a window, and of its clip in the video."""
    path = str(store.column("path")[episode])
    video, offset = _video_of(store, episode)
    clip = (f"; video {video.name} frames {offset + frame}–{offset + frame + 30}" if video
            else "; no video")
    return f"{path} frames {frame}–{frame + 30}{clip}"


def _mined_list(ctx: _Ctx, k: int, episode: int, frame: int) -> tuple[str, list[str]]:
    """The anchor's mined samples: a table (rank, sample, task, source, flags) and the clips of
    the first :data:`MINED_SHOWN`."""
    c = ctx.cand
    rows = _anchor_rows(c, episode, frame)
    final = ctx.mined_rows(rows)
    final = final[np.argsort(c["rank"][final], kind="stable")]
    hubs = set(ctx.hubs)
    out, strips = [], []
    for j, i in enumerate(final):
        ep, fr = int(c["episode"][i]), int(c["start_frame"][i])
        sample = int(ctx.pool.sample_id(np.array([ep]), np.array([fr]))[0])
        flags = []
        if sample in hubs:
            flags.append("hub")
        if "no_video" in c and ctx.stages[-1] == "rerank" and c["no_video"][i]:
            flags.append("not verified by flow")
        out.append([str(int(c["rank"][i])), f"human {ep}:{fr}",
                    str(ctx.pool.column("task")[ep]), _clip_source(ctx.pool, ep, fr),
                    ", ".join(flags)])
        if j < MINED_SHOWN:
            strips.append(_strip(ctx, ctx.pool, ep, fr, f"anchor{k:02d}-video-mined{j}",
                                 f"mined #{int(c['rank'][i])}, human {ep}:{fr}"))
    head = ["rank", "episode:frame", "task", "source and frames", "flags"]
    anchor_src = ("<p>Anchor source: " + escape(_clip_source(ctx.robot, episode, frame))
                  + "</p>")
    return anchor_src + (table(head, out) if out else "<p>nothing mined</p>"), strips


def _hub_samples(ctx: _Ctx) -> list[int]:
    """Pool samples that would have served more anchors than the run's cap allows."""
    hubs = ctx.run.info.get("hubness") or {}
    cap = hubs.get("cap")
    if not cap or ctx.cand is None:
        return []
    c = ctx.cand
    rows = np.flatnonzero((c["stage"] == ctx.stages[-1])
                          & (c["rank"] <= int(hubs.get("k", 10))))
    s = ctx.pool.sample_id(c["episode"][rows], c["start_frame"][rows])
    uniq, n = np.unique(s, return_counts=True)
    return uniq[n > cap].tolist()


def _anchor_index(ctx: _Ctx) -> str:
    """Every anchor of the run by robot episode: its frame and its first mined sample."""
    c = ctx.cand
    final = np.flatnonzero(c["stage"] == ctx.stages[-1])
    every = sorted(set(zip(c["anchor_episode"][final].tolist(),
                           c["anchor_frame"][final].tolist(), strict=True)))
    rows_all = ctx.mined_rows(final)
    best: dict[tuple[int, int], int] = {}
    for i in rows_all[np.lexsort((c["rank"][rows_all], c["anchor_frame"][rows_all],
                                  c["anchor_episode"][rows_all]))]:
        best.setdefault((int(c["anchor_episode"][i]), int(c["anchor_frame"][i])), int(i))
    by_ep: dict[int, list[str]] = {}
    for e, f in every:
        i = best.get((e, f))
        by_ep.setdefault(e, []).append(
            f"{f}→nothing mined" if i is None else
            f"{f}→{escape(str(ctx.pool.column('task')[int(c['episode'][i])]))} "
            f"({int(c['episode'][i])}:{int(c['start_frame'][i])})")
    tasks = ctx.robot.column("task")
    rows = [[str(e), escape(str(tasks[e])), str(len(v)), "; ".join(v)]
            for e, v in sorted(by_ep.items())]
    hubs = ctx.hubs
    hub_html = ""
    if hubs:
        p = ctx.pool
        hub_html = "<h3>Flagged hubs (capped in the mined subset)</h3>" + table(
            ["pool sample", "episode:frame", "task"],
            [[str(s), f"{int(p.sample_episode[s])}:{int(p.sample_frame(np.array([s]))[0])}",
              str(p.column("task")[int(p.sample_episode[s])])] for s in hubs], limit=50)
    idle = ctx.run.info.get("idle") or {}
    note = (f"<p>{idle['idle_anchors']:,} idle anchors were left out and appear nowhere "
            "below.</p>" if idle.get("skipped") and idle.get("idle_anchors") else "")
    return section("index", f"All anchors ({len(every):,}) by robot episode", note + table(
        ["robot episode", "task", "anchors", "anchor frame → task of its first mined sample "
         "(episode:frame)"], rows, raw=True) + hub_html)


def _score_cell(rank_score: tuple[int, float] | None) -> str:
    if rank_score is None:
        return "—"
    rank, score = rank_score
    return f"{rank} / {score:.4g}" if np.isfinite(score) else f"{rank} / no video"


def _anchor_section(ctx: _Ctx, chosen: list[tuple[int, int]], progress=None) -> str:
    intro = (
        "<p>Each anchor beside the top candidate after each stage. Wrist paths are drawn in the "
        "canonical wrist frame of the window's first frame (each hand its own; left hands "
        "mirrored); fingertips in the wrist frame of each frame; speeds from the per-step wrist "
        "deltas (candidates show the anchor in grey). All 31 frames of the window (1 s).</p>"
        "<p>Only candidates kept into the deduplicated Stage II list are stored in the run, so "
        "the <em>recall top</em> is the best recall-ranked of those; its rank is its place in "
        "the full recall list. Scores: " + "; ".join(
            f"{s}: {SCORE_MEANING[s]}" for s in ctx.stages) + ".</p>")
    parts = []
    for k, (e, f) in enumerate(chosen):
        parts.append(_one_anchor(ctx, k, e, f))
        if progress:
            progress(k + 1, len(chosen))
    toc = " · ".join(f'<a href="#anchor-{k}">{e}:{f}</a>' for k, (e, f) in enumerate(chosen))
    return section("anchors", f"Anchors ({len(chosen)} shown)",
                   intro + f"<p>{toc}</p>" + "".join(parts))


# ---------------------------------------------------------------------------------------------
# Composition of the mined subset.


def _final_choices(ctx: _Ctx) -> tuple[np.ndarray, np.ndarray]:
    """(anchor episode, pool sample) of every choice that made the mined subset."""
    c = ctx.cand
    rows = ctx.mined_rows(np.arange(len(c["stage"])))
    sample = ctx.pool.sample_id(c["episode"][rows], c["start_frame"][rows])
    keep = np.isin(sample, ctx.run.samples())  # a budget can cut the union
    return c["anchor_episode"][rows][keep], sample[keep]


def _composition(ctx: _Ctx) -> str:
    a_ep, sample = _final_choices(ctx)
    r_task = ctx.robot.column("task")[a_ep].astype(str)
    h_task = ctx.pool.column("task")[ctx.pool.sample_episode[sample]].astype(str)
    pairs = sorted(set(zip(r_task.tolist(), h_task.tolist(), sample.tolist(), strict=True)))
    rt, ht = sorted(set(r_task)), sorted(set(h_task))
    n = {(r, h): 0 for r in rt for h in ht}
    for r, h, _ in pairs:
        n[(r, h)] += 1
    rows = [[r, h, f"{n[(r, h)]:,}", f"{int(((r_task == r) & (h_task == h)).sum()):,}"]
            for r in rt for h in ht if n[(r, h)]]
    html = "<h3>Human tasks per robot task</h3>" + ctx.image(
        "composition-tasks", bar_figure(ht, {r: [n[(r, h)] for h in ht] for r in rt},
                                        "mined samples per human task", "mined samples"),
        "mined samples per human task and robot task") + table(
        ["robot task", "human task", "mined samples", "anchor choices"], rows)
    mined = ctx.run.mined
    m_task = mined.column("task").to_numpy(zero_copy_only=False).astype(str)
    m_ep = mined.column("episode").to_numpy()
    p_task = ctx.pool.column("task").astype(str)
    tasks = sorted(set(p_task))  # tasks with nothing mined too
    eps = {t: len(set(m_ep[m_task == t].tolist())) for t in tasks}
    html += "<h3>Episodes per human task</h3>" + ctx.image(
        "composition-episodes", bar_figure(tasks, {
            "pool episodes": [int((p_task == t).sum()) for t in tasks],
            "mined episodes": [eps[t] for t in tasks]}, "episodes per human task", "episodes"),
        "pool and mined episodes per human task") + table(
        ["human task", "mined samples", "mined episodes", "pool episodes"],
        [[t, f"{int((m_task == t).sum()):,}", f"{eps[t]:,}", f"{int((p_task == t).sum()):,}"]
         for t in tasks])
    na = mined.column("n_anchors").to_numpy()
    html += "<h3>How many anchors share a sample</h3>" + ctx.image(
        "composition-n-anchors", hist_figure(na, "anchors per mined sample", "n_anchors",
                                             integer=True), "histogram of n_anchors")
    if len(na):
        html += (f"<p>{len(na):,} mined samples; chosen by one anchor: {int((na == 1).sum()):,}"
                 f"; median {float(np.median(na)):g}; most shared: {int(na.max()):,} "
                 "anchors.</p>")
    return section("composition", "Composition of the mined subset", html)


def _scores(ctx: _Ctx) -> str:
    c = ctx.cand
    scores = {s: c["score"][c["stage"] == s].astype(np.float64) for s in ctx.stages}
    fig = ctx.image("scores", score_figure(scores, SCORE_MEANING), "score histograms per stage")
    rows = []
    for s, v in scores.items():
        ok = v[np.isfinite(v)]
        q = np.percentile(ok, [0, 50, 100]) if len(ok) else [np.nan] * 3
        rows.append([s, f"{len(v):,}", f"{len(v) - len(ok):,}",
                     *[f"{x:.4g}" for x in q], SCORE_MEANING[s]])
    return section("scores", "Score distributions per stage", fig + table(
        ["stage", "kept candidates", "no score (NaN)", "min", "median", "max", "meaning"], rows)
        + "<p>Rerank scores are NaN where the anchor or the candidate has no video or a static "
          "clip: those candidates keep their Stage II place.</p>")


def _skipped(ctx: _Ctx) -> str:
    html = ""
    groups = [("pool (errors.parquet)", ctx.pool.errors)]
    if ctx.robot is not None:
        groups.append(("robot store (errors.parquet)", ctx.robot.errors))
    for name, t in groups:
        rows = [[r["path"], r["reason"]] for r in t.to_pylist()]
        html += f"<h3>{escape(name)}: {len(rows):,}</h3>" + (
            table(["path", "reason"], rows, limit=200) if rows else "<p>none</p>")
    for name, d in (("videos flagged by the run (run.json flagged_videos)",
                     ctx.run.info.get("flagged_videos", {})),
                    ("videos this report could not read", ctx.unreadable)):
        rows = [[k, v] for k, v in sorted(d.items())]
        html += f"<h3>{escape(name)}: {len(rows):,}</h3>" + (
            table(["video", "reason"], rows, limit=200) if rows else "<p>none</p>")
    return section("skipped", "Skipped or flagged inputs", html)


# ---------------------------------------------------------------------------------------------
# HTML pieces.

PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>
body {{ font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #222;
       margin: 0 auto; padding: 0 1.2em 3em; max-width: 1320px; }}
h1 {{ margin: .8em 0 .3em; }} h2 {{ border-bottom: 2px solid #ddd; margin-top: 1.6em; }}
h3 {{ margin: 1.3em 0 .4em; }}
table {{ border-collapse: collapse; margin: .4em 0 1em; }}
th, td {{ border: 1px solid #ddd; padding: .25em .55em; text-align: left; vertical-align: top; }}
th {{ background: #f4f4f4; }}
img {{ max-width: 100%; height: auto; display: block; }}
pre {{ background: #f7f7f7; padding: .7em; overflow: auto; max-height: 24em; font-size: 13px; }}
nav a {{ margin-right: 1em; }} .muted {{ color: #888; }}
h4 {{ margin: 1em 0 .2em; }} p.strip {{ margin: .6em 0 .2em; font-weight: 600; }}
{clips_css}
</style></head><body>
<h1>{title}</h1>
<nav><a href="#summary">Summary</a><a href="#anchors">Anchors</a>
<a href="#index">All anchors</a><a href="#clips">Every anchor's clips</a>
<a href="#composition">Composition</a><a href="#scores">Scores</a>
<a href="#skipped">Skipped inputs</a></nav>
{body}
</body></html>
"""


def section(anchor: str, title: str, html: str) -> str:
    return f'<section id="{anchor}"><h2>{escape(title)}</h2>\n{html}</section>'


def kv_table(rows: list[tuple[str, str]]) -> str:
    return "<table>" + "".join(f"<tr><th>{escape(k)}</th><td>{escape(v)}</td></tr>"
                               for k, v in rows) + "</table>"


def table(head: list[str], rows: list[list[str]], raw: bool = False, limit: int = 0) -> str:
    """An HTML table; cells are escaped unless ``raw`` (they are then trusted HTML)."""
    more = len(rows) - limit if limit and len(rows) > limit else 0
    rows = rows[:limit] if more else rows

    def cell(x: str) -> str:
        return x if raw else escape(x)

    out = "<table><tr>" + "".join(f"<th>{escape(h)}</th>" for h in head) + "</tr>"
    out += "".join("<tr>" + "".join(f"<td>{cell(x)}</td>" for x in r) + "</tr>" for r in rows)
    if more:
        out += f'<tr><td colspan="{len(head)}">… and {more:,} more</td></tr>'
    return out + "</table>"
