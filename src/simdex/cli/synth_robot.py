"""``simdex synth robot``: teleoperation-like robot demonstrations retargeted from human motion.

``cli/synth.py`` owns the ``synth`` verb and calls :func:`register` with its sub-parsers.
"""

from __future__ import annotations

import contextlib
import json

from simdex.cli.common import nonneg_int, positive_int, progress_bar


def register(synth_subparsers) -> None:
    """Add ``robot`` to the ``simdex synth`` actions."""
    p = synth_subparsers.add_parser(
        "robot", help="a LeRobot v3.0 dataset of robot demonstrations retargeted from human "
                      "EgoDex episodes (real files and/or synthetic skills)",
        description="Retarget human hand motion onto a robot as teleoperation does and write "
                    "joint states, joint actions and the task string as a LeRobot v3.0 "
                    "dataset; the embodiment used is written inside it (embodiment/). Any "
                    "'mujoco' embodiment (MJCF or URDF, bodies or sites): floating hands "
                    "(six mount_* joints) copy the wrist pose and solve the fingers by damped "
                    "least squares IK; arms (ALOHA, G1) solve the whole chain, the human wrist "
                    "mapped into the arm's workspace (offset and scale about the arm's root, "
                    "simdex.synth.robot_chain).")
    p.add_argument("--from-egodex", nargs="+", default=[], metavar="EPISODE.hdf5",
                   help="real EgoDex episodes to retarget")
    p.add_argument("--root", default=None,
                   help="source root of the --from-egodex files (for relative names)")
    p.add_argument("--skills", nargs="+", default=[], metavar="NAME",
                   help="synthetic skills (see simdex.synth.skills.SKILLS)")
    p.add_argument("--episodes", type=positive_int, default=1,
                   help="synthetic episodes per skill (default 1)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the synthetic episodes")
    p.add_argument("--embodiment", default="shadow_bimanual",
                   help="built-in embodiment name (shadow_bimanual, g1_inspire, aloha, ...) "
                        "or TOML file (default shadow_bimanual)")
    p.add_argument("--out", required=True, metavar="DATASET", help="dataset folder to write")
    p.add_argument("--min-frames", type=positive_int, default=31,
                   help="skip human episodes shorter than this (default 31, one window)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--video", action="store_true",
                   help="render each episode's clip (the robot skeleton from a head camera)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_run, interrupt="rerun")


def _run(args) -> int:
    from dataclasses import asdict

    from simdex.errors import SimdexError
    from simdex.synth.robot import synth_robot

    if not args.from_egodex and not args.skills:
        raise SimdexError("synth robot: give --from-egodex EPISODE.hdf5 ... and/or --skills NAME")
    if args.episodes < 1:
        raise SimdexError(f"synth robot: --episodes must be at least 1, not {args.episodes}")
    bar = contextlib.nullcontext(None) if args.json else progress_bar("synth robot (episodes)")
    with bar as update:
        rep = synth_robot(args.out, egodex=args.from_egodex, root=args.root, skills=args.skills,
                          episodes=args.episodes, seed=args.seed, embodiment=args.embodiment,
                          overwrite=args.overwrite, min_frames=args.min_frames,
                          video=args.video,
                          progress=update)
    if args.json:
        print(json.dumps(asdict(rep), indent=2))
        return 0
    r = rep.residual_mm
    print(f"wrote {rep.out}: {rep.n_episodes} episodes, {rep.n_frames} frames "
          f"(LeRobot v3.0; embodiment in {rep.out}/embodiment/)")
    if r:
        print(f"fingertip IK residual (human scale): median {r['median']:.1f} mm, "
              f"p95 {r['p95']:.1f} mm, max {r['max']:.1f} mm; hand scale {rep.scale:.3f}; "
              f"IK {rep.ik_frames_per_s:.0f} frames/s")
    for src, reason in rep.errors:
        print(f"skipped {src}: {reason}")
    return 0
