"""``simdex view``: a mining run in the Rerun viewer (the optional extra ``simdex[view]``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from simdex.cli.common import add_json, emit, nonneg_int, progress_bar


def _anchor(text: str) -> tuple[int, int]:
    try:
        e, f = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected ROBOT_EPISODE:ANCHOR_FRAME, e.g. 3:120") from None
    return e, f


def register(sub) -> None:
    p = sub.add_parser(
        "view", help="a run in the Rerun viewer: robot and mined human windows in 3D",
        description="Write a Rerun recording of a mining run: per anchor (robot episode → "
        "anchor → rank) the robot window and each mined human window, wrists and fingertips "
        "in 3D on one timeline, camera frames, every stage's scores and the flags (hub, idle, "
        "not verified by flow, time scale). Needs pip install 'simdex[view]'.")
    p.add_argument("run", help="run directory (simdex mine; a curated run shows its curation)")
    p.add_argument("--anchors", nargs="+", type=_anchor, default=None,
                   metavar="EPISODE:FRAME", help="only these anchors (default: every anchor)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--save", default=None, metavar="FILE.rrd",
                     help="the recording to write (default RUN.rrd beside the run directory)")
    out.add_argument("--serve", action="store_true",
                     help="write the recording, then serve it in Rerun's web viewer "
                          "(rerun --web-viewer) until interrupted")
    p.add_argument("--layout", choices=["side", "overlay"], default="side",
                   help="human windows beside the robot's (default) or all at the origin")
    p.add_argument("--video-anchors", type=nonneg_int, default=12, metavar="N",
                   help="anchors that get camera frames, those with robot video first "
                        "(default 12; 0 for none)")
    add_json(p, "what was logged")
    p.set_defaults(func=_view, interrupt="rerun")


def _view(args) -> int:
    from simdex.cli.curate import announce
    from simdex.view import ViewConfig, require_rerun, write_recording

    require_rerun()  # before any work: one line naming the install
    announce(args.run)
    run = Path(args.run)
    save = Path(args.save) if args.save else run.parent / f"{run.resolve().name}.rrd"
    cfg = ViewConfig(anchors=args.anchors, layout=args.layout, video_anchors=args.video_anchors)
    with progress_bar("view (anchors logged)") as update:
        r = write_recording(run, save, cfg, progress=update)
    data = {"recording": str(r.path), "anchors": r.anchors, "windows": r.windows,
            "frames": r.frames, "with_video": r.with_video}
    emit(args, data, lambda: print(
        f"{r.path}: {r.anchors:,} anchors, {r.windows:,} windows ({r.with_video} with camera "
        f"frames); open it with: rerun {r.path}"))
    if args.serve:
        _serve(r.path)
    return 0


def _serve(path) -> None:
    import shutil
    import subprocess
    import sys

    from simdex.errors import SimdexError

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        raise SimdexError("rerun (the viewer of the Rerun SDK) is not on PATH: pip install "
                          "'simdex[view]'")
    print(f"serving {path} in Rerun's web viewer (Ctrl-C to stop)", file=sys.stderr)
    subprocess.run([exe, "--web-viewer", str(path)], check=False)
