"""docs/robots.md, followed to the letter for a robot simdex does not ship (Allegro).

The test runs the guide's marked blocks (``<!-- guide:NAME -->`` before a fenced block) in a
fresh directory: the shell lines in order (``mkdir``, ``cp``, then every ``simdex`` command through
the CLI, each of which must exit 0) and the TOML the guide says the file then reads. Only two things
come from outside the guide: the Allegro URDFs (``tests/data/allegro_hand``, the same files as
``../shared/data/robots/allegro_hand``) and the user's dataset, generated in the 16-joint layout
the guide describes.
"""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import numpy as np
from test_embodiments import write_dataset

from simdex.cli import main
from simdex.layout import delta_slice, tips_slice

REPO = Path(__file__).resolve().parents[1]
GUIDE = REPO / "docs" / "robots.md"
ALLEGRO = REPO / "tests" / "data" / "allegro_hand"


def block(name: str) -> str:
    """The fenced block right after ``<!-- guide:NAME -->`` in the guide."""
    m = re.search(rf"<!-- guide:{re.escape(name)} -->\s*```\w*\n(.*?)```", GUIDE.read_text(),
                  re.S)
    assert m, f"docs/robots.md has no block guide:{name}"
    return m.group(1)


def run_shell(text: str, subst: dict[str, str]) -> list[list[str]]:
    """Run the guide's shell lines; returns the simdex commands run."""
    ran = []
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        for k, v in subst.items():
            line = line.replace(k, v)
        argv = shlex.split(line)
        if argv[0] == "mkdir":
            Path(argv[1]).mkdir(parents=True)
        elif argv[0] == "cp":
            for src in argv[1:-1]:
                shutil.copy(src, argv[-1])
        else:
            assert argv[0] == "simdex", f"the guide runs {argv[0]!r}, which this test does not"
            code = main(argv[1:])
            assert code == 0, f"{line}: exit {code}"
            ran.append(argv)
    return ran


def test_allegro_from_the_guide_alone(tmp_path, monkeypatch, capsys):
    from simdex.cascade.run import Run
    from simdex.robot import Embodiment, RobotStore

    monkeypatch.chdir(tmp_path)
    shared = "../shared/data/robots/allegro_hand/"
    # the user's dataset: 16 Allegro joints, made with the guide's TOML (written here first only
    # to know the joints' limits; the guide's own steps write it again below)
    probe = tmp_path / "probe"
    probe.mkdir()
    shutil.copy(ALLEGRO / "allegro_hand_right.urdf", probe)
    (probe / "allegro.toml").write_text(block("allegro.toml"))
    ds = write_dataset(tmp_path / "dataset", Embodiment.load(probe / "allegro.toml"),
                       frames=150, names=[f"joint_{k}.0" for k in range(16)])
    subst = {shared: f"{ALLEGRO}/", "DATASET": str(ds), "data/egodex_sample":
             str(REPO / "data" / "egodex_sample")}

    ran = run_shell(block("allegro.sh"), subst)
    assert ran[0][1:3] == ["robot", "new"] and "TODO" in Path("allegro/allegro.toml").read_text()
    Path("allegro/allegro.toml").write_text(block("allegro.toml"))  # after settling the TODOs
    ran += run_shell(block("allegro-run.sh"), subst)
    assert [r[1] for r in ran[1:]] == ["robot", "robot", "pool", "robot", "mine"]

    out = capsys.readouterr().out
    assert "check passed" in out
    robot = RobotStore.open("out/allegro")
    assert robot.n_episodes == 2 and robot.n_frames == 300
    mask = np.asarray(robot.mask)
    assert not mask[:, delta_slice(0)].any() and not mask[:, tips_slice(0)].any()  # no left hand
    tips = mask[:, tips_slice(1)].reshape(-1, 5, 3)[:, :, 0]
    assert tips.all(axis=0).tolist() == [True, True, True, True, False]  # no little finger
    assert robot.alignment is not None
    run = Run.open("out/allegro_run")
    assert run.info["counts"]["anchors"] > 0 and 0 < run.mined.num_rows
