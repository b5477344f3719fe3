"""``simdex bench robustness``: retrieval when the robot's hand is described wrong (issue 15).

One synthetic pool (every skill, rendered video) and one clean Shadow-hand robot store of the
three target skills (:mod:`simdex.bench.data`). Each corruption is applied to the robot side
alone (:func:`corrupt_store`), as an embodiment file or a slow teleoperator would produce it:

- wrist offset: the named wrist site sits ``e`` (m, wrist frame) from the true one;
- wrist rotation: the wrist frame's axes are turned by a fixed rotation;
- hand scale: the fingertips sit ``k`` times farther from the wrist;
- slower demonstrations: the motion played ``f`` times slower (clips re-timed to match);
- a missing finger: the little fingertip is not tracked.

Every corrupted store is mined as it is, aligned to the pool (``simdex robot align``), and
aligned with the time scales its speed ratio suggests (``--time-scales auto``), motion only and
with language, through Stage III; Stage II and Stage III are scored from the same run, by
precision@k of the anchor's skill (one candidate per source episode). The recovered transform
is compared with the injected one, relative to the fit of the clean store (the Shadow hand is
not a human hand, so even the clean store has a transform of its own).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, load_results, run_and_publish, table
from simdex.bench import data as bd
from simdex.bench.runs import share_flow_cache
from simdex.layout import finger_slice
from simdex.store import Store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Corruption:
    """What is wrong on the robot side (all defaults: nothing)."""

    name: str
    family: str
    size: float                                   # the x value of the family's plot
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)   # m, wrist frame
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rotation vector, rad
    scale: float = 1.0
    slow: float = 1.0
    drop_little: bool = False


def _rot(deg: float) -> tuple[float, float, float]:
    axis = np.ones(3) / math.sqrt(3)  # an oblique axis: every wrist axis is turned
    return tuple(float(v) for v in axis * math.radians(deg))


def _off(cm: float, direction: str) -> tuple[float, float, float]:
    v = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "xy": (1, 1, 0),
         "xyz": (1, 1, 1), "x-y": (1, -1, 0)}[direction]
    v = np.asarray(v, float)
    return tuple(float(x) for x in v / np.linalg.norm(v) * cm / 100)


CORRUPTIONS = (
    Corruption("clean", "clean", 0.0),
    *(Corruption(f"offset {cm:g} cm {d}", "offset", cm, offset=_off(cm, d))
      for cm, d in ((2, "x"), (4, "x"), (8, "x"), (8, "y"), (8, "z"), (4, "xy"), (8, "xy"),
                    (8, "xyz"), (6.7, "x-y"))),
    *(Corruption(f"rotation {deg:g}°", "rotation", deg, rotation=_rot(deg))
      for deg in (10, 20, 30)),
    *(Corruption(f"scale {k:g}x", "scale", k, scale=k) for k in (0.7, 0.85, 1.2, 1.5)),
    *(Corruption(f"{f:g}x slower", "slower", f, slow=f) for f in (1.5, 2.0, 2.5)),
    Corruption("no little finger", "finger", 1.0, drop_little=True),
)
QUICK_CORRUPTIONS = ("clean", "offset 8 cm x", "rotation 20°", "scale 1.5x", "2x slower",
                     "no little finger")
VARIANTS = ("as is", "aligned", "aligned + time scales", "aligned + fixed scales")
FIXED_SCALES = (1.0, 1.5, 2.0, 2.5)
"""The 'fixed scales' variant: time scales always on, whatever the speed ratio (what a default
of 'on' would cost on data recorded at a human's pace)."""
CONFIGS = {"motion only": False, "with language": True}


@dataclass(frozen=True)
class RobustnessConfig:
    per_skill: int = 30
    frames: tuple[int, int] = (90, 150)
    robot_episodes: int = 4
    anchor_stride: int = 10
    recall_k: int = 1000
    rerank_k: int = 30
    seed: int = 0
    workers: int = 2
    quick: bool = False


QUICK = RobustnessConfig(per_skill=6, frames=(70, 100), robot_episodes=1, recall_k=300,
                         quick=True)


# ---------------------------------------------------------------------------------------------
# Corrupting a robot store.


def _slow_episode(action: np.ndarray, wrist: np.ndarray, valid: np.ndarray, robot, mask,
                  f: float):
    """An episode's arrays played ``f`` times slower (the wrist path integrated from the
    stored deltas, resampled, and its deltas recomputed)."""
    from simdex.layout import delta_slice, tips_slice
    from simdex.representation import hand_action, integrate_deltas, rotvec, rotvec_to_matrix

    n = len(action)
    m = int(math.floor((n - 1) * f)) + 1
    t = np.arange(m) / f
    lo = np.minimum(np.floor(t).astype(int), n - 2)
    w = (t - lo)[:, None]
    out = np.zeros((m, action.shape[1]), np.float32)
    poses = np.zeros((m, 2, 3, 4), np.float32)
    for h in range(2):
        pos, rot = integrate_deltas(action[:-1, delta_slice(h)].astype(np.float64))
        R0, o0 = wrist[0, h, :, :3].astype(np.float64), wrist[0, h, :, 3].astype(np.float64)
        o = o0 + pos @ R0.T
        R = R0 @ rot
        oi = (1 - w) * o[lo] + w * o[lo + 1]
        step = rotvec(np.swapaxes(R[lo], -1, -2) @ R[lo + 1])
        Ri = R[lo] @ rotvec_to_matrix(step * w)
        tips = action[:, tips_slice(h)].astype(np.float64).reshape(n, 5, 3)
        ti = (1 - w[:, :, None]) * tips[lo] + w[:, :, None] * tips[lo + 1]
        world = oi[:, None] + np.einsum("nij,nkj->nki", Ri, ti)
        d, p = hand_action(Ri, oi, world)
        out[:, delta_slice(h)], out[:, tips_slice(h)] = d, p
        poses[:, h, :, :3], poses[:, h, :, 3] = Ri, oi
    near = np.minimum(np.round(t).astype(int), n - 1)
    v = valid[lo] & valid[lo + 1]
    rob = None if robot is None else ((1 - w) * robot[lo] + w * robot[lo + 1]).astype(np.float32)
    msk = None if mask is None else mask[near].copy()
    if msk is not None:
        msk[-1, :12] = False  # the last frame's delta is not valid
    return out, poses, v, rob, msk


def _slow_video(src: Path, dst: Path, f: float, first: int, n_in: int) -> None:
    """Frames ``first … first+n_in-1`` of ``src`` re-timed ``f`` times slower into ``dst``."""
    import cv2

    from simdex.video import read_frames

    frames = read_frames(src, gray=False)[first:first + n_in]
    m = int(math.floor((len(frames) - 1) * f)) + 1
    h, w = frames.shape[1:3]
    dst.parent.mkdir(parents=True, exist_ok=True)
    wr = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    for i in range(m):
        fr = frames[min(int(round(i / f)), len(frames) - 1)]
        wr.write(cv2.cvtColor(fr, cv2.COLOR_RGB2BGR) if fr.ndim == 3 else fr)
    wr.release()


def corrupt_store(src: Store, out: Path, c: Corruption) -> Store:
    """A robot store with ``src``'s episodes under corruption ``c`` (see the module docstring).
    ``src`` may be a pool: its human hands then play the robot, so the truth is exact.

    The order of the wrongs is physical: the hand is ``scale`` times larger about its true wrist,
    the wrist site is then named ``offset`` off and its axes turned by ``rotation``.
    """
    from simdex.robot import RobotStore
    from simdex.robot.align import Alignment, HandAlignment
    from simdex.store import EpisodeRecord, assemble, unpack_wrist, write_shard

    def transform(offset, rotation, scale) -> Alignment:
        h = HandAlignment(offset, rotation, scale, 0.0, 0.0, 0, True, False, False, 0, 0)
        return Alignment({"left": h, "right": h}, None, {})

    out = Path(out)
    marker = out.parent / f"{out.name}.corruption.json"  # beside: the store holds only its own
    if marker.exists() and json.loads(marker.read_text()) == asdict(c):
        return RobotStore.open(out)
    shutil.rmtree(out, ignore_errors=True)
    marker.unlink(missing_ok=True)
    action, wrist = np.asarray(src.action), np.asarray(src.wrist)
    if src.mask is not None:
        mask = np.asarray(src.mask).copy()
    else:  # a pool as the "robot": its own hands, no robot dims
        mask = np.zeros((src.n_frames, 88), bool)
        mask[:, :42] = src.shared_mask(np.arange(src.n_frames))
    if c.scale != 1.0:
        action, wrist = transform((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), c.scale).apply(
            action, wrist, mask)
    if any(c.offset) or any(c.rotation):
        action, wrist = transform(c.offset, c.rotation, 1.0).apply(action, wrist, mask)
    if c.drop_little:
        for h in range(2):
            mask[:, finger_slice(h, 4)] = False
        action = np.where(mask[:, :42], action, 0).astype(np.float16)
    records = []
    first, nf = src.column("first_frame"), src.column("n_frames")
    ep = src.episodes
    for e in range(src.n_episodes):
        rows = slice(int(first[e]), int(first[e] + nf[e]))
        a = np.asarray(action[rows], np.float32)
        w = unpack_wrist(wrist[rows])
        v = np.asarray(src.valid[rows])
        rob = (np.zeros((len(a), 46), np.float32) if src.robot is None
               else np.asarray(src.robot[rows]))
        msk = mask[rows]
        meta = json.loads(ep.column("metadata")[e].as_py() or "{}")
        video = ep.column("video")[e].as_py() or ""
        if c.slow != 1.0:
            a, w, v, rob, msk = _slow_episode(a, w, v, rob, msk, c.slow)
            if video:
                root = Path(src.manifest["source_root"])
                first_v = int(round(float(meta.get("video_from", 0.0) or 0.0) * 30))
                dst = out.parent / f"{out.name}_videos" / f"episode_{e:06d}.mp4"
                _slow_video(root / video, dst, c.slow, first_v, int(nf[e]))
                video, meta = str(dst.resolve()), {**meta, "video_from": 0.0}
        records.append(EpisodeRecord(
            path=ep.column("path")[e].as_py(), task=ep.column("task")[e].as_py(),
            instruction=ep.column("instruction")[e].as_py(),
            session=ep.column("session")[e].as_py(), action=a, valid=v, wrist=w, video=video,
            confidence_known=False, metadata=meta, robot=rob, mask=msk))
    shard = out.parent / f".{out.name}.shard"
    shutil.rmtree(shard, ignore_errors=True)
    write_shard(shard, records, [], robot=True)
    out.mkdir(parents=True)
    settings = {**src.manifest.get("settings", {}), "corruption": asdict(c)}
    assemble(out, [shard], kind="robot", settings=settings, inputs={},
             source_root=src.manifest["source_root"])
    shutil.rmtree(shard, ignore_errors=True)
    marker.write_text(json.dumps(asdict(c)))
    return RobotStore.open(out)


# ---------------------------------------------------------------------------------------------
# The benchmark.


def _mine_cfg(cfg: RobustnessConfig, language: bool, scales: tuple[float, ...], align: bool):
    from simdex.cascade.mine import MineConfig
    from simdex.cascade.recall import RecallConfig

    return MineConfig(stages=("recall", "rank", "rerank"), anchor_stride=cfg.anchor_stride,
                      per_anchor=10, rerank_k=cfg.rerank_k, time_scales=scales, align=align,
                      recall=RecallConfig(recall_k=cfg.recall_k, use_language=language))


def _score(robot: Store, pool: Store, run_dir: Path) -> dict:
    from simdex.cascade.run import Run

    pool_task = np.asarray(pool.column("task"))
    truth = bd.robot_truth(robot)
    run = Run.open(run_dir)
    out = {}
    for stage in ("rank", "rerank"):
        lst = bd.stage_lists(run.candidates, stage)
        out[stage] = bd.precision_at(lst, pool_task, truth, ks=(1, 10))
    return out


def _relative(fit: dict, clean: dict) -> dict:
    """The fitted transform relative to the clean store's, per hand averaged: offset (m),
    rotation (deg), scale ratio."""
    from simdex.representation import rotvec, rotvec_to_matrix

    off, rot, sc = [], [], []
    for side in fit["hands"]:
        f, c = fit["hands"][side], clean["hands"][side]
        off.append(np.asarray(f["offset"]) - np.asarray(c["offset"]))
        Q = rotvec_to_matrix(np.asarray(f["rotation"])) @ rotvec_to_matrix(
            np.asarray(c["rotation"])).T
        rot.append(math.degrees(float(np.linalg.norm(rotvec(Q)))))
        sc.append(f["scale"] / c["scale"])
    return {"offset": np.mean(off, axis=0).tolist(), "rotation_deg": float(np.mean(rot)),
            "scale": float(np.mean(sc))}


def run_benchmark(work: str | Path, cfg: RobustnessConfig) -> dict:
    from simdex.cascade.mine import anchor_samples, mine
    from simdex.robot.align import AlignSettings, fit_alignment, suggested_time_scales

    work = Path(work)
    t0 = time.perf_counter()
    pool = bd.human_pool(work, cfg.per_skill, cfg.seed, cfg.frames, cfg.workers, real=False)
    clean = bd.robot_store(work, "robot", bd.TARGETS, cfg.robot_episodes, cfg.seed + 1)
    build_s = time.perf_counter() - t0
    names = QUICK_CORRUPTIONS if cfg.quick else [c.name for c in CORRUPTIONS]
    rows, fits = [], {}
    cache = work / "flow_cache"
    for c in (c for c in CORRUPTIONS if c.name in names):
        store = corrupt_store(clean, work / "stores" / _slug(c.name), c)
        t = time.perf_counter()
        fit = fit_alignment(store, pool, AlignSettings(seed=cfg.seed))
        align_s = time.perf_counter() - t
        store.set_alignment(fit)
        fits[c.name] = {**fit.to_dict(), "seconds": align_s, "corruption": asdict(c)}
        scales = suggested_time_scales(fit.speed_ratio)
        for variant in VARIANTS:
            for cname, language in CONFIGS.items():
                if variant in ("aligned", "aligned + fixed scales") and language:
                    continue  # the language rows show the end points only
                ts = {"aligned + time scales": scales,
                      "aligned + fixed scales": FIXED_SCALES}.get(variant, (1.0,))
                mcfg = _mine_cfg(cfg, language, ts, variant != "as is")
                out = work / "runs" / _slug(c.name) / _slug(f"{variant} {cname}")
                share_flow_cache(out, cache)
                t = time.perf_counter()
                mine(store, pool, out, mcfg)
                p = _score(store, pool, out)
                rows.append({"corruption": c.name, "family": c.family, "size": c.size,
                             "variant": variant, "config": cname,
                             "time_scales": list(mcfg.time_scales), "p": p,
                             "mine_s": time.perf_counter() - t})
                log.info("%s / %s / %s: Stage II p@10 %.3f", c.name, variant, cname,
                         p["rank"][10])
    res = {"config": asdict(cfg), "rows": rows, "fits": fits, "build_s": build_s,
           "pool": {"episodes": pool.n_episodes, "samples": pool.n_samples},
           "robot": {"episodes": clean.n_episodes, "frames": clean.n_frames,
                     "anchors": int(len(anchor_samples(clean, cfg.anchor_stride)))},
           "align_timing": align_timing(pool, clean, work, cfg)}
    res["recovered"] = {n: _relative(f, fits["clean"]) for n, f in fits.items()}
    res["total_s"] = time.perf_counter() - t0
    return res


def align_timing(pool: Store, robot: Store, work: Path, cfg: RobustnessConfig) -> dict:
    """Seconds to fit the real G1 + Inspire store (33K frames; the clean Shadow store in a quick
    run) to a synthetic pool of 1M samples (the fit samples a fixed number of states, so it does
    not grow with either)."""
    from simdex.robot import RobotStore
    from simdex.robot.align import fit_alignment
    from simdex.synth.pool import synth_pool

    g1 = bd.REAL.parent / "g1_inspire_pick_bottle"
    if not cfg.quick and (g1 / "meta" / "info.json").exists():
        robot = RobotStore.import_dataset(g1, "g1_inspire", work / "g1_robot",
                                          workers=cfg.workers)

    big = work / "pool_1m"
    if not (big / "manifest.json").exists():
        from simdex.synth import SynthConfig

        synth_pool(big, 1_000_000 if not cfg.quick else 100_000, SynthConfig(seed=cfg.seed),
                   workers=cfg.workers)
    from simdex.pool import Pool

    p = Pool.open(big)
    t = time.perf_counter()
    fit_alignment(robot, p)
    return {"pool_samples": p.n_samples, "robot_frames": robot.n_frames,
            "robot": robot.manifest.get("settings", {}).get("embodiment", ""),
            "seconds": time.perf_counter() - t}


def _slug(s: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in s).strip("_")


# ---------------------------------------------------------------------------------------------
# The section.


def _p(res: dict, corruption: str, variant: str, config: str, stage: str, k: int) -> float:
    for r in res["rows"]:
        if (r["corruption"], r["variant"], r["config"]) == (corruption, variant, config):
            return r["p"][stage][k]
    return float("nan")


TITLE = ("## The cascade under corrupted retargeting "
         "(`simdex bench robustness`)")
"""The section's heading in docs/benchmarks.md."""


def robustness_markdown(res: dict, figures: bool = True) -> str:
    c = res["config"]
    names = list(dict.fromkeys(r["corruption"] for r in res["rows"]))
    out = [TITLE, "",
           f"Pool: {res['pool']['episodes']:,} synthetic episodes ({res['pool']['samples']:,} "
           f"samples, {c['per_skill']} per skill, 14 skills, rendered video). Robot: "
           f"{res['robot']['episodes']} Shadow-hand episodes of {', '.join(bd.TARGETS)}, anchors "
           f"every {c['anchor_stride']} frames; recall_k {c['recall_k']}, rerank_k "
           f"{c['rerank_k']}. Each corruption is applied to the robot store alone "
           "(`simdex.bench.robustness.corrupt_store`); 'aligned' is `simdex robot align` to this "
           "pool, 'time scales' the rates `--time-scales auto` picks from the fitted speed "
           f"ratio. Whole benchmark {res['total_s']:.0f} s.", ""]
    for config in CONFIGS:
        out += [f"**Precision of the anchor's skill, {config}** (Stage II / Stage III; one "
                "candidate per source episode):", ""]
        rows = []
        for n in names:
            row = {"corruption": n}
            for v in VARIANTS:
                if not any(r["corruption"] == n and r["variant"] == v and r["config"] == config
                           for r in res["rows"]):
                    continue
                for k in (1, 10):
                    row[f"{v} p@{k}"] = (f"{_p(res, n, v, config, 'rank', k):.2f} / "
                                         f"{_p(res, n, v, config, 'rerank', k):.2f}")
            rows.append(row)
        out += [table(rows), ""]
    out += ["**Recovered against injected** (the fit of each corrupted store relative to the "
            "clean store's fit, both hands averaged; the truth of an offset e is −e, of a "
            "rotation its angle, of a scale k 1/k, of a slowdown f a speed ratio f times the "
            "clean one):", ""]
    rows = []
    ratio0 = res["fits"]["clean"]["speed_ratio"] or float("nan")
    for n in names:
        f, rec = res["fits"][n], res["recovered"][n]
        cor = f["corruption"]
        err = np.asarray(rec["offset"]) + np.asarray(cor["offset"])
        rows.append({
            "corruption": n,
            "offset recovered (cm)": ", ".join(f"{v * 100:.2f}" for v in rec["offset"]),
            "offset error (mm)": float(np.linalg.norm(err) * 1000),
            "rotation recovered (°)": rec["rotation_deg"],
            "scale recovered": rec["scale"], "scale truth": 1 / cor["scale"],
            "speed ratio / clean": (f["speed_ratio"] or float("nan")) / ratio0,
            "residual (mm)": float(np.mean([h["residual_after"] for h in
                                            f["hands"].values()]) * 1000),
            "fit s": f["seconds"]})
    out += [table(rows), ""]
    at = res["align_timing"]
    out += [f"Alignment time: {at['seconds']:.1f} s for a pool of {at['pool_samples']:,} samples "
            f"and a {at.get('robot', '')} robot store of {at['robot_frames']:,} frames (target "
            "≤ 60 s for 1M samples and 35K frames; the fit samples "
            "50,000 pool states and 3,000 robot states per hand, so its cost does not grow "
            "with either store beyond the gathers).", ""]
    out += ["**Reading.**", "", *reading(res), ""]
    if figures:
        from simdex.bench.plots import FIGURES, robustness_figure

        robustness_figure(res, FIGURES / "robustness.png")
        out += ["![robustness](figures/robustness.png)", ""]
    return "\n".join(out)


def reading(res: dict) -> list[str]:
    """Sentences read off the measured numbers against the issue's targets."""
    names = list(dict.fromkeys(r["corruption"] for r in res["rows"]))
    cfg = "motion only"
    clean10 = _p(res, "clean", "as is", cfg, "rank", 10)
    clean1 = _p(res, "clean", "as is", cfg, "rank", 1)
    lines = [f"- Clean, motion only, Stage II: p@1 {clean1:.2f}, p@10 {clean10:.2f} as is; "
             f"aligned {_p(res, 'clean', 'aligned', cfg, 'rank', 1):.2f} / "
             f"{_p(res, 'clean', 'aligned', cfg, 'rank', 10):.2f}; aligned with time scales "
             f"{_p(res, 'clean', 'aligned + time scales', cfg, 'rank', 1):.2f} / "
             f"{_p(res, 'clean', 'aligned + time scales', cfg, 'rank', 10):.2f}."]
    for v in ("aligned", "aligned + time scales", "aligned + fixed scales"):
        d1 = _p(res, "clean", v, cfg, "rank", 1) - clean1
        d10 = _p(res, "clean", v, cfg, "rank", 10) - clean10
        if not math.isnan(d1):
            ok = d1 >= -0.01 - 1e-9 and d10 >= -0.01 - 1e-9
            lines.append(f"- Clean data, {v}: p@1 {d1:+.2f}, p@10 {d10:+.2f} against as is "
                         f"(target: loses at most 0.01; {'met' if ok else 'not met'}; one anchor "
                         "is "
                         f"{1 / max(1, res['robot'].get('anchors', 0) or 1):.3f} of p@1).")
    fam = {"offset": [], "rotation": [], "scale": []}
    for n in names:
        r = next(x for x in res["rows"] if x["corruption"] == n)
        if r["family"] in fam and not (r["family"] == "rotation" and r["size"] > 20):
            fam[r["family"]].append((n, _p(res, n, "aligned", cfg, "rank", 10)))
    for f, vals in fam.items():
        if not vals:
            continue
        worst = min(vals, key=lambda x: x[1])
        met = worst[1] >= 0.9 * clean10
        lines.append(f"- {f}: aligned motion-only p@10 is at worst {worst[1]:.2f} ({worst[0]}), "
                     f"{worst[1] / clean10:.2f} of clean: target ≥ 0.9 × clean "
                     f"{'met' if met else 'not met'}.")
    fixed = _p(res, "clean", "aligned + fixed scales", cfg, "rank", 10)
    if not math.isnan(fixed):
        gain = [(n, _p(res, n, "aligned + fixed scales", cfg, "rank", 10)
                 - _p(res, n, "aligned", cfg, "rank", 10)) for n in names if n.endswith("slower")]
        lines.append(
            f"- Time scales always on ({', '.join(f'{r:g}' for r in FIXED_SCALES)}) change clean "
            f"p@10 by {fixed - _p(res, 'clean', 'aligned', cfg, 'rank', 10):+.2f} and slowed "
            "p@10 by "
            + ", ".join(f"{g:+.2f} ({n})" for n, g in gain)
            + ": they cost nothing measurable where the speeds already match, so `mine` defaults "
              "to `--time-scales auto` (the fitted speed ratio's rates; none without a fit).")
    slow = [n for n in names if n.endswith("slower")]
    for n in slow:
        v = _p(res, n, "aligned + time scales", cfg, "rank", 10)
        lines.append(f"- {n}: p@10 {_p(res, n, 'as is', cfg, 'rank', 10):.2f} as is, "
                     f"{v:.2f} with time scales ({v / clean10:.2f} of clean).")
    errs = []
    for n in names:
        f = res["fits"][n]["corruption"]
        if n == "clean" or f["slow"] != 1 or f["drop_little"]:
            continue
        rec = res["recovered"][n]
        errs.append((n, float(np.linalg.norm(np.asarray(rec["offset"])
                                             + np.asarray(f["offset"])) * 1000),
                     abs(rec["scale"] * f["scale"] - 1)))
    if errs:
        wo = max(errs, key=lambda x: x[1])
        ws = max(errs, key=lambda x: x[2])
        lines.append(f"- Recovery: largest offset error {wo[1]:.1f} mm ({wo[0]}; target 5 mm), "
                     f"largest scale error {ws[2] * 100:.1f} % ({ws[0]}; target 3 %).")
    return lines


def register(sub) -> None:
    p = sub.add_parser("robustness", help="retrieval under a wrong wrist site, rotation, hand "
                                          "scale, speed or finger count; with alignment")
    add_result_args(p, "out/bench/robustness")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the generated data and sampling (default 0)")
    from simdex.bench.gripper import add_args

    add_args(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.gripper:
        from simdex.bench.gripper import publish, robustness_markdown

        return publish(args, "robustness-gripper", robustness_markdown)
    cfg = replace(QUICK if args.quick else RobustnessConfig(), seed=args.seed,
                  workers=args.workers)
    return run_and_publish(args, "robustness", lambda: run_benchmark(args.work, cfg),
                           robustness_markdown, load=load_results)
