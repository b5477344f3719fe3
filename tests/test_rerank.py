"""Stage III on real video: EgoDex MP4 (1080p, H.264 and MPEG-4 Part 2) and the G1 camera (AV1)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from simdex.cascade.flow import (
    DescriptorCache,
    FlowConfig,
    clip_descriptor,
    is_static,
    rerank,
    rerank_order,
    window_descriptors,
)
from simdex.errors import InputError, SimdexError
from simdex.video import read_clip, read_frames, video_info

ROOT = Path(__file__).resolve().parents[1]
EGODEX = ROOT / "data" / "egodex_sample"
PICK = EGODEX / "basic_pick_and_place" / "0.mp4"  # 126 frames, MPEG-4 Part 2 ("mp4v")
LID = EGODEX / "add_remove_lid" / "0.mp4"  # 94 frames, MPEG-4 Part 2
VERTICAL = EGODEX / "vertical_pick_place" / "49.mp4"  # 32 frames, H.264 ("avc1")
G1 = ROOT / "data" / "g1_inspire_pick_bottle"
G1_VIDEO = G1 / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4"


@pytest.fixture(scope="module")
def pick() -> np.ndarray:
    return read_frames(PICK, 160)


@pytest.fixture(scope="module")
def g1() -> np.ndarray:
    return read_frames(G1_VIDEO, 160)


def test_egodex_mp4_decodes_at_the_hdf5_frame_count(pick):
    assert video_info(PICK) == (126, 30.0, 1920, 1080)
    assert pick.shape == (126, 90, 160) and pick.dtype == np.uint8
    h264 = read_frames(VERTICAL, 160)
    assert h264.shape == (32, 90, 160) and h264.std() > 10
    descs = window_descriptors(h264, [0, 1])
    assert np.linalg.norm(descs, axis=1) == pytest.approx([1.0, 1.0], abs=1e-5)


def test_g1_av1_decodes_with_the_episode_length():
    lengths = {}
    for line in (G1 / "meta" / "episodes.jsonl").read_text().splitlines():
        row = json.loads(line)
        lengths[row["episode_index"]] = row["length"]
    frames = read_frames(G1_VIDEO, (80, 60))
    assert video_info(G1_VIDEO).n_frames == lengths[1] == 393
    assert frames.shape == (lengths[1], 60, 80)
    assert frames.std() > 10  # real picture content, not blank frames


def test_read_clip_matches_decoding_everything(pick):
    # start 100 goes through the seek path, start 5 through sequential reading
    for start in (5, 100):
        clip = read_clip(PICK, start, 20, size=160)
        np.testing.assert_array_equal(clip, pick[start:start + 20])
    rgb = read_clip(G1_VIDEO, 300, 2, size=(64, 48), gray=False)
    assert rgb.shape == (2, 48, 64, 3)


def test_missing_and_bad_videos_name_the_file(tmp_path):
    missing = tmp_path / "nope.mp4"
    for call in (lambda: video_info(missing), lambda: read_frames(missing),
                 lambda: DescriptorCache(tmp_path).descriptors(missing, [0])):
        with pytest.raises(InputError, match="nope.mp4") as err:
            call()
        assert err.value.path == str(missing)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 100)
    with pytest.raises(InputError, match="junk.mp4"):
        read_frames(junk)
    with pytest.raises(InputError, match="past the end"):
        read_clip(PICK, 100, 31)


def test_descriptor_shape_and_normalisation(pick):
    config = FlowConfig()
    desc = clip_descriptor(pick[10:41], config)
    assert desc.shape == (config.dim,) == (216,) and desc.dtype == np.float32
    assert np.linalg.norm(desc) == pytest.approx(1.0, abs=1e-5)
    assert (desc >= 0).all()
    assert rerank(desc, desc[None], np.array([True]))[0] == pytest.approx(1.0, abs=1e-6)


def test_window_descriptors_equal_single_clips_bit_for_bit(pick):
    starts = np.array([0, 7, 10, 95, 10])
    batch = window_descriptors(pick, starts)
    for row, start in zip(batch, starts, strict=True):
        assert row.tobytes() == clip_descriptor(pick[start:start + 31]).tobytes()
    # full-resolution colour frames are converted to the same grey 160 px frames
    full = read_clip(PICK, 0, 31, gray=False)
    np.testing.assert_allclose(clip_descriptor(full), batch[0], atol=0.05)
    with pytest.raises(SimdexError, match="do not fit"):
        window_descriptors(pick, [96])


def test_static_clip_gives_a_flagged_zero_descriptor(g1):
    still = np.repeat(g1[200:201], 31, axis=0)
    desc = clip_descriptor(still)
    assert is_static(desc) and not np.any(desc)
    moving = clip_descriptor(g1[200:231])
    assert not is_static(moving)
    scores = rerank(moving, np.stack([desc, moving]), np.array([True, True]))
    # a static clip verifies nothing: unscored, like a missing video
    assert np.isnan(scores[0]) and scores[1] == pytest.approx(1.0, abs=1e-6)
    assert np.isnan(rerank(desc, moving[None], np.array([True]))).all()


@pytest.mark.parametrize("which", ["pick", "g1"])
def test_neighbouring_windows_beat_reversed_and_other_task_clips(which, pick, g1):
    # Checked on these videos: a window and the one 3 frames later score ~0.85-0.95; the same
    # window played backwards ~0.05-0.4; a different task's windows ~0.3-0.4 on average.
    frames = pick if which == "pick" else g1
    other = read_frames(LID, 160)
    n = len(frames)
    starts = np.arange(0, n - 34, 5)
    desc = window_descriptors(frames, starts)
    moving = ~is_static(desc)
    later = window_descriptors(frames, starts + 3)
    backwards = window_descriptors(frames[::-1].copy(), n - 31 - starts)
    others = window_descriptors(other, np.arange(0, len(other) - 30, 5))
    s_later = np.sum(desc * later, axis=1)[moving]
    s_back = np.sum(desc * backwards, axis=1)[moving]
    s_other = (desc @ others.T)[moving].mean(axis=1)
    assert moving.sum() >= 15
    assert (s_later > s_back).all() and (s_later > s_other).all()
    assert s_later.mean() > s_back.mean() + 0.3


def test_rerank_scores_nan_without_video():
    rng = np.random.default_rng(0)
    cands = np.abs(rng.normal(size=(4, 216))).astype(np.float32)
    scores = rerank(cands[2], cands, np.array([True, False, True, True]))
    assert np.isnan(scores[1]) and scores[2] == pytest.approx(1.0)
    assert np.isfinite(scores[[0, 2, 3]]).all()
    assert np.isnan(rerank(None, cands, np.ones(4, bool))).all()


def test_rerank_order_keeps_no_video_candidates_in_place():
    stage2 = np.array([3, 0, 1, 2, 4])  # Stage II order: 1, 2, 3, 0, 4
    flow = np.array([0.9, 0.1, np.nan, 0.5, 0.5])
    # flow alone (a huge weight): position 1 (candidate 2, no video) stays; 0 > 3 = 4 > 1 fill
    # the others, tie by rank
    assert rerank_order(stage2, flow, weight=1e9).tolist() == [0, 2, 3, 4, 1]
    assert rerank_order(stage2, np.full(5, np.nan)).tolist() == [1, 2, 3, 0, 4]
    assert rerank_order(stage2, np.zeros(5)).tolist() == [1, 2, 3, 0, 4]
    assert rerank_order(stage2, flow, weight=0).tolist() == [1, 2, 3, 0, 4]


def test_rerank_order_fuses_stage2_and_flow_ranks():
    # Stage II order 1, 2, 3, 0, 4 (places 1..5); flow ranks 0 first, then 3 = 4, then 1
    stage2 = np.array([3, 0, 1, 2, 4])
    flow = np.array([0.9, 0.1, np.nan, 0.5, 0.5])
    k = 60.0
    # by hand: candidate 1: 1/61 + 1/64; 3: 1/63 + 1/62; 0: 1/64 + 1/61; 4: 1/65 + 1/63
    fused = {1: 1 / 61 + 1 / 64, 3: 1 / 63 + 1 / 62, 0: 1 / 64 + 1 / 61, 4: 1 / 65 + 1 / 63}
    movers = sorted(fused, key=lambda c: (-round(fused[c], 12), stage2[c]))
    assert rerank_order(stage2, flow, weight=1.0, rrf_k=k).tolist() == [
        movers[0], 2, *movers[1:]]
    # a candidate Stage II put last but flow puts first rises only so far at equal weights
    stage2 = np.arange(10)
    flow = np.linspace(0, 1, 10)
    order = rerank_order(stage2, flow)
    assert order[0] != 9 and list(order).index(9) < 9
    assert rerank_order(stage2, flow, weight=1e9)[0] == 9


def test_cache_computes_once_and_returns_identical_bytes(tmp_path):
    config = FlowConfig(preset="ultrafast")
    frames = read_frames(G1_VIDEO, config.width)
    cache = DescriptorCache(tmp_path, config)
    first = cache.descriptors(G1_VIDEO, [300, 0, 150])
    # one pass: every pair of the video computed once, the windows summed from them
    assert (cache.computed, cache.decoded, cache.pairs) == (3, 1, 393 - config.step)
    assert first.tobytes() == window_descriptors(frames, [300, 0, 150], config).tobytes()
    npy = next(cache.root.glob("*.pairs.npy"))
    stored = npy.read_bytes()
    again = DescriptorCache(tmp_path, config)  # a new process: reads the disk
    assert again.cached(G1_VIDEO, [300, 0, 150, 7]) and not again.cached(tmp_path / "x.mp4", [0])
    second = again.descriptors(G1_VIDEO, [300, 0, 150])
    assert second.tobytes() == first.tobytes()
    assert (again.computed, again.decoded) == (0, 0) and npy.read_bytes() == stored
    # any other window of the episode (odd starts too) comes from the stored pairs
    third = again.descriptors(G1_VIDEO, [0, 11])
    assert (again.computed, again.decoded) == (0, 0) and third[0].tobytes() == first[1].tobytes()
    assert third[1].tobytes() == window_descriptors(frames, [11], config)[0].tobytes()
    index = json.loads((cache.root / "index.json").read_text())
    assert index[npy.name.split(".")[0]]["n_pairs"] == 391
    assert index[npy.name.split(".")[0]]["n_frames"] == 393
    with pytest.raises(InputError, match="do not fit"):
        again.descriptors(G1_VIDEO, [380])
    # without the full pass only the asked windows' pairs are computed, and added to later
    part = DescriptorCache(tmp_path / "part", config, full_pass=False)
    assert part.descriptors(G1_VIDEO, [0, 150]).tobytes() == first[[1, 2]].tobytes()
    assert part.pairs == 30
    assert part.descriptors(G1_VIDEO, [2]).tobytes() == window_descriptors(
        frames, [2], config).tobytes() and part.pairs == 31
    assert DescriptorCache(tmp_path, FlowConfig(step=3)).root != cache.root
    # a pyramid sums the same pairs: one cache, other windows
    pyr = DescriptorCache(tmp_path, FlowConfig(preset="ultrafast", pyramid=True))
    assert pyr.root == cache.root
    assert pyr.descriptors(G1_VIDEO, [5]).tobytes() == window_descriptors(
        frames, [5], pyr.config).tobytes() and pyr.decoded == 0


def test_egodex_hands_project_into_their_video(tmp_path):
    """Real joints land in the 1080p frame; on a synthetic render they land on drawn pixels."""
    from simdex.cascade.flow import egodex_hand_track, hand_track
    from simdex.synth.egodex import SynthConfig, write_egodex

    track, src = hand_track(PICK)
    assert src == PICK.with_suffix(".hdf5") and track.shape == (126, 12, 2)
    ok = np.isfinite(track).all(axis=2)
    assert ok.mean() > 0.5  # both hands tracked most of the time
    inside = ((track[ok] > 0) & (track[ok] < 1)).all(axis=1)
    assert inside.mean() > 0.75  # in the picture (a hand at rest can be just out of it)
    assert hand_track(G1_VIDEO) == (None, None)  # the G1 head camera's pose is not recorded
    files = write_egodex(tmp_path / "synth", SynthConfig(seed=2, episodes=1, skills=("pour",),
                                                         frames=(40, 40), video=True))
    video = files[0].with_suffix(".mp4")
    rgb = read_frames(video, gray=False)
    xy = egodex_hand_track(files[0])
    h, w = rgb.shape[1:3]
    wrist = xy[:, [0, 6]]  # left and right wrists
    hits, seen = 0, 0
    for t in range(len(rgb)):
        for x, y in wrist[t]:
            if np.isfinite(x) and 2 <= x * w < w - 2 and 2 <= y * h < h - 2:
                seen += 1
                patch = rgb[t, int(y * h) - 2:int(y * h) + 3, int(x * w) - 2:int(x * w) + 3]
                hits += int(np.abs(patch.astype(int) - 40).max() > 60)  # a drawn bone
    assert seen >= 30 and hits / seen > 0.9


def test_hand_weighting_and_pyramid(pick, g1):
    from simdex.cascade.flow import hand_track

    starts = [0, 40, 90]
    base = window_descriptors(pick, starts, FlowConfig(hands=0))
    track, _ = hand_track(PICK)
    hands = window_descriptors(pick, starts, FlowConfig(hands=0.1), track)
    assert np.linalg.norm(hands, axis=1) == pytest.approx([1, 1, 1], abs=1e-5)
    assert np.abs(hands - base).max() > 0.05  # the weighting changes what is counted
    # without a track (the G1 camera) the weighted config counts the whole frame, as before
    assert window_descriptors(g1, [0, 100], FlowConfig(hands=0.1)).tobytes() == \
        window_descriptors(g1, [0, 100], FlowConfig(hands=0)).tobytes()
    assert FlowConfig(hands=0.1).key() == FlowConfig().key() != FlowConfig(hands=0).key()
    assert FlowConfig(hands=0.1).pair_key() != FlowConfig(hands=0).pair_key()
    # the pyramid: whole window, halves, quarters, each level a third of the norm
    cfg = FlowConfig(pyramid=True)
    pyr = window_descriptors(pick, starts, cfg)
    assert pyr.shape == (3, 7 * 72) and cfg.dim == 504
    assert np.linalg.norm(pyr, axis=1) == pytest.approx([1, 1, 1], abs=1e-5)
    cells = 72
    one = window_descriptors(pick, starts, FlowConfig(segments=1))
    four = window_descriptors(pick, starts, FlowConfig(segments=4))
    assert pyr[:, :cells] * np.sqrt(3) == pytest.approx(one, abs=1e-6)
    assert pyr[:, 3 * cells:] * np.sqrt(3) == pytest.approx(four, abs=1e-6)
    with pytest.raises(SimdexError, match="pyramid"):
        FlowConfig(pyramid=True, step=10)


def test_robot_render_writes_its_hands_beside_the_video(tmp_path):
    from simdex.cascade.flow import hand_track
    from simdex.sources.lerobot_write import VIDEO_PATH
    from simdex.synth.robot import synth_robot
    from simdex.synth.robot_video import ClipWriter

    ds = tmp_path / "ds"
    synth_robot(ds, skills=["flick"], episodes=2, seed=3, video=True, video_size=(160, 90))
    video = ds / VIDEO_PATH.format(video_key=ClipWriter.KEY, chunk_index=0, file_index=0)
    track, src = hand_track(video)
    rgb = read_frames(video, gray=False)
    assert src == video.with_name("file-000.hands.npy") and track.shape[0] == len(rgb)
    assert track.shape[1:] == (12, 2)
    h, w = rgb.shape[1:3]
    hits = seen = 0
    for t in range(0, len(rgb), 3):
        for x, y in track[t, :2]:  # the wrist sites
            if np.isfinite(x) and 2 <= x * w < w - 2 and 2 <= y * h < h - 2:
                seen += 1
                patch = rgb[t, int(y * h) - 2:int(y * h) + 3, int(x * w) - 2:int(x * w) + 3]
                hits += int(np.abs(patch.astype(int) - 40).max() > 60)
    assert seen > 20 and hits / seen > 0.9


def test_mine_cli_takes_flow_settings():
    import argparse

    from simdex.cascade.mine import MineConfig
    from simdex.cli.mine import flow_setting

    assert flow_setting("hands=0.1") == ("hands", 0.1)
    assert flow_setting("pyramid=true") == ("pyramid", True)
    assert flow_setting("grid=2,4") == ("grid", (2, 4))
    assert flow_setting("ego_motion=homography") == ("ego_motion", "homography")
    for bad in ("hands", "colour=red", "pyramid=maybe", "width=wide"):
        with pytest.raises(argparse.ArgumentTypeError):
            flow_setting(bad)
    with pytest.raises(SimdexError, match="flow"):
        MineConfig(flow={"colour": 1})
    with pytest.raises(SimdexError, match="ego_motion"):
        MineConfig(flow={"ego_motion": "affine"})


def test_stage3_is_skipped_when_the_robot_has_no_video(real_pool, tmp_path, caplog):
    """A robot store without video: one line says Stage III was skipped, no flow is computed
    (not even the pool's videos), and the order is Stage II's, every row no_video."""
    import pyarrow.parquet as pq

    from simdex.cascade.mine import MineConfig, mine
    from simdex.robot import RobotStore
    from simdex.synth.robot import synth_robot

    synth_robot(tmp_path / "ds", skills=["flick"], episodes=1, seed=3)
    robot = RobotStore.import_dataset(tmp_path / "ds", tmp_path / "ds" / "embodiment",
                                      tmp_path / "robot", workers=1)
    assert robot.summary()["with_video"] == 0
    with caplog.at_level("WARNING", logger="simdex.cascade.rerank"):
        run = mine(robot, real_pool, tmp_path / "run", MineConfig(anchor_stride=20, threads=1))
    lines = [r.getMessage() for r in caplog.records if "Stage III skipped" in r.getMessage()]
    assert len(lines) == 1 and "robot store's anchors have no video" in lines[0]
    assert run["flow_cache"]["videos"] == 0 and run["flow_cache"]["computed"] == 0
    assert run["flow_cache"]["skipped"].startswith("no video")
    assert not (tmp_path / "flow_cache").exists()
    t = pq.read_table(tmp_path / "run" / "candidates.parquet")
    stage = np.asarray(t.column("stage").to_pylist())
    rr = stage == "rerank"
    assert rr.sum() and t.column("no_video").to_numpy(zero_copy_only=False)[rr].all()
    rank = {s: t.column("rank").to_numpy()[stage == s] for s in ("rank", "rerank")}
    assert np.array_equal(rank["rank"], rank["rerank"])  # Stage II's order, row for row
