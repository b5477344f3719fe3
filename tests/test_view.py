"""``simdex view``: a real run's Rerun recording, read back with Rerun's own dataframe API."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr  # the [view] extra: installed by make venv

from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.run import Run
from simdex.cli import main
from simdex.view import HAND_OFFSET, SIDE_STEP, ViewConfig, anchor_path, write_recording


@pytest.fixture(scope="module")
def run_dir(g1_store, real_pool, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view_run") / "run"
    mine(g1_store, real_pool, out, MineConfig(stages=("recall", "rank"), anchor_stride=300,
                                              batch=256, time_scales=(1.0, 1.5)))
    return out


def _chosen(run: Run, n: int = 3) -> list[tuple[int, int]]:
    """Anchors with mined samples, at least one matched at time scale 1.5 if any is."""
    c = run.candidates.to_pydict()
    rows = [i for i, m in enumerate(c["mined"]) if m]
    pairs = sorted({(c["anchor_episode"][i], c["anchor_frame"][i]) for i in rows})
    slow = sorted({(c["anchor_episode"][i], c["anchor_frame"][i]) for i in rows
                   if c["time_scale"][i] > 1})
    return sorted(set(slow[:1] + pairs[:n - min(len(slow), 1)]))


def _mined_rows(run: Run, anchor: tuple[int, int]) -> list[dict]:
    c = run.candidates.to_pylist()
    rows = [r for r in c if r["mined"] and (r["anchor_episode"], r["anchor_frame"]) == anchor]
    return sorted(rows, key=lambda r: r["rank"])


def _positions(recording, entity: str) -> tuple[np.ndarray, list]:
    """The frames on which ``entity`` has points, and the points of each."""
    t = recording.view(index="frame", contents=entity).select().read_all()
    col = t.column(f"{entity}:Points3D:positions")
    keep = pa.compute.is_valid(col).to_numpy(zero_copy_only=False)
    frames = t.column("frame").to_numpy()[keep]
    pts = [np.asarray(v, dtype=np.float64) for v in col.filter(pa.array(keep)).to_pylist()]
    return frames, pts


@pytest.fixture(scope="module")
def recording(run_dir, tmp_path_factory):
    run = Run.open(run_dir)
    anchors = _chosen(run)
    path = tmp_path_factory.mktemp("view") / "run.rrd"
    res = write_recording(run_dir, path, ViewConfig(anchors=anchors, video_anchors=None))
    return run, anchors, res, rr.dataframe.load_recording(str(path))


def test_entity_tree_is_robot_episode_anchor_rank(recording):
    run, anchors, res, rec = recording
    ents = {c.entity_path for c in rec.schema().component_columns()}
    want = set()
    for a in anchors:
        base = anchor_path(*a)
        want |= {f"{base}/robot", f"{base}/scores"}
        want |= {f"{base}/rank_{k + 1:02d}" for k in range(len(_mined_rows(run, a)))}
    assert want <= ents
    tree = {e for e in ents if e.startswith("/robot/")}
    extra = {e for e in tree - want if not e.endswith("/camera")}
    assert not extra, sorted(extra)[:5]
    assert res.anchors == len(anchors)
    assert res.windows == len(anchors) + sum(len(_mined_rows(run, a)) for a in anchors)


def test_frames_and_points_match_the_run(recording, g1_store, real_pool):
    run, anchors, res, rec = recording
    first_r, first_p = g1_store.column("first_frame"), real_pool.column("first_frame")
    logged = 0
    for a in anchors:
        base = anchor_path(*a)
        rows = _mined_rows(run, a)
        span = int(round(30 * max([r["time_scale"] for r in rows] + [1.0])))
        n = min(span + 1, int(g1_store.column("n_frames")[a[0]]) - a[1])
        valid = np.asarray(g1_store.valid[first_r[a[0]] + a[1] + np.arange(n)])
        frames, pts = _positions(rec, f"{base}/robot")
        assert np.array_equal(frames, np.flatnonzero(valid > 0))
        logged += len(frames)
        for k, r in enumerate(rows):
            start = first_p[r["episode"]] + r["start_frame"]
            valid = np.asarray(real_pool.valid[start + np.arange(31)])
            frames, pts = _positions(rec, f"{base}/rank_{k + 1:02d}")
            want = np.round(np.flatnonzero(valid > 0) * r["time_scale"]).astype(np.int64)
            assert np.array_equal(frames, want), (a, k)
            logged += len(frames)
            if valid[0] & 2:  # the right wrist at frame 0 sits at its hand's offset
                right0 = pts[0][(6 if valid[0] & 1 else 0)]
                want0 = HAND_OFFSET[1] + [SIDE_STEP * (k + 1), 0, 0]
                assert np.allclose(right0, want0, atol=1e-5)
    assert logged > 0


def test_scores_and_flags_per_rank(recording):
    run, anchors, _, rec = recording
    a = anchors[0]
    rows = _mined_rows(run, a)
    ent = f"{anchor_path(*a)}/rank_01"
    t = rec.view(index="frame", contents=ent).select().read_all()
    got = {name.split(":")[-1]: t.column(name).to_pylist()[0]
           for name in t.column_names if name.startswith(ent + ":") and "Points3D" not in name}
    first = rows[0]
    assert got["pool_episode"][0] == first["episode"]
    assert got["start_frame"][0] == first["start_frame"]
    assert got["final_rank"][0] == first["rank"]
    assert got["time_scale"][0] == pytest.approx(first["time_scale"])
    assert got["not_verified_by_flow"][0] is True  # no Stage III in this run
    assert {"hub", "idle", "rank_score", "recall_score"} <= set(got)


def test_the_recording_is_deterministic(run_dir, recording, tmp_path):
    run, anchors, _, rec = recording
    path = tmp_path / "again.rrd"
    write_recording(run_dir, path, ViewConfig(anchors=anchors, video_anchors=None))
    again = rr.dataframe.load_recording(str(path))

    def content(r):
        t = r.view(index="frame", contents="/robot/**").select().read_all()
        return t.select(sorted(t.column_names))

    assert content(again).equals(content(rec))


def test_cli_view_and_a_curated_run(run_dir, tmp_path, capsys):
    run = Run.open(run_dir)
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst)
    ep = int(run.mined.column("episode")[0].as_py())
    assert main(["curate", str(dst), "--reject", str(ep)]) == 0
    a = _chosen(run, 1)[0]
    save = tmp_path / "v.rrd"
    assert main(["view", str(dst), "--anchors", f"{a[0]}:{a[1]}", "--save", str(save),
                 "--video-anchors", "0"]) == 0
    out = capsys.readouterr()
    assert "curated:" in out.err and str(save) in out.out
    rec = rr.dataframe.load_recording(str(save))
    t = rec.view(index="frame", contents="/robot/**").select().read_all()
    eps = [c for c in t.column_names if c.endswith(":pool_episode")]
    assert eps and all(ep not in [v for v in t.column(c).to_pylist() if v is not None][0]
                       for c in eps)
    assert main(["view", str(dst), "--anchors", "9999:0", "--save", str(save)]) == 2
    assert "are not anchors of the run" in capsys.readouterr().err


def test_without_the_extra_one_line_names_the_install(run_dir, tmp_path):
    code = ("import sys; sys.modules['rerun'] = None\n"
            "from simdex.cli import main\n"
            f"sys.exit(main(['view', {str(run_dir)!r}, '--save', {str(tmp_path / 'x.rrd')!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'simdex[view]'" in lines[0]


def test_report_links_the_recording_and_shows_every_anchor(run_dir, tmp_path):
    from simdex.report.page import write_report

    run = Run.open(run_dir)
    index = write_report(run_dir, tmp_path / "report", anchors=1, recording=True)
    html = index.read_text()
    assert (tmp_path / "report" / "run.rrd").stat().st_size > 0
    assert 'href="run.rrd"' in html
    rec = rr.dataframe.load_recording(str(tmp_path / "report" / "run.rrd"))
    ents = {c.entity_path for c in rec.schema().component_columns()}
    c = run.candidates.to_pydict()
    anchors = sorted(set(zip(c["anchor_episode"], c["anchor_frame"], strict=True)))
    assert {f"{anchor_path(*a)}/robot" for a in anchors} <= ents
    # every anchor in the clips section, with each of its mined samples, in rank order
    section = html[html.index('<section id="clips">'):]
    section = section[:section.index("</section>")]
    rows = section.split('<div class="clips">')[1:]
    assert len(rows) == len(anchors)
    for a, row in zip(anchors, rows, strict=True):
        assert f"robot {a[0]}:{a[1]}" in row
        want = [f"#{r['rank']} {r['episode']}:{r['start_frame']}" for r in _mined_rows(run, a)]
        got = [cap.split("<br>")[0] for cap in row.split("<figcaption>")[2:]]
        assert got == want
    for img in set(re.findall(r'src="(fig-clip-[^"]+)"', section)):
        assert (tmp_path / "report" / img).stat().st_size > 0
