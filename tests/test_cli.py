"""The command line as a user meets it: help for every option, -v/-q anywhere, --version,
--json results on stdout with progress on stderr, one-line errors, honest interrupt messages,
and the README's Python snippet running as written."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import EGODEX, REPO

from simdex import __version__
from simdex.cli import INTERRUPTED, _subparsers, build_parser


def simdex(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simdex", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd)


def test_every_option_has_help_text():
    parser = build_parser()
    missing = [(p.prog, a.option_strings or a.dest) for p in [parser, *_subparsers(parser)]
               for a in p._actions
               if not isinstance(a, (argparse._HelpAction, argparse._VersionAction,
                                     argparse._SubParsersAction)) and not a.help]
    assert not missing, missing


def test_version_and_verbosity_anywhere(real_pool):
    r = simdex("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"simdex {__version__}"
    # -v and -q after the verb as well as before it
    quiet = simdex("pool", "info", real_pool.path, "-q")
    assert quiet.returncode == 0 and quiet.stdout == ""
    loud = simdex("pool", "info", "/no/such/pool", "-v")
    assert loud.returncode == 2 and "Traceback" in loud.stderr
    assert simdex("-q", "pool", "info", real_pool.path).stdout == ""
    plain = simdex("pool", "info", "/no/such/pool")
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    assert len(plain.stderr.strip().splitlines()) == 1


def test_json_results_on_stdout_progress_on_stderr(tmp_path, g1_store, real_pool):
    root = tmp_path / "ep"
    (root / "basic_pick_and_place").mkdir(parents=True)
    for f in ("0.hdf5", "1.hdf5"):
        (root / "basic_pick_and_place" / f).write_bytes(
            (EGODEX / "basic_pick_and_place" / f).read_bytes())
    r = simdex("pool", "build", root, "--out", tmp_path / "pool", "--workers", "1", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 2 and "pool build" in r.stderr  # the bar went to stderr
    r = simdex("mine", "--robot", g1_store.path, "--pool", real_pool.path, "--out",
               tmp_path / "run", "--stages", "recall,rank", "--anchor-stride", "120", "--json")
    assert r.returncode == 0, r.stderr
    run = json.loads(r.stdout)
    assert run["format"] == "simdex-run" and run["counts"]["anchors"] > 0
    r = simdex("sample-random", "--pool", real_pool.path, "--count", 5, "--out",
               tmp_path / "rnd", "--json")
    assert json.loads(r.stdout)["counts"]["mined"] == 5
    r = simdex("report", tmp_path / "run", "--out", tmp_path / "rep", "--json", "--anchors", 1)
    assert r.returncode == 0, r.stderr
    assert Path(json.loads(r.stdout)["index"]).is_file()
    r = simdex("verify", real_pool.path, tmp_path / "nope", "--json")
    res = json.loads(r.stdout)
    assert r.returncode == 2 and [x["ok"] for x in res] == [True, False]


def test_corrupt_run_file_is_one_line(tmp_path, g1_store, real_pool):
    run = tmp_path / "run"
    r = simdex("sample-random", "--pool", real_pool.path, "--count", 5, "--out", run)
    assert r.returncode == 0, r.stderr
    (run / "run.json").write_text("{not json")
    for args in (("export", "lerobot", "--robot", g1_store.path, "--human", run, "--out",
                  tmp_path / "ds", "--no-video"),
                 ("train", "--robot", g1_store.path, "--human", run, "--out", tmp_path / "m",
                  "--steps", 1),
                 ("report", run, "--out", tmp_path / "rep")):
        r = simdex(*args)
        assert r.returncode == 2, (args, r.stderr)
        errors = [x for x in r.stderr.splitlines() if x.startswith("simdex")]
        assert errors == [errors[0]] and "run.json" in errors[0] and "internal" not in errors[0]


def test_interrupt_messages_say_what_is_left():
    parser = build_parser()
    export = parser.parse_args(["export", "lerobot", "--robot", "r", "--human", "h", "--out",
                                "o"])
    mine = parser.parse_args(["mine", "--robot", "r", "--pool", "p", "--out", "o"])
    assert export.interrupt == "atomic" and "resume" not in INTERRUPTED["atomic"]
    assert getattr(mine, "interrupt", "resume") == "resume"
    assert "resume" in INTERRUPTED["resume"]


def test_readme_snippet_runs_as_written(tmp_path):
    text = (REPO / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert '__name__ == "__main__"' in code
    (tmp_path / "snippet.py").write_text(code)
    (tmp_path / "data").symlink_to(REPO / "data", target_is_directory=True)
    r = subprocess.run([sys.executable, "snippet.py"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert re.search(r"^\d+ mined samples$", r.stdout.strip(), re.M)


@pytest.mark.parametrize("verb", [["pool", "build"], ["robot", "import"], ["mine"],
                                  ["sample-random"], ["export", "lerobot"], ["train"],
                                  ["report"], ["synth", "pool"], ["robot", "align"]])
def test_writing_verbs_take_json(verb):
    r = simdex(*verb, "--help")
    assert r.returncode == 0 and "--json" in r.stdout
