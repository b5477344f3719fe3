"""A mining run in the Rerun viewer: each anchor's robot window and the human windows mined for it,
in 3D, moving together (``simdex view``; the optional extra ``pip install 'simdex[view]'``).

    >>> from simdex.view import write_recording                             # doctest: +SKIP
    >>> write_recording("out/run", "out/run.rrd")                 # then: rerun out/run.rrd

Entity tree, one branch per anchor (robot episode → anchor → rank)::

    /robot/ep_0003/anchor_00120/robot          the robot window: Points3D per frame
    /robot/ep_0003/anchor_00120/robot/camera   its head-camera frames (EncodedImage), if any
    /robot/ep_0003/anchor_00120/rank_01        the first mined human window (Points3D per
                                               frame; its scores and flags as AnyValues)
    /robot/ep_0003/anchor_00120/rank_01/camera the human's camera frames, if any
    /robot/ep_0003/anchor_00120/scores         every rank's stage scores and flags (TextDocument)

A window's points are both hands' wrists and fingertips (12 points; a hand invalid in a frame is
left out), each hand in its canonical wrist frame at the window's first frame (``R0ᵀ(p − o0)``,
as the cascade compares motion), the left hand placed 0.1 m to the left of the right. Layout
"side" (the default) places rank ``k`` at ``x = 0.35·k`` m beside the robot at 0; "overlay"
puts every window at the origin (the viewer's eye icons switch ranks on and off). One timeline,
``frame``: the robot window's frame from the anchor; a human window matched at time scale ``r``
(the robot played ``r`` times faster, ``MineConfig.time_scales``) has its frame ``j`` at
``round(j·r)``, so the two move together; the robot window is drawn over ``30·r`` frames, its
largest ``r``.

The recording's content is a function of the run (the same entities, components and values on
the ``frame`` timeline); Rerun's own row ids and ``log_time`` differ from one write to the next.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import WINDOW, tips_slice
from simdex.store import LEFT, RIGHT, Store

log = logging.getLogger(__name__)

INSTALL = "simdex view needs the Rerun SDK: pip install 'simdex[view]'"
HAND_OFFSET = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])  # left, right (y left)
SIDE_STEP = 0.35  # metres between ranks, side by side
# colours: wrist, then thumb … little, per hand; robot darker than human
_ROBOT = np.array([[40, 40, 40], [200, 30, 30], [220, 120, 0], [30, 140, 30], [30, 90, 200],
                   [140, 40, 170]], np.uint8)
_HUMAN = np.array([[120, 120, 120], [255, 110, 110], [255, 190, 80], [110, 210, 110],
                   [110, 160, 255], [200, 120, 230]], np.uint8)


def require_rerun():
    """The ``rerun`` module, or :class:`SimdexError`: one line naming the install."""
    try:
        import rerun as rr
    except ImportError:
        raise SimdexError(INSTALL) from None
    return rr


@dataclass(frozen=True)
class ViewConfig:
    """Settings of :func:`write_recording`.

    Attributes
    ----------
    anchors : (robot episode, anchor frame) pairs to draw; None for every anchor of the run
    layout : "side" (ranks beside the robot) or "overlay" (all at the origin)
    video_anchors : anchors that get camera frames (those whose robot episode has video
        first, then in order; decoding and JPEG frames of every window of a large run would
        take minutes and gigabytes); None: all
    image_width : camera frames are resized to this width (JPEG)
    """

    anchors: Sequence[tuple[int, int]] | None = None
    layout: str = "side"
    video_anchors: int | None = 12
    image_width: int = 192

    def __post_init__(self):
        if self.layout not in ("side", "overlay"):
            raise SimdexError(f"layout must be 'side' or 'overlay', not {self.layout!r}")


@dataclass
class ViewResult:
    """What :func:`write_recording` logged."""

    path: Path
    anchors: int
    windows: int        # robot + human windows
    frames: int         # frames on the timeline with points, summed over windows
    with_video: int     # windows that got camera frames
    curation: str | None


def anchor_path(episode: int, frame: int) -> str:
    return f"/robot/ep_{episode:04d}/anchor_{frame:05d}"


def hand_points(store: Store, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrists and fingertips of windows starting at global frames ``starts (k,)``.

    Returns
    -------
    points : float32 (k, 31, 2, 6, 3): per hand the wrist, then thumb … little fingertip, in the
        hand's canonical wrist frame at the window's first frame, hands offset by HAND_OFFSET
    ok : bool (k, 31, 2): the hand is valid in that frame
    """
    frames = np.asarray(starts, np.int64)[:, None] + np.arange(WINDOW)      # (k, 31)
    pose = store.wrist_pose(frames).astype(np.float64)                      # (k, 31, 2, 3, 4)
    action = np.asarray(store.action[frames], np.float64)                   # (k, 31, 42)
    valid = np.asarray(store.valid[frames])
    R, o = pose[..., :3], pose[..., 3]                                      # (k,31,2,3,3) (…,3)
    pts = np.zeros(frames.shape + (2, 6, 3))
    for h in range(2):
        tips = action[..., tips_slice(h)].reshape(frames.shape + (5, 3))   # wrist frame
        world = np.einsum("ktij,ktfj->ktfi", R[:, :, h], tips) + o[:, :, h, None]
        allp = np.concatenate([o[:, :, h, None], world], axis=2)           # (k, 31, 6, 3)
        R0, o0 = R[:, 0, h], o[:, 0, h]                                     # (k, 3, 3), (k, 3)
        pts[:, :, h] = np.einsum("kji,ktfj->ktfi", R0, allp - o0[:, None, None]) + HAND_OFFSET[h]
    ok = np.stack([(valid & LEFT) > 0, (valid & RIGHT) > 0], axis=-1)
    ok &= np.isfinite(pts).all(axis=(-1, -2))
    return pts.astype(np.float32), ok


def _open(run_dir: Path):
    from simdex.cascade.run import Run
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    run = Run.open(run_dir)
    if run.candidates is None:
        raise SimdexError(f"{run_dir}: a random run has no anchors to view (simdex mine runs only)")
    inputs = run.info.get("inputs", {})
    pool = Pool.open(inputs["pool"]["path"])
    robot = RobotStore.open(inputs["robot"]["path"])
    if inputs["robot"].get("aligned_to"):
        robot = robot.aligned()  # as the cascade read it
    return run, pool, robot


def _mined_rows(run, pool) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Candidate columns, and the final-stage rows of the (curated) mined subset."""
    cand = {c: run.candidates.column(c).to_numpy(zero_copy_only=False)
            for c in run.candidates.column_names}
    flags = cand["mined"]
    if run.info.get("curation"):
        from simdex.curation import curated_subset, read_curation

        flags = curated_subset(run, pool, read_curation(run.path)).flags
    return cand, np.flatnonzero(flags)


def _scores(cand: dict[str, np.ndarray], rows: np.ndarray) -> dict[tuple, dict[str, float]]:
    """(anchor ep, anchor frame, ep, start) → {stage: score, stage_rank: rank} over every stage."""
    out: dict[tuple, dict[str, float]] = {}
    for i in rows:
        key = (int(cand["anchor_episode"][i]), int(cand["anchor_frame"][i]),
               int(cand["episode"][i]), int(cand["start_frame"][i]))
        s = str(cand["stage"][i])
        d = out.setdefault(key, {})
        d[f"{s}_score"] = float(cand["score"][i])
        d[f"{s}_rank"] = int(cand["rank"][i])
    return out


def _points_columns(rr, pts: np.ndarray, ok: np.ndarray, colors: np.ndarray, x: float,
                    times: np.ndarray, values: dict | None = None):
    """``send_columns`` arguments of one window: points of the valid hands per frame, and
    ``values`` (scores, flags) repeated on each of those frames: one call per window, where a
    static log of them would double the calls that bound the recording's time."""
    flat = pts + np.array([x, 0.0, 0.0], np.float32)                        # (31, 2, 6, 3)
    keep = np.repeat(ok[:, :, None], 6, axis=2)                             # (31, 2, 6)
    col = np.broadcast_to(colors[None, None], (len(pts), 2, 6, 3))
    lengths = keep.reshape(len(pts), -1).sum(axis=1)
    sel = lengths > 0
    p = flat[keep]
    c = col[keep]
    lengths = lengths[sel]
    cols = [*rr.Points3D.columns(positions=p, colors=c).partition(lengths)]
    if values:
        n = int(sel.sum())
        cols += rr.AnyValues.columns(**{k: np.repeat(np.asarray([v]), n)
                                        for k, v in values.items()})
    return [rr.TimeColumn("frame", sequence=times[sel])], cols


def _frames_of(rr, path: Path | None, start: int, n: int, width: int):
    """JPEG camera frames ``start … start+n−1`` of a video (None if unreadable)."""
    if path is None or not path.exists():
        return None
    import cv2

    from simdex.video import read_clip

    try:
        clip = read_clip(path, start, n, size=width, gray=False)
    except Exception as e:  # a damaged video: the window is drawn without it
        log.warning("%s: camera frames not read (%s)", path, e)
        return None
    out = []
    for f in clip:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 80])
        out.append(buf.tobytes() if ok else b"")
    return out


def _log_video(rr, rec, entity: str, frames: list[bytes], times: np.ndarray) -> None:
    rec.send_columns(entity, indexes=[rr.TimeColumn("frame", sequence=times)],
                     columns=rr.EncodedImage.columns(blob=frames,
                                                     media_type=["image/jpeg"] * len(frames)))


def write_recording(run_dir: str | Path, out: str | Path | None = None,
                    config: ViewConfig | None = None, progress=None, *, spawn_url=None
                    ) -> ViewResult:
    """Write the Rerun recording of a run (``out``: an ``.rrd`` file; None with ``spawn_url``:
    stream to a viewer at that gRPC URL instead).

    Parameters
    ----------
    run_dir : a finished mining run (curated or not; a curated run shows its curated subset)
    out : the ``.rrd`` file to write (replaced when complete)
    config : :class:`ViewConfig`
    progress : called as ``progress(anchors_done, anchors)``

    Raises
    ------
    SimdexError
        Without the Rerun SDK (one line: ``pip install 'simdex[view]'``), for a random run, or
        for anchors that are not the run's.
    """
    rr = require_rerun()
    from simdex.curation import curation_note

    cfg = config or ViewConfig()
    run_dir = Path(run_dir)
    note = curation_note(run_dir)
    run, pool, robot = _open(run_dir)
    cand, mined = _mined_rows(run, pool)
    a_pairs = sorted(set(zip(cand["anchor_episode"].tolist(), cand["anchor_frame"].tolist(),
                             strict=True)))
    if cfg.anchors is not None:
        want = [(int(e), int(f)) for e, f in cfg.anchors]
        missing = sorted(set(want) - set(a_pairs))
        if missing:
            raise SimdexError(f"anchors {missing[:5]} are not anchors of the run {run_dir} "
                              f"({len(a_pairs):,} anchors)")
        a_pairs = sorted(set(want))
    rid = run.info["files"]["candidates.parquet"]["sha256"][:32]
    rec = rr.RecordingStream("simdex", recording_id=f"simdex-{rid}")
    tmp = None
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        rec.save(tmp)
    elif spawn_url is not None:
        rec.connect_grpc(spawn_url)
    else:
        raise SimdexError("write_recording needs out (an .rrd file) or spawn_url")
    res, shown = _log_run(rr, rec, run, pool, robot, cand, mined, a_pairs, cfg, progress)
    if shown is not None:
        rec.send_blueprint(_blueprint(shown))
    rec.flush()
    rec.disconnect()
    if tmp is not None:
        tmp.replace(out)
    return ViewResult(out or Path(str(spawn_url)), len(a_pairs), *res, note)


def _video(store: Store, episode: int) -> tuple[Path | None, int]:
    from simdex.report.page import _video_of

    if not bool(store.column("has_video")[episode]):
        return None, 0
    return _video_of(store, episode)


def _log_run(rr, rec, run, pool, robot, cand, mined, a_pairs, cfg: ViewConfig, progress
             ) -> tuple[int, int, int]:
    final = str(cand["stage"][mined[0]]) if len(mined) else "rerank"
    rows_by_anchor: dict[tuple[int, int], np.ndarray] = {}
    keys = np.stack([cand["anchor_episode"][mined], cand["anchor_frame"][mined]], axis=1)
    order = np.lexsort((cand["rank"][mined], keys[:, 1], keys[:, 0]))
    mined = mined[order]
    keys = keys[order]
    bounds = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    for part in np.split(np.arange(len(mined)), bounds):
        if len(part):
            rows_by_anchor[(int(keys[part[0], 0]), int(keys[part[0], 1]))] = mined[part]
    wanted = set(a_pairs)
    all_rows = np.flatnonzero([(int(e), int(f)) in wanted for e, f in zip(
        cand["anchor_episode"].tolist(), cand["anchor_frame"].tolist(), strict=True)])
    scores = _scores(cand, all_rows)
    hubs = set(_hubs(run, pool, cand))
    idle_pool = _idle(pool)
    stages = run.info.get("config", {}).get("stages", [])
    # camera frames for the first video_anchors anchors, those whose robot episode has
    # video first (on the real G1 data 10 of 100 episodes do)
    has = robot.column("has_video")
    by_video = sorted(range(len(a_pairs)), key=lambda i: (not has[a_pairs[i][0]], i))
    video_set = set(by_video if cfg.video_anchors is None else by_video[:cfg.video_anchors])
    tasks = pool.column("task")
    r_first = robot.column("first_frame")
    p_first = pool.column("first_frame")
    r_frames = robot.column("n_frames")
    windows = frames = videos = 0
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for i, (ae, af) in enumerate(a_pairs):
        rows = rows_by_anchor.get((ae, af), np.zeros(0, np.int64))
        base = anchor_path(ae, af)
        scale = cand["time_scale"][rows].astype(np.float64) if len(rows) else np.ones(0)
        span = int(round(30 * max(scale.max(initial=1.0), 1.0)))
        r_start = int(r_first[ae]) + af
        n_robot = min(span + 1, int(r_frames[ae]) - af)
        r_pts, r_ok = _span_points(robot, r_start, n_robot)
        args = _points_columns(rr, r_pts, r_ok, _ROBOT, 0.0, np.arange(n_robot))
        rec.send_columns(f"{base}/robot", indexes=args[0], columns=args[1])
        windows += 1
        frames += n_robot
        with_video = i in video_set
        if with_video:
            path, off = _video(robot, ae)
            clip = _frames_of(rr, path, off + af, n_robot, cfg.image_width)
            if clip:
                _log_video(rr, rec, f"{base}/robot/camera", clip, np.arange(len(clip)))
                videos += 1
        if len(rows):
            starts = p_first[cand["episode"][rows]] + cand["start_frame"][rows]
            h_pts, h_ok = hand_points(pool, starts)
        lines = [f"## Robot episode {ae}, anchor frame {af}", "",
                 "| rank | pool episode | start | task | " + " | ".join(
                     f"{s} (rank, score)" for s in stages) + " | time scale | flags |",
                 "|" + "---|" * (6 + len(stages))]
        for k, r in enumerate(rows):
            ep, st = int(cand["episode"][r]), int(cand["start_frame"][r])
            rank, ts = int(cand["rank"][r]), float(cand["time_scale"][r])
            x = 0.0 if cfg.layout == "overlay" else SIDE_STEP * (k + 1)
            times = np.round(np.arange(WINDOW) * ts).astype(np.int64)
            ent = f"{base}/rank_{k + 1:02d}"
            sample = int(pool.sample_id(np.array([ep]), np.array([st]))[0])
            sc = scores.get((ae, af, ep, st), {})
            flags = {"hub": sample in hubs, "idle": bool(idle_pool[sample]),
                     "not_verified_by_flow": bool(cand["no_video"][r]) or final != "rerank",
                     "time_scale": ts}
            task = str(tasks[ep])
            values = {"pool_episode": ep, "start_frame": st, "task": task, "final_rank": rank,
                      **sc, **flags}
            args = _points_columns(rr, h_pts[k], h_ok[k], _HUMAN, x, times, values)
            rec.send_columns(ent, indexes=args[0], columns=args[1])
            windows += 1
            frames += WINDOW
            if with_video:
                path, off = _video(pool, ep)
                clip = _frames_of(rr, path, off + st, WINDOW, cfg.image_width)
                if clip:
                    _log_video(rr, rec, f"{ent}/camera", clip, times)
                    videos += 1
            cells = [f"{sc[f'{s}_rank']}, {sc[f'{s}_score']:.4g}" if f"{s}_rank" in sc
                     else "—" for s in stages]
            fl = [n for n in ("hub", "idle", "not_verified_by_flow") if flags[n]]
            lines.append(f"| {k + 1} | {ep} | {st} | {task} | " + " | ".join(cells)
                         + f" | {ts:g} | {', '.join(fl) or '—'} |")
        if not len(rows):
            lines.append("\n(no mined sample: every candidate was rejected or capped)")
        rec.log(f"{base}/scores", rr.TextDocument("\n".join(lines),
                                                  media_type=rr.MediaType.MARKDOWN), static=True)
        if progress is not None:
            progress(i + 1, len(a_pairs))
    shown = next((a_pairs[i] for i in by_video if a_pairs[i] in rows_by_anchor),
                 a_pairs[0] if a_pairs else None)
    return (windows, frames, videos), shown


def _blueprint(anchor: tuple[int, int]):
    """The viewer's first layout: one anchor's 3D view (its robot window and every rank), its
    scores table and camera frames, on the ``frame`` timeline; another anchor is one origin
    away (the 3D view's origin in the selection panel, or the streams tree)."""
    import rerun.blueprint as rrb

    base = anchor_path(*anchor)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name=f"anchor {anchor[0]}:{anchor[1]} (3D)", origin=base),
            rrb.Vertical(rrb.TextDocumentView(name="scores and flags", origin=f"{base}/scores"),
                         rrb.Grid(*[rrb.Spatial2DView(name=f"{who} camera",
                                                      origin=f"{base}/{who}/camera")
                                    for who in ("robot", "rank_01", "rank_02", "rank_03")]),
                         row_shares=[2, 1]),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame", state="expanded"), collapse_panels=False)


def _span_points(store: Store, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hand_points` of one span of ``n`` frames from global frame ``start`` (the robot
    window, ``30·r + 1`` frames at time scale ``r``): ``(n, 2, 6, 3)``, ``(n, 2)``."""
    frames = start + np.arange(n)
    pose = store.wrist_pose(frames).astype(np.float64)
    action = np.asarray(store.action[frames], np.float64)
    valid = np.asarray(store.valid[frames])
    R, o = pose[..., :3], pose[..., 3]
    pts = np.zeros((n, 2, 6, 3))
    for h in range(2):
        tips = action[:, tips_slice(h)].reshape(n, 5, 3)
        world = np.einsum("tij,tfj->tfi", R[:, h], tips) + o[:, h, None]
        allp = np.concatenate([o[:, h, None], world], axis=1)
        pts[:, h] = np.einsum("ji,tfj->tfi", R[0, h], allp - o[0, h]) + HAND_OFFSET[h]
    ok = np.stack([(valid & LEFT) > 0, (valid & RIGHT) > 0], axis=-1)
    ok &= np.isfinite(pts).all(axis=(-1, -2))
    return pts.astype(np.float32), ok


def _hubs(run, pool, cand) -> list[int]:
    """Pool samples that would have served more anchors than the run's hub cap."""
    hubs = run.info.get("hubness") or {}
    cap = hubs.get("cap")
    if not cap:
        return []
    final = run.info.get("config", {}).get("stages", ["rerank"])[-1]
    rows = np.flatnonzero((cand["stage"] == final) & (cand["rank"] <= int(hubs.get("k", 10))))
    s = pool.sample_id(cand["episode"][rows], cand["start_frame"][rows])
    uniq, n = np.unique(s, return_counts=True)
    return uniq[n > cap].tolist()


def _idle(pool: Store) -> np.ndarray:
    """Idle flags ``(n_samples,)`` of the pool's windows at the default thresholds."""
    from simdex.cascade.idle import is_idle

    return is_idle(pool.motion)
