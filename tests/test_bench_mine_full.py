"""``bench mine --full`` and ``--peers``: a killed full run resumes to the same bytes, a run
without room stops before any work, and FAISS searches simdex's own lists."""

import filecmp
import json
import os
import signal
import subprocess
import time
from argparse import Namespace

import numpy as np
import pytest

from simdex.bench.mine_full import (
    FullJob,
    check_room,
    child_command,
    estimate,
    full_section,
    run_full_job,
)
from simdex.errors import SimdexError


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    from simdex.store import Store
    from simdex.synth import SynthConfig, synth_pool

    root = tmp_path_factory.mktemp("full")
    pool = synth_pool(root / "pool", 3000, SynthConfig(seed=0), workers=1, shard_samples=1500)
    anchors = synth_pool(root / "anchors", 300, SynthConfig(seed=1), workers=1)
    return Store.open(pool.path), Store.open(anchors.path), root


def _job(stores, out, tmp_path):
    pool, robot, root = stores
    return FullJob(robot=str(robot.path), pool=str(pool.path), out=str(out),
                   index_dir=str(root / "indexes"), batch=16, recall_k=200, nprobe=4,
                   usage=str(tmp_path / f"{out.name}-usage.json"), exact_max=0, nlist=8)


def _vm_flags(path) -> set[str]:
    """The ``VmFlags`` of this process's mappings of ``path`` (``/proc/self/smaps``)."""
    flags, inside = set(), False
    for line in open("/proc/self/smaps"):
        if "-" in line.split(" ", 1)[0]:  # a mapping's header line
            inside = line.rstrip().endswith(str(os.path.realpath(path)))
        elif inside and line.startswith("VmFlags:"):
            flags |= set(line.split()[1:])
    return flags


def test_a_killed_full_run_resumes_and_ends_with_the_same_bytes(stores, tmp_path,
                                                                 monkeypatch):
    from simdex.cascade import pages
    from simdex.cascade.mine import mine

    pool, robot, _ = stores
    ref = _job(stores, tmp_path / "whole", tmp_path)  # uninterrupted, in this process
    mine(robot, pool, ref.out, ref.config(), index_dir=ref.index_dir)
    # mining advised the pool arrays its gathers read as random-access (no read-around)
    for rel in ("frames/action.npy", "frames/wrist.npy", "samples/start.npy"):
        assert "rr" in _vm_flags(pool.path / rel), rel

    job = _job(stores, tmp_path / "killed", tmp_path)
    work = tmp_path / "killed" / "_work"
    proc = subprocess.Popen(child_command(job))
    deadline = time.time() + 300
    while time.time() < deadline and len(list(work.glob("batch-*.parquet"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(work.glob("batch-*.parquet")))
    assert done >= 2 and not (tmp_path / "killed" / "mined.parquet").exists()
    resumed = run_full_job(job)  # a fresh process again
    assert resumed["batches_before"] == done  # the finished batches were kept, not redone
    for f in ("candidates.parquet", "mined.parquet"):
        assert filecmp.cmp(tmp_path / "whole" / f, tmp_path / "killed" / f, shallow=False)
    assert resumed["run"]["counts"]["anchors"] > 50 and resumed["wall_s"] > 0
    assert set(resumed["run"]["page_faults"]) >= {"recall", "rank"}
    assert resumed["self"]["minor_faults"] > 0
    from simdex.bench.mine import BUILD_RECORD, PAPER_SAMPLES

    args = Namespace(memory_limit=None, stride=1, batch=16, samples=PAPER_SAMPLES,
                     work=str(tmp_path))
    body = full_section(resumed, pool, robot, args, 0.0, 1, 1, 10)
    assert "| stage recall: wall, peak resident set" in body
    assert f"| finished batches found at the start (a resumed run) | {done} |" in body
    assert "≤ 60 min" in body and "≤ 8 GiB" in body and "≤ 3 h" not in body
    # all of EgoDex's size: the pool's recorded build counts with the mining, inside 16 GiB
    big = Namespace(**{**vars(args), "samples": 90_000_000})
    body = full_section(resumed, pool, robot, big, 600.0, 1, 1, 10)
    assert "≤ 60 min" not in body and "≤ 16 GiB" in body
    assert "| ≤ 3 h |" in body and "resumed or reused unrecorded: not measured" in body
    (tmp_path / BUILD_RECORD).write_text(json.dumps({
        "samples": 90_000_000, "build_s": 600.0, "resumed": False,
        "workers": 2, "date": "x"}))
    body = full_section(resumed, pool, robot, big, 600.0, 1, 1, 10)
    assert f"| {(600 + resumed['wall_s']) / 3600:.2f} h | ≤ 3 h | resumed |" in body

    # Stage II's pool pages unmapped after every batch: the same bytes again
    assert pages.release(pool) >= pool.action.nbytes
    monkeypatch.setenv("SIMDEX_RELEASE_POOL_PAGES", "1")
    rel = _job(stores, tmp_path / "released", tmp_path)
    mine(robot, pool, rel.out, rel.config(), index_dir=rel.index_dir)
    for f in ("candidates.parquet", "mined.parquet"):
        assert filecmp.cmp(tmp_path / "whole" / f, tmp_path / "released" / f, shallow=False)


def test_a_full_run_without_room_stops_in_one_line_before_any_work(tmp_path, capsys):
    from simdex.cli import main

    disk, mem = estimate(tmp_path, 10**13, 1_350_000, 20, 8.0)
    assert disk > 10**15 and mem == 8 * 2**30
    with pytest.raises(SimdexError, match=r"GiB of disk and .* GiB of memory; .* GiB free "
                                          r"there and .* GiB of memory available"):
        check_room(tmp_path / "not" / "yet", 10**18, 0)
    with pytest.raises(SimdexError, match="GiB of memory available"):
        check_room(tmp_path, 0, 10**18)
    check_room(tmp_path, 1, 1)  # room enough: no error
    for extra in (["--samples", str(10**13)], ["--samples", "1000", "--memory-limit", "1e9"]):
        work = tmp_path / "w"
        assert main(["bench", "mine", "--full", "--work", str(work), "--no-write", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "GiB of disk" in err[0] and "GiB of memory" in err[0]
        assert not work.exists()  # nothing built


def test_faiss_peers_search_the_same_lists(stores):
    from simdex.bench.mine import _exact_topk
    from simdex.bench.mine_peers import faiss_copies, stage1_peers
    from simdex.cascade.recall import Recall, RecallConfig, pose_descriptors, query_hands

    pool, _, _ = stores
    rec = Recall(RecallConfig(exact_max=0, nlist=8, recall_k=50, use_language=False)).build(pool)
    ix = rec.indexes["both"]
    copies = faiss_copies(ix)
    sizes = [copies["IndexIVFFlat"].invlists.list_size(i) for i in range(ix.nlist)]
    assert sizes == np.diff(ix.offsets).tolist()  # each vector in simdex's list
    q = pose_descriptors(pool, rec.indexed[::37])
    q = q[query_hands(q) == 3][:40]
    exact = _exact_topk(pool, rec.indexed, q, 50, codes="float16")
    rows = {r["method"]: r for r in stage1_peers(ix, q, 50, 8, exact, reps=1)}  # every list
    simdex = [r for m, r in rows.items() if m.startswith("simdex")]
    assert len(simdex) == 2 and all(r["recall vs exact"] == 1.0 for r in simdex)
    faiss_rows = [r for m, r in rows.items() if m.startswith("FAISS")]
    assert len(faiss_rows) == 2 and all(r["recall vs exact"] >= 0.98 for r in faiss_rows)
    assert rows["the two simdex scans return the same ids"]["ms/anchor"] == "yes"
    assert all(r["ms/anchor"] > 0 for r in simdex + faiss_rows)


def test_full_quality_is_exact_when_every_list_is_probed(stores, tmp_path):
    from dataclasses import replace

    from simdex.bench.mine_full import full_quality

    every = replace(_job(stores, tmp_path / "q", tmp_path), nprobe=8)  # all 8 lists
    q = full_quality(every, n_recall=20, n_overlap=5)
    assert q["recall"] == 1.0 and q["overlap"] == 1.0 and q["recall_anchors"] == 20
    few = full_quality(replace(every, nprobe=1), n_recall=20, n_overlap=5)
    assert few["recall"] < 1.0  # one list of 8 misses true neighbours: the check can fail


def test_a_streamed_finish_writes_the_rows_the_whole_finish_writes(stores, tmp_path,
                                                                   monkeypatch):
    import json

    import pyarrow.parquet as pq

    from simdex.cascade import mine as m
    from simdex.cascade.run import Run

    pool, robot, _ = stores
    whole, streamed = _job(stores, tmp_path / "whole", tmp_path), _job(
        stores, tmp_path / "streamed", tmp_path)
    ref = m.mine(robot, pool, whole.out, whole.config(), index_dir=whole.index_dir)
    monkeypatch.setattr(m, "STREAM_FINISH_ROWS", 0)  # every run streams its finish
    got = m.mine(robot, pool, streamed.out, streamed.config(), index_dir=streamed.index_dir)
    a, b = tmp_path / "whole", tmp_path / "streamed"
    assert pq.read_table(a / "candidates.parquet").equals(pq.read_table(b / "candidates.parquet"))
    assert pq.ParquetFile(b / "candidates.parquet").metadata.num_row_groups > 1  # batch by batch
    assert filecmp.cmp(a / "mined.parquet", b / "mined.parquet", shallow=False)
    for key in ("counts", "hubness", "subset", "flagged_videos", "flow_cache"):
        assert json.dumps(ref[key], sort_keys=True) == json.dumps(got[key], sort_keys=True), key
    assert Run.open(b).info["counts"]["candidate_rows"] == ref["counts"]["candidate_rows"]
