"""``simdex bench stage3-scale``: Stage III's cost on real video, projected to the paper's scale.

Measured on the bundled real clips (EgoDex MP4 at 1920x1080, H.264 and MPEG-4 Part 2; the
Unitree G1 head camera, AV1 at 640x480), in this process:

- **decode rate**: frames per second of :func:`simdex.video.read_frames` at the descriptor's
  width (FFmpeg decode through PyAV, grey, ``INTER_AREA`` resize: what Stage III does);
- **flow rate**: frame pairs per second of :func:`simdex.cascade.flow.pair_histograms` (DIS at
  the descriptor's width, camera motion removed, histograms), and of DIS alone;
- **one pass per episode against per-candidate clips**: the descriptors of every window of an
  episode from one decode and flow pass (:class:`simdex.cascade.flow.DescriptorCache`, what
  Stage III does) against decoding and computing each candidate's 31-frame clip on its own
  (:func:`simdex.video.read_clip`, seeking to the keyframe before it). Per-clip time gives the
  break-even number of candidate windows per episode;
- **throughput**: Stage III's units of work (:func:`simdex.cascade.rerank.video_descriptors`)
  over the bundled videos with ``--workers`` processes: the machine's rate, and per worker;
- **fusion**: :func:`simdex.cascade.flow.rerank` and :func:`rerank_order` per anchor.

Then :func:`project` turns the rates into hours at the paper's scale (:data:`PAPER`).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, load_results, run_and_publish, table
from simdex.bench import data as bd


@dataclass(frozen=True)
class PaperScale:
    """The paper's scale (its §3; ``/work/shared/docs/egodex-format.md``)."""

    episodes: int = 164_959          # EgoDex episodes in the pool
    windows: int = 32_034_551        # their window samples (one per frame but the last 30)
    anchors: int = 1_350_000         # robot frame-level samples, every one an anchor
    mined: int = 1_490_000           # the mined subset
    per_anchor: int = 10             # mined per anchor before deduplication
    rerank_k: int = 30

    @property
    def frames(self) -> int:
        """EgoDex frames in the pool (windows plus 30 per episode)."""
        return self.windows + 30 * self.episodes


PAPER = PaperScale()


def register(sub) -> None:
    p = sub.add_parser("stage3-scale", help="Stage III's decode and flow rates on real video, "
                                            "projected to the paper's scale")
    add_result_args(p, "out/bench/stage3_scale")
    p.set_defaults(func=_run)


H264_SOURCE = "open_close/1.mp4"
"""The longest bundled EgoDex clip (171 frames, MPEG-4 Part 2), re-encoded to H.264 for a
1080p H.264 clip longer than one window (the bundled H.264 clips have 20-32 frames)."""
H264_KIND = "EgoDex 1920x1080 h264, 171 frames re-encoded"


def h264_copy(src: Path, dst: Path, bit_rate: int = 4_000_000) -> Path:
    """``src`` re-encoded with libx264 (High profile, ``bit_rate``, x264's default keyframe
    interval: the bundled H.264 clips run at about 4 Mb/s with one keyframe), written once."""
    import shutil
    from fractions import Fraction

    import av

    if dst.is_file():
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src.with_suffix(".hdf5"), dst.with_suffix(".hdf5"))  # its hands, for the track
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}.mp4")
    with av.open(str(src)) as inp, av.open(str(tmp), "w") as out:
        vin = inp.streams.video[0]
        vout = out.add_stream("libx264", rate=30)
        vout.width, vout.height = vin.codec_context.width, vin.codec_context.height
        vout.pix_fmt, vout.bit_rate = "yuv420p", bit_rate
        vout.options = {"profile": "high"}
        for i, frame in enumerate(inp.decode(vin)):
            frame.pts, frame.time_base = i, Fraction(1, 30)
            for pkt in vout.encode(frame):
                out.mux(pkt)
        for pkt in vout.encode():
            out.mux(pkt)
    os.replace(tmp, dst)
    return dst


def _videos(work: Path) -> dict[str, list[Path]]:
    ego = sorted(bd.REAL.rglob("*.mp4"))
    g1 = sorted((bd.REAL.parent / "g1_inspire_pick_bottle" / "videos").rglob("*.mp4"))
    from simdex.video import _Video

    def codec(p: Path) -> str:
        v = _Video(p)
        try:
            return v.codec
        finally:
            v.close()

    out: dict[str, list[Path]] = {}
    for p in ego:
        out.setdefault(f"EgoDex 1920x1080 {codec(p)}", []).append(p)
    out[H264_KIND] = [h264_copy(bd.REAL / H264_SOURCE, work / "h264" / "1.mp4")]
    out["G1 640x480 av1"] = g1
    return out


def decode_rates(videos: dict[str, list[Path]], width: int, repeat: int) -> list[dict]:
    """Frames per second of ``read_frames`` per kind of video."""
    from simdex.video import read_frames

    rows = []
    for kind, paths in videos.items():
        n, t0 = 0, time.perf_counter()
        for _ in range(repeat):
            for p in paths:
                n += len(read_frames(p, width))
        dt = time.perf_counter() - t0
        rows.append({"video": kind, "files": len(paths), "frames": n,
                     "decode + grey + resize, frames/s": n / dt})
    return rows


def flow_rates(videos: dict[str, list[Path]], flows: dict[str, dict], pairs: int) -> list[dict]:
    """Pairs per second of DIS alone and of ``pair_histograms`` per descriptor variant."""
    import cv2

    from simdex.cascade.flow import PRESETS, FlowConfig, hand_track, pair_histograms
    from simdex.video import read_frames

    rows = []
    for kind, paths in videos.items():
        path = max(paths, key=lambda p: p.stat().st_size)
        frames = read_frames(path, FlowConfig().width)
        firsts = np.arange(min(pairs, len(frames) - 2))
        dis = cv2.DISOpticalFlow_create(PRESETS[FlowConfig().preset])
        t0 = time.perf_counter()
        for i in firsts:
            dis.calc(frames[i], frames[i + 2], None)
        row = {"video": kind, "pairs": len(firsts), "frame size": "x".join(
            map(str, frames.shape[1:][::-1])),
               "DIS alone, pairs/s": len(firsts) / (time.perf_counter() - t0)}
        for name, flow in flows.items():
            cfg = FlowConfig(**flow)
            track = hand_track(path)[0] if cfg.hands else None
            t0 = time.perf_counter()
            pair_histograms(frames, firsts, cfg, track)
            row[f"{name}, pairs/s"] = len(firsts) / (time.perf_counter() - t0)
        rows.append(row)
    return rows


def pass_vs_clips(videos: dict[str, list[Path]], work: Path) -> list[dict]:
    """Per kind of video: seconds per window of one pass per episode (every window) and of
    one clip per candidate (the first, middle and last windows of each file)."""
    import shutil

    from simdex.cascade.flow import DescriptorCache, FlowConfig, hand_track, window_descriptors
    from simdex.video import read_clip, video_info

    cfg = FlowConfig()
    rows = []
    for kind, paths in videos.items():
        paths = [p for p in paths if video_info(p).n_frames >= cfg.window]
        cache_dir = work / "pass_cache"
        shutil.rmtree(cache_dir, ignore_errors=True)
        frames = windows = clips = 0
        t_pass = t_clip = 0.0
        for p in paths:
            n = video_info(p).n_frames
            starts = np.arange(n - cfg.window + 1)
            t0 = time.perf_counter()
            pass_desc = DescriptorCache(cache_dir, cfg).descriptors(p, starts)
            t_pass += time.perf_counter() - t0
            frames += n
            windows += len(starts)
            some = np.unique([0, len(starts) // 2, len(starts) - 1])
            t0 = time.perf_counter()
            for s in some:
                track = hand_track(p)[0] if cfg.hands else None
                clip = track[s:s + cfg.window] if track is not None else None
                d = window_descriptors(read_clip(p, int(s), cfg.window, cfg.width), [0], cfg,
                                       clip)
                assert d.tobytes() == pass_desc[s:s + 1].tobytes()  # the same descriptor
            t_clip += time.perf_counter() - t0
            clips += len(some)
        per_episode = t_pass / len(paths)
        per_clip = t_clip / clips
        rows.append({"video": kind, "episodes": len(paths), "frames per episode": frames
                     / len(paths), "one pass: s per episode": per_episode,
                     "one pass: ms per window": 1000 * t_pass / windows,
                     "per-candidate clip: ms per clip": 1000 * per_clip,
                     "break-even candidate windows per episode": per_episode / per_clip})
    return rows


def _warm(_: int) -> int:
    """A worker's imports, before the clock starts."""
    import time

    import simdex.cascade.rerank  # noqa: F401
    import simdex.video  # noqa: F401

    time.sleep(0.5)  # so every worker of the pool takes one
    return os.getpid()


def throughput(videos: dict[str, list[Path]], work: Path, workers: int, repeat: int
               ) -> list[dict]:
    """Stage III's units of work (one video each, one pass, a fresh cache each repeat) on
    ``workers`` warm processes: frames per second of the whole machine."""
    import multiprocessing as mp
    import shutil
    from concurrent.futures import ProcessPoolExecutor

    from simdex.cascade.flow import FlowConfig
    from simdex.cascade.rerank import video_descriptors
    from simdex.video import video_info

    cfg = FlowConfig()
    rows = []
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        list(pool.map(_warm, range(workers)))
        for kind, paths in videos.items():
            cache_dir = work / "throughput_cache"
            shutil.rmtree(cache_dir, ignore_errors=True)
            paths = [p for p in paths if video_info(p).n_frames >= cfg.window]
            jobs = [{"cache": str(cache_dir / str(r)), "flow": asdict(cfg), "path": str(p),
                     "starts": [0]} for r in range(repeat) for p in paths]
            n_frames = repeat * sum(video_info(p).n_frames for p in paths)
            t0 = time.perf_counter()
            res = list(pool.map(video_descriptors, jobs))
            dt = time.perf_counter() - t0
            assert all(r["desc"] is not None and r["decoded"] == 1 for r in res)
            rows.append({"video": kind, "workers": workers, "units": len(jobs),
                         "frames": n_frames, "frames/s, machine": n_frames / dt,
                         "frames/s per worker": n_frames / dt / workers})
    return rows


def fusion_rate(anchors: int, k: int, dim: int) -> float:
    """Seconds per anchor of scoring and fusing ``k`` candidates (``dim``-value descriptors)."""
    from simdex.cascade.flow import rerank, rerank_order

    rng = np.random.default_rng(0)
    a = rng.random((anchors, dim)).astype(np.float32)
    c = rng.random((anchors, k, dim)).astype(np.float32)
    has = np.ones(k, bool)
    stage2 = np.arange(1, k + 1)
    t0 = time.perf_counter()
    for i in range(anchors):
        rerank_order(stage2, rerank(a[i], c[i], has), 0.05)
    return (time.perf_counter() - t0) / anchors


def project(res: dict, scale: PaperScale = PAPER) -> list[dict]:
    """Hours of Stage III at ``scale``, per worker (one process, one core) and on this machine
    (its workers in parallel), from the one-process rates of :func:`pass_vs_clips`.

    Human side, one pass per episode: every frame of every episode touched, at most all of
    them (the bound used). Per-candidate clips: one clip per distinct candidate window, at
    least the mined subset's, at most ``anchors · rerank_k`` (no sharing) or the pool's
    windows; the estimate applies the mined subset's sharing (``mined`` distinct of
    ``anchors · per_anchor`` top-10 rows) to the top-``rerank_k`` rows. Robot side: one pass
    over every robot frame (every frame an anchor). Plus the fusion per anchor.
    """
    clip = {r["video"]: r for r in res["pass_vs_clips"]}
    workers = res["throughput"][0]["workers"]
    h = clip[H264_KIND]
    pass_s_frame = h["one pass: s per episode"] / h["frames per episode"]
    clip_s = h["per-candidate clip: ms per clip"] / 1000
    g = next(r for k, r in clip.items() if "av1" in k)
    robot_s_frame = g["one pass: s per episode"] / g["frames per episode"]
    shared = scale.mined / (scale.anchors * scale.per_anchor)
    est = round(shared * scale.anchors * scale.rerank_k)
    most = min(scale.anchors * scale.rerank_k, scale.windows)
    rows = [("robot clips: one pass over every anchor frame (AV1 640x480)", scale.anchors,
             scale.anchors * robot_s_frame),
            ("fusion (score + rank fusion), per anchor", scale.anchors,
             scale.anchors * res["fusion_s_per_anchor"]),
            ("human clips, per candidate: the mined subset's windows (lower bound)",
             scale.mined, scale.mined * clip_s),
            (f"human clips, per candidate: estimate ({shared:.0%} of the rows distinct, as in "
             "the mined subset)", est, est * clip_s),
            (f"human clips, per candidate: anchors x rerank_k {scale.rerank_k} (upper bound)",
             most, most * clip_s),
            ("human clips, one pass per episode: every frame of every episode (upper bound)",
             scale.frames, scale.frames * pass_s_frame)]
    out = [{"part": a, "count": n, "hours per worker": sec / 3600,
            "hours, this machine": sec / 3600 / workers} for a, n, sec in rows]
    total = sum(sec for a, _, sec in rows if not a.startswith("human clips, per"))
    out.append({"part": "Stage III total (one pass per episode, upper bound)", "count": "",
                "hours per worker": total / 3600, "hours, this machine": total / 3600 / workers})
    return out


def run_benchmark(work: Path, quick: bool, workers: int) -> dict:
    from simdex.bench.stage3 import DEFAULT, DESCRIPTORS

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    from simdex.cascade.flow import FlowConfig

    t0 = time.perf_counter()
    videos = _videos(work)
    flows = {k: DESCRIPTORS[k] for k in ("median", "homography", DEFAULT)}
    res = {
        "decode": decode_rates(videos, FlowConfig().width, 1 if quick else 3),
        "flow": flow_rates(videos, flows, 60 if quick else 300),
        "pass_vs_clips": pass_vs_clips(videos, work),
        "throughput": throughput(videos, work, workers, 1 if quick else 3),
        "fusion_s_per_anchor": fusion_rate(500 if quick else 5000, PAPER.rerank_k,
                                           FlowConfig().dim),
        "paper": asdict(PAPER), "load_avg": os.getloadavg()[0],
    }
    res["projection"] = project(res)
    res["total_s"] = time.perf_counter() - t0
    return res


def scale_markdown(res: dict, figures: bool = True) -> str:
    p = res["paper"]
    out = ["## Stage III at scale: real video, projected to the paper's scale "
           "(`simdex bench stage3-scale`)", "",
           f"Real clips bundled in `data/`; the default descriptor (160 px wide, DIS fast, step "
           f"2, flow weighted around the hands where the camera is known: EgoDex). Load "
           f"average at the end: {res['load_avg']:.1f} (other jobs shared the 2 cores; rates "
           f"are lower bounds). Whole benchmark {res['total_s']:.0f} s.", "",
           "**Decoding** (PyAV/FFmpeg with its own threads, grey, resized to 160 px):", "",
           table(res["decode"]), "",
           "**Flow** (one process; DIS at the descriptor's frame size, then camera motion "
           "removed and the histograms, per variant):", "", table(res["flow"]), "",
           "**One pass per episode against one clip per candidate** (same descriptors, byte "
           "for byte, checked): seconds for all windows of an episode in one decode + flow "
           "pass, against one 31-frame clip decoded on its own (seek to the keyframe before "
           "it) per candidate window:", "", table(res["pass_vs_clips"]), "",
           "**Throughput**: Stage III's units of work (one video each, fresh cache) on the "
           "local engine:", "", table(res["throughput"]), "",
           f"**Fusion**: {1e6 * res['fusion_s_per_anchor']:.0f} µs per anchor "
           f"(score and fuse {p['rerank_k']} candidates).", "",
           f"**Projection to the paper's scale** ({p['episodes']:,} EgoDex episodes, "
           f"{p['windows']:,} windows, {p['anchors']:,} anchors, {p['mined']:,} mined, "
           f"rerank_k {p['rerank_k']}), from the one-process rates above (the re-encoded "
           "H.264 1080p clip: the release's codec; a worker is one process on one core; this "
           f"machine runs {res['throughput'][0]['workers']}):",
           "", table(project(res)), ""]
    clip = {r["video"]: r for r in res["pass_vs_clips"]}
    h264 = H264_KIND
    be = clip[h264]["break-even candidate windows per episode"]
    one = next(r for r in project(res) if "one pass per episode" in r["part"])
    per = [r for r in project(res) if "per candidate" in r["part"]]
    out += ["**Reading.**", "",
            f"- One pass per episode costs as much as {be:.1f} per-candidate clips of an "
            f"episode of this length ({clip[h264]['frames per episode']:.0f} frames; EgoDex "
            f"averages {p['windows'] / p['episodes'] + 30:.0f}). At the paper's scale, every "
            f"episode in one pass takes {one['hours, this machine']:,.0f} h on this machine; "
            "one clip per distinct candidate takes "
            + ", ".join(f"{r['hours, this machine']:,.0f} h" for r in per)
            + " (lower bound, estimate, upper bound). One pass is the cheaper unless fewer "
            f"than {one['hours, this machine'] / per[0]['hours, this machine'] * p['mined']:,.0f}"
            " distinct candidate windows need a descriptor, and its descriptors serve every "
            "later run with any anchors: it is how Stage III computes descriptors "
            "(`DescriptorCache`, full pass).",
            _bound(res, h264)]
    return "\n".join(out)


def _bound(res: dict, kind: str) -> str:
    """Which of decoding and flow bounds the human side, from the measured rates."""
    dec = next(r for r in res["decode"] if r["video"] == kind)
    dec = dec["decode + grey + resize, frames/s"]
    from simdex.bench.stage3 import DEFAULT

    flow = next(r for r in res["flow"] if r["video"] == kind)[f"{DEFAULT}, pairs/s"]
    share = (1 / dec) / (1 / dec + 1 / flow)  # a pass has about one pair per frame
    return (f"- On {kind} a frame costs {1000 / dec:.1f} ms to decode and a pair "
            f"{1000 / flow:.1f} ms of flow and histograms: decoding is {share:.0%} of a pass.")


def _run(args) -> int:
    return run_and_publish(args, "stage3-scale",
                           lambda: run_benchmark(Path(args.work), args.quick, args.workers),
                           scale_markdown, load=load_results)
