"""Curation of a real run (real G1 anchors, the real EgoDex pool): rejections, refills, readers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.run import Run
from simdex.cli import main
from simdex.curation import (
    Curation,
    Rejection,
    curate,
    curated_subset,
    curation_note,
    read_curation,
)
from simdex.errors import SimdexError, StoreError
from simdex.io import sha256_file
from simdex.pool import Pool


@pytest.fixture(scope="module")
def mined_run(g1_store, real_pool, tmp_path_factory) -> Path:
    """A two-stage run without the pool-share cap and with a loose hub cap: the 13-episode pool
    gives each anchor at most 13 candidates (one per episode; 9 here), so a refill needs room."""
    out = tmp_path_factory.mktemp("curation_run") / "run"
    mine(g1_store, real_pool, out, MineConfig(stages=("recall", "rank"), anchor_stride=150,
                                              batch=256, per_anchor=5, max_pool_share=None,
                                              max_anchor_share=0.5))
    return out


@pytest.fixture
def run_copy(mined_run, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(mined_run, dst)
    return dst


def _final(run_dir: Path) -> dict[str, np.ndarray]:
    c = pq.read_table(run_dir / "candidates.parquet").to_pydict()
    c = {k: np.asarray(v) for k, v in c.items()}
    keep = c["stage"] == "rank"
    return {k: v[keep] for k, v in c.items()}


def _most_mined_episode(run_dir: Path) -> int:
    eps = Run.open(run_dir).mined.column("episode").to_numpy()
    vals, counts = np.unique(eps, return_counts=True)
    return int(vals[np.argmax(counts)])


def test_no_rejections_give_back_the_mined_subset_byte_for_byte(mined_run):
    run = Run.open(mined_run)
    pool = Pool.open(run.pool_path)
    got = curated_subset(run, pool, Curation())
    assert np.array_equal(got.flags, run.candidates.column("mined").to_numpy())
    assert got.mined.equals(run.mined)


def test_rejecting_an_episode_refills_each_anchor_from_its_next_candidates(run_copy):
    before_cand = sha256_file(run_copy / "candidates.parquet")
    before_mined = (run_copy / "mined.parquet").read_bytes()
    before_info = json.loads((run_copy / "run.json").read_text())
    ep = _most_mined_episode(run_copy)
    summary = curate(run_copy, [Rejection(episode=ep, reason="hands leave the frame")])

    assert sha256_file(run_copy / "candidates.parquet") == before_cand
    run = Run.open(run_copy, verify=True)  # run.json lists curation.json and the new table
    assert run.info["files"]["curation.json"]["sha256"] == sha256_file(run_copy / "curation.json")
    assert ep not in set(run.mined.column("episode").to_pylist())
    assert summary["rejected_samples"] > 0 and summary["refilled_places"] > 0
    assert summary["rejected_places"] == summary["refilled_places"]  # no anchor ran short
    assert summary["uncurated_mined_sha256"] == before_info["files"]["mined.parquet"]["sha256"]
    assert main(["verify", str(run_copy)]) == 0

    # every anchor takes its candidates in rank order, skipping the rejected episode and the
    # samples already serving `cap` anchors, until it has per_anchor: the hub cap's rule
    f = _final(run_copy)
    per, cap = before_info["config"]["per_anchor"], before_info["hubness"]["cap"]
    stage = pq.read_table(run_copy / "candidates.parquet").column("stage").to_numpy(
        zero_copy_only=False)
    flags = curated_subset(run, Pool.open(run.pool_path), read_curation(run_copy)).flags
    flags = flags[stage == "rank"]
    pair = f["episode"].astype(np.int64) * 100_000 + f["start_frame"]
    served = {k: int(flags[pair == k].sum()) for k in np.unique(pair)}
    anchors = f["anchor_episode"].astype(np.int64) * 100_000 + f["anchor_frame"]
    mined = set(zip(run.mined.column("episode").to_pylist(),
                    run.mined.column("start_frame").to_pylist(), strict=True))
    for a in np.unique(anchors):
        rows = np.flatnonzero(anchors == a)
        rows = rows[np.argsort(f["rank"][rows])]
        assert not flags[rows][f["episode"][rows] == ep].any()
        took = 0
        for r in rows[f["episode"][rows] != ep]:
            if took < per and served[pair[r]] < cap:
                assert flags[r], (a, r)
            took += bool(flags[r])
        assert took == min(per, flags[rows].sum())
        for r in rows[flags[rows]]:
            assert (int(f["episode"][r]), int(f["start_frame"][r])) in mined
    was = set(f["episode"][f["mined"]].tolist())
    assert ep in was

    # clearing the rejections gives back the mined subset and run.json, byte for byte
    curate(run_copy, clear=True)
    assert (run_copy / "mined.parquet").read_bytes() == before_mined
    assert json.loads((run_copy / "run.json").read_text()) == before_info
    assert not (run_copy / "curation.json").exists()
    assert curation_note(run_copy) is None


def test_unreject_and_window_and_task_rejections(run_copy):
    m = Run.open(run_copy).mined
    ep, fr = int(m.column("episode")[0].as_py()), int(m.column("start_frame")[0].as_py())
    task = str(m.column("task")[-1].as_py())
    curate(run_copy, [Rejection(episode=ep, frame=fr)])
    pairs = set(zip(Run.open(run_copy).mined.column("episode").to_pylist(),
                    Run.open(run_copy).mined.column("start_frame").to_pylist(), strict=True))
    assert (ep, fr) not in pairs
    curate(run_copy, [Rejection(task=task)])
    assert task not in set(Run.open(run_copy).mined.column("task").to_pylist())
    assert len(read_curation(run_copy).rejections) == 2
    curate(run_copy, unreject=[Rejection(episode=ep, frame=fr)])
    assert read_curation(run_copy).rejections == (Rejection(task=task),)


def test_cli_curate_list_file_and_errors(run_copy, tmp_path, capsys):
    ep = _most_mined_episode(run_copy)
    n_eps = len(np.unique(_final(run_copy)["episode"]))
    assert main(["curate", str(run_copy), "--reject", "9999"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "episode 9999 is not in the run" in err and f"{n_eps} pool episodes" in err
    assert not (run_copy / "curation.json").exists()

    rejects = tmp_path / "bad.txt"
    rejects.write_text(f"# reviewed by hand\n{ep}  wrist jumps\n")
    assert main(["curate", str(run_copy), "--reject-file", str(rejects)]) == 0
    out = capsys.readouterr()
    assert "curated:" in out.out and "mined samples rejected" in out.out
    assert main(["curate", str(run_copy), "--list"]) == 0
    listed = capsys.readouterr().out
    assert f"episode {ep}:" in listed and "wrist jumps" in listed

    rejects.write_text("7:x\n")
    assert main(["curate", str(run_copy), "--reject-file", str(rejects)]) == 2
    assert f"{rejects}:1:" in capsys.readouterr().err


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(rejections={"episode": 3}), "'rejections'"),
    (lambda d: d["rejections"][0].update(episode="three"), "rejections[0].episode"),
    (lambda d: d["rejections"][0].update(colour="red"), "rejections[0].colour"),
    (lambda d: d.update(format="other"), "'format'"),
])
def test_a_hand_edited_curation_json_is_one_line_naming_the_field(run_copy, capsys, edit,
                                                                  field):
    curate(run_copy, [Rejection(episode=_most_mined_episode(run_copy))])
    path = run_copy / "curation.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="curation.json") as e:
        read_curation(run_copy)
    assert field in str(e.value)
    for argv in (["curate", str(run_copy), "--list"], ["curate", str(run_copy)],
                 ["report", str(run_copy), "--out", str(run_copy.parent / "rep")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err and field in err, err


def test_rejections_are_checked_against_the_run(run_copy):
    with pytest.raises(SimdexError, match="task 'no such task' is not in the run"):
        curate(run_copy, [Rejection(task="no such task")])
    ep = _most_mined_episode(run_copy)
    with pytest.raises(SimdexError, match=f"episode {ep} frame 99999 is not a candidate"):
        curate(run_copy, [Rejection(episode=ep, frame=99999)])
    with pytest.raises(SimdexError, match="EPISODE or EPISODE:FRAME"):
        Rejection.parse("seven")


def test_export_and_training_data_read_the_curated_subset(run_copy, g1_store, tmp_path,
                                                          capsys):
    from simdex.train.data import load_mined

    ep = _most_mined_episode(run_copy)
    assert main(["curate", str(run_copy), "--reject", str(ep), "--reason", "test"]) == 0
    capsys.readouterr()
    run = Run.open(run_copy)
    _, samples = load_mined(run_copy)
    assert np.array_equal(samples, np.sort(run.samples()))
    out = tmp_path / "export"
    assert main(["export", "lerobot", "--robot", str(g1_store.path), "--human", str(run_copy),
                 "--out", str(out), "--no-video", "--robot-episodes", "0", "--json"]) == 0
    res = capsys.readouterr()
    assert "curated:" in res.err and "mined samples rejected" in res.err
    data = json.loads(res.out)
    assert data["human_windows"] == run.mined.num_rows
    meta = json.loads((out / "meta" / "simdex.json").read_text())
    assert meta["inputs"]["run"]["mined_sha256"] == sha256_file(run_copy / "mined.parquet")
    t = pq.read_table(out / "data", columns=["source", "source_episode", "source_frame",
                                            "sample_start"]).to_pydict()
    starts = {(e, f) for s, e, f, st in zip(t["source"], t["source_episode"], t["source_frame"],
                                             t["sample_start"], strict=True) if s == 1 and st}
    mined = set(zip(run.mined.column("episode").to_pylist(),
                    run.mined.column("start_frame").to_pylist(), strict=True))
    assert starts == mined and all(e != ep for e, _ in starts)
