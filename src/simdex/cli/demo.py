"""``simdex demo``: the main job end to end on the bundled real data.

1. Build the human pool from the bundled real EgoDex episodes (``data/egodex_sample``).
2. Import the real Unitree G1 + Inspire teleoperation dataset as robot anchors (``g1_inspire``).
3. Align the G1 hands to the human hands (``simdex robot align``: wrist offset, rotation and
   scale of the Inspire hand in the human wrist frame, and the robot/human speed ratio).
4. Mine the pool for every G1 anchor (recall, ranking, re-ranking with real video on both sides)
   through that alignment and print per anchor the top human samples.
5. Shadow-hand anchors made from two real EgoDex episodes (``simdex synth robot``: IK onto the
   robot), mined against a pool of the other episodes: the same-task episodes should come first.
6. Write the HTML report of the G1 run and print its path.

Every step is a call of the documented Python API; rerunning resumes finished steps.
"""

from __future__ import annotations

from pathlib import Path

from simdex.cli.common import positive_int

REPO = Path(__file__).resolve().parents[3]
SHADOW_SOURCES = ("basic_pick_and_place/2.hdf5", "open_close/2.hdf5")


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the bundled real data")
    p.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    p.add_argument("--data", default=str(REPO / "data"),
                   help="folder with egodex_sample/ and g1_inspire_pick_bottle/")
    p.add_argument("--anchor-stride", type=positive_int, default=10,
                   help="one anchor every this many frames of each robot episode (default 10)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes (default: all cores)")
    p.set_defaults(func=_demo)


def _step(console, text: str) -> None:
    console.rule(f"[bold]{text}")


def _demo(args) -> int:
    import shutil

    from rich.console import Console

    from simdex.cascade.mine import MineConfig, mine
    from simdex.cli.common import progress_bar
    from simdex.cli.mine import print_run
    from simdex.cli.pool import print_summary
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    c = Console()
    out, data = Path(args.out), Path(args.data)
    egodex, g1 = data / "egodex_sample", data / "g1_inspire_pick_bottle"

    _step(c, "1. human pool from the bundled real EgoDex episodes")
    with progress_bar("pool build") as update:
        pool = Pool.build(egodex, out / "pool", workers=args.workers, progress=update)
    print_summary(pool.summary())

    _step(c, "2. real robot anchors: Unitree G1 + Inspire hands (LeRobot v2.1)")
    with progress_bar("robot import") as update:
        robot = RobotStore.import_dataset(g1, "g1_inspire", out / "robot_g1",
                                          workers=args.workers, progress=update)
    c.print(f"{robot}")

    _step(c, "3. the G1 hands measured in the human's frame (simdex robot align)")
    from simdex.cli.robot import print_alignment
    from simdex.robot.align import align

    print_alignment(align(robot, pool, reuse=True).to_dict())

    _step(c, "4. mining the pool for every G1 anchor")
    cfg = MineConfig(anchor_stride=args.anchor_stride)
    with progress_bar("mine (G1 anchors)") as update:
        run = mine(robot, pool, out / "run_g1", cfg, progress=lambda s, d, t: update(d, t))
    print_run(str(out / "run_g1"), run)

    _step(c, "5. Shadow-hand anchors retargeted from real episodes, against the others")
    from simdex.synth.robot import synth_robot

    held = out / "egodex_rest"
    if not (held / ".complete").exists():
        shutil.rmtree(held, ignore_errors=True)
        for h5 in sorted(egodex.rglob("*.hdf5")):
            rel = h5.relative_to(egodex).as_posix()
            if rel not in SHADOW_SOURCES:
                for f in (h5, h5.with_suffix(".mp4")):
                    if f.exists():
                        (held / rel).parent.mkdir(parents=True, exist_ok=True)
                        shutil.copy(f, held / f.relative_to(egodex))
        (held / ".complete").touch()
    rest = Pool.build(held, out / "pool_rest", workers=args.workers)
    dataset = out / "shadow_dataset"
    if not (dataset / "meta" / "info.json").exists():
        synth_robot(dataset, egodex=[str(egodex / s) for s in SHADOW_SOURCES], root=egodex,
                    overwrite=True)
    shadow = RobotStore.import_dataset(dataset, dataset / "embodiment", out / "robot_shadow",
                                       workers=args.workers)
    srun = mine(shadow, rest, out / "run_shadow", MineConfig(anchor_stride=args.anchor_stride))
    _print_task_match(c, dataset, rest, out / "run_shadow")
    del srun

    _step(c, "6. report")
    try:
        from simdex.report.page import write_report
    except ImportError:
        c.print("(report module not available)")
        return 0
    index = write_report(out / "run_g1", out / "report")
    c.print(f"report: [bold]{Path(index).resolve()}[/bold]")
    return 0


def _print_task_match(c, dataset: Path, pool, run_dir: Path) -> None:
    """Per Shadow anchor episode: how many anchors have a top sample of the true source task."""
    import json

    import pyarrow.parquet as pq

    truth = [e["task"] for e in json.loads((dataset / "simdex_synth.json").read_text())
             ["episodes"]]
    cand = pq.read_table(run_dir / "candidates.parquet").to_pylist()
    p_task = pool.column("task")
    final = max((r["stage"] for r in cand), key=["recall", "rank", "rerank"].index)
    for e, task in enumerate(truth):
        top = [r for r in cand if r["anchor_episode"] == e and r["stage"] == final
               and r["rank"] == 1]
        hit = sum(p_task[r["episode"]] == task for r in top)
        c.print(f"Shadow anchors retargeted from a [bold]{task}[/bold] episode: the top human "
                f"sample has the same task for {hit}/{len(top)} anchors")
