"""Fault family 4: CLI misuse. Every bad number, name or path is refused before any work, in
one line (no traceback) with exit code 2, and nothing is written."""

from __future__ import annotations

import pytest
from _faults import EGODEX, cli, one_line_error


@pytest.fixture(scope="module")
def paths(real_pool, g1_store):
    return {"POOL": str(real_pool.path), "ROBOT": str(g1_store.path)}


MINE = ["mine", "--robot", "ROBOT", "--pool", "POOL", "--out", "OUT"]
CASES = {
    "budget_negative": (MINE + ["--budget", "-1"], "--budget: -1 is not a positive integer"),
    "budget_zero": (MINE + ["--budget", "0"], "--budget: 0 is not a positive integer"),
    "rrf_k_negative": (MINE + ["--rrf-k", "-60"], "--rrf-k: -60 is not a number >= 0"),
    "rrf_k_nan": (MINE + ["--rrf-k", "nan"], "--rrf-k: nan is not a number >= 0"),
    "rrf_k_inf": (MINE + ["--rrf-k", "inf"], "--rrf-k: inf is not a number >= 0"),
    "recall_k_zero": (MINE + ["--recall-k", "0"], "--recall-k: 0 is not a positive integer"),
    "per_anchor_zero": (MINE + ["--per-anchor", "0"], "--per-anchor: 0"),
    "anchor_stride_negative": (MINE + ["--anchor-stride", "-5"], "--anchor-stride: -5"),
    "nprobe_zero": (MINE + ["--nprobe", "0"], "--nprobe: 0"),
    "batch_zero": (MINE + ["--batch", "0"], "--batch: 0"),
    "rerank_k_text": (MINE + ["--rerank-k", "abc"], "--rerank-k: 'abc' is not a positive"),
    "shards_zero": (MINE + ["--shards", "0"], "--shards: 0"),
    "stages_out_of_order": (MINE + ["--stages", "rank,recall"], "stages must be a prefix"),
    "stages_unknown": (MINE + ["--stages", "bogus"], "stages must be a prefix"),
    "no_pose_no_language": (MINE + ["--no-pose", "--no-language"],
                            "recall needs pose or language"),
    "mine_pool_is_robot": (["mine", "--robot", "ROBOT", "--pool", "ROBOT", "--out", "OUT"],
                           "a robot store, expected a pool store"),
    "mine_robot_is_pool": (["mine", "--robot", "POOL", "--pool", "POOL", "--out", "OUT"],
                           "a pool store, expected a robot store"),
    "mine_missing_pool": (["mine", "--robot", "ROBOT", "--pool", "NOPE", "--out", "OUT"],
                          "no such store directory"),
    "workers_zero": (["pool", "build", str(EGODEX), "--out", "OUT", "--workers", "0"],
                     "--workers: 0 is not a positive integer"),
    "pool_build_missing_root": (["pool", "build", "NOPE", "--out", "OUT"], "no such directory"),
    "pool_info_missing": (["pool", "info", "NOPE"], "no such store directory"),
    "pool_info_on_robot": (["pool", "info", "ROBOT"], "a robot store, expected a pool store"),
    "robot_info_on_pool": (["robot", "info", "POOL"], "a pool store, expected a robot store"),
    "random_count_negative": (["sample-random", "--pool", "POOL", "--count", "-1", "--out",
                               "OUT"], "--count: -1 is not an integer >= 0"),
    "random_count_too_big": (["sample-random", "--pool", "POOL", "--count", "999999999",
                              "--out", "OUT"], "cannot draw 999999999"),
    "report_not_a_run": (["report", "POOL", "--out", "OUT"], "not a finished simdex run"),
    "verify_missing": (["verify", "NOPE"], "no such store directory"),
    "synth_pool_zero": (["synth", "pool", "--samples", "0", "--out", "OUT"],
                        "--samples: 0 is not a positive integer"),
    "train_steps_zero": (["train", "--robot", "ROBOT", "--human", "OUT", "--out", "OUT",
                          "--steps", "0"], "--steps: 0"),
    "train_lr_negative": (["train", "--robot", "ROBOT", "--human", "OUT", "--out", "OUT",
                           "--lr", "-1"], "--lr: -1 is not a positive number"),
    "unknown_verb": (["frobnicate"], "invalid choice: 'frobnicate'"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_misuse_is_one_line_exit_2_and_writes_nothing(paths, tmp_path, capsys, case):
    argv, fragment = CASES[case]
    subst = {**paths, "OUT": str(tmp_path / "out"), "NOPE": str(tmp_path / "nope")}
    code, _, err = cli(capsys, *[subst.get(a, a) for a in argv])
    assert code == 2, err
    assert fragment in one_line_error(err), err
    assert not (tmp_path / "out").exists()
