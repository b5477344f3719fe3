"""The report's section of every anchor: its robot clip beside the human clips chosen for it.

One ``<details>`` block per robot episode (collapsed, so a 3,000-anchor run stays one page), one
row per anchor: the robot window's middle frame, then each mined human window's middle frame in
rank order, captioned with its rank, ``episode:frame``, task and flags. A window's thumbnail is
written once (``fig-clip-*.png``) however many anchors chose it; videos are decoded once each,
at thumbnail size. A window without video shows its source instead.
"""

from __future__ import annotations

import logging
from html import escape

import numpy as np

from simdex.errors import InputError
from simdex.layout import WINDOW

log = logging.getLogger(__name__)

THUMB_WIDTH = 128


class _Thumbs:
    """Middle frames of windows, one decode per video, one PNG per window."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.videos: dict[str, np.ndarray | None] = {}
        self.done: dict[tuple[str, int, int], str | None] = {}

    def img(self, who: str, store, episode: int, frame: int) -> str | None:
        key = (who, episode, frame)
        if key in self.done:
            return self.done[key]
        from simdex.report.page import _video_of

        path, offset = _video_of(store, episode)
        tag = None
        if path is not None:
            frames = self._frames(path)
            i = offset + frame + WINDOW // 2
            if frames is not None and i < len(frames):
                import cv2

                ok, buf = cv2.imencode(".png", cv2.cvtColor(frames[i], cv2.COLOR_RGB2BGR))
                if ok:
                    tag = self.ctx.image(f"clip-{who}-{episode}-{frame}", buf.tobytes(),
                                         f"{who} {episode}:{frame}, frame {i} of {path.name}")
        self.done[key] = tag
        return tag

    def _frames(self, path) -> np.ndarray | None:
        key = str(path)
        if key not in self.videos:
            from simdex.video import read_frames

            try:
                self.videos[key] = read_frames(path, size=THUMB_WIDTH, gray=False)
            except InputError as e:
                log.warning("report: no thumbnails from %s: %s", path, e.reason)
                self.ctx.unreadable[key] = e.reason
                self.videos[key] = None
        return self.videos[key]


def _cell(img: str | None, caption: str) -> str:
    body = img or '<span class="muted">no video</span>'
    return f'<figure class="clip">{body}<figcaption>{caption}</figcaption></figure>'


def every_anchor_section(ctx, recording: str | None = None) -> str:
    """Every anchor of the run, its robot clip beside the chosen human clips (the curated
    subset when the run is curated), collapsed per robot episode."""
    from simdex.report.page import section

    c = ctx.cand
    final = np.flatnonzero(c["stage"] == ctx.stages[-1])
    anchors = sorted(set(zip(c["anchor_episode"][final].tolist(),
                             c["anchor_frame"][final].tolist(), strict=True)))
    chosen = ctx.mined_rows(final)
    chosen = chosen[np.lexsort((c["rank"][chosen], c["anchor_frame"][chosen],
                                c["anchor_episode"][chosen]))]
    by_anchor: dict[tuple[int, int], list[int]] = {}
    for i in chosen:
        by_anchor.setdefault((int(c["anchor_episode"][i]), int(c["anchor_frame"][i])),
                             []).append(int(i))
    thumbs = _Thumbs(ctx)
    hubs = set(ctx.hubs)
    tasks_r, tasks_p = ctx.robot.column("task"), ctx.pool.column("task")
    by_ep: dict[int, list[str]] = {}
    for e, f in anchors:
        cells = [_cell(thumbs.img("robot", ctx.robot, e, f), f"robot {e}:{f}")]
        for i in by_anchor.get((e, f), []):
            ep, fr = int(c["episode"][i]), int(c["start_frame"][i])
            flags = []
            if int(ctx.pool.sample_id(np.array([ep]), np.array([fr]))[0]) in hubs:
                flags.append("hub")
            if ctx.stages[-1] == "rerank" and c["no_video"][i]:
                flags.append("not verified by flow")
            if float(c["time_scale"][i]) != 1:
                flags.append(f"×{float(c['time_scale'][i]):g}")
            cap = (f"#{int(c['rank'][i])} {ep}:{fr}<br>{escape(str(tasks_p[ep]))}"
                   + (f"<br><em>{escape(', '.join(flags))}</em>" if flags else ""))
            cells.append(_cell(thumbs.img("human", ctx.pool, ep, fr), cap))
        if (e, f) not in by_anchor:
            cells.append('<span class="muted">nothing mined</span>')
        by_ep.setdefault(e, []).append(f'<div class="clips">{"".join(cells)}</div>')
    cur = ctx.run.info.get("curation")
    parts = []
    if recording:
        parts.append(f'<p>Every anchor in 3D, moving: <a href="{escape(recording)}">'
                     f'{escape(recording)}</a> (Rerun recording; open it with '
                     f'<code>rerun {escape(recording)}</code>).</p>')
    if cur:
        parts.append(f"<p>Curated: {cur['rejected_samples']:,} of {cur['uncurated_mined']:,} "
                     f"mined samples rejected ({cur['rejections']:,} rejections); "
                     f"{cur['rejected_places']:,} anchor places lost, "
                     f"{cur['refilled_places']:,} taken by the anchors' next candidates. "
                     "Shown: the curated subset.</p>")
    parts.append("<p>The middle frame (+15) of each window: the robot's first, then the mined "
                 "human windows in rank order (#rank episode:frame, task, flags; ×r: matched "
                 "with the robot played r times faster). One block per robot episode.</p>")
    for e in sorted(by_ep):
        n = len(by_ep[e])
        parts.append(f"<details><summary>robot episode {e} — {escape(str(tasks_r[e]))} — "
                     f"{n} anchor{'s' if n != 1 else ''}</summary>" + "".join(by_ep[e])
                     + "</details>")
    return section("clips", f"Every anchor's chosen clips ({len(anchors):,} anchors)",
                   "".join(parts))


CSS = """details { margin: .2em 0; } summary { cursor: pointer; font-weight: 600; }
.clips { display: flex; flex-wrap: wrap; gap: .4em; margin: .3em 0 .6em; }
figure.clip { margin: 0; width: 132px; font-size: 11px; }
figure.clip img { width: 128px; }"""
