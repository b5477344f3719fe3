"""``simdex export lerobot``: robot episodes + mined human windows as one LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse

from simdex.cli.common import add_json, emit, playback_arg, progress_bar


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from e
    return w, h


def _episodes(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: expected episode ids like 0,3,7") from e


def register(sub) -> None:
    p = sub.add_parser("export", help="export for other trainers (LeRobot v3.0)")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    le = fmt.add_parser(
        "lerobot", help="robot episodes + mined human windows as one LeRobot v3.0 dataset",
        description="Write one LeRobot v3.0 dataset: every robot episode and the mined human "
        "windows (overlapping windows of a pool episode merged), with the 88-D action, "
        "mask.action, observation.state, task, source (0 robot, 1 human) and one video key. "
        "Conventions: the dataset's meta/simdex.json and README.md.")
    le.add_argument("--robot", required=True, help="robot store directory")
    le.add_argument("--human", required=True, help="mined (or random) run directory")
    le.add_argument("--pool", default=None, help="pool of --human (default: the run's run.json)")
    le.add_argument("--out", required=True, help="dataset directory to create")
    le.add_argument("--robot-episodes", type=_episodes, default=None,
                    help="comma-separated robot store episode ids (default: all)")
    le.add_argument("--no-video", action="store_true", help="write no video key")
    le.add_argument("--video-size", type=_size, default=(640, 480),
                    help="exported frame size WIDTHxHEIGHT, letterboxed (default 640x480)")
    le.add_argument("--video-key", default="observation.images.head",
                    help="name of the video feature (default observation.images.head)")
    le.add_argument("--human-playback", type=playback_arg, default="auto", metavar="auto|RATE",
                    help="play human episodes RATE times slower, to the robot's pace (rows "
                    "between frames interpolated); auto (the default, as simdex train): the "
                    "robot store's fitted speed ratio (simdex robot align), 1 where it has none")
    le.add_argument("--overwrite", action="store_true",
                    help="replace an existing --out (the new dataset is built beside it and "
                         "moved in only when complete)")
    add_json(le, "the export's counts and info.json")
    le.set_defaults(func=_lerobot, interrupt="atomic")


def _lerobot(args) -> int:
    from simdex.cli.curate import announce
    from simdex.export import ExportConfig, export_lerobot

    announce(args.human)
    cfg = ExportConfig(video=not args.no_video, video_size=args.video_size,
                       video_key=args.video_key, robot_episodes=args.robot_episodes,
                       overwrite=args.overwrite, human_playback=args.human_playback)
    with progress_bar("export (episodes encoded)") as update:
        r = export_lerobot(args.robot, args.human, args.out, pool=args.pool, config=cfg,
                           progress=update)
    video = f", {r.n_with_video} with video" if r.n_with_video else ", no video"
    data = {"root": str(r.root), "robot_episodes": r.n_robot_episodes,
            "human_episodes": r.n_human_episodes, "human_windows": r.n_human_windows,
            "frames": r.n_frames, "with_video": r.n_with_video, "info": r.info}
    emit(args, data, lambda: print(
        f"{r.root}: {r.n_robot_episodes} robot + {r.n_human_episodes} human episodes "
        f"({r.n_human_windows} mined windows), {r.n_frames} frames{video}"))
    return 0
