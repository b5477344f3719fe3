"""``simdex bench retrieval``: does each stage of the cascade retrieve the anchor's skill? (RQ3)

Inputs (:mod:`simdex.bench.data`): a pool of synthetic episodes of all 14 skills (HDF5 + rendered
mp4, several simulated operators, noise and dropouts) plus the bundled real EgoDex episodes, and
Shadow-hand robot demonstrations of the three target skills with head-camera clips. Every anchor
of the robot store is scored by precision@k: the share of its first ``k`` candidates (one per
source episode, as mining keeps them) whose episode has the anchor's skill.

How the lists are made: configurations without Stage III keep 100 candidates per anchor. A
configuration with Stage III re-ranks the first ``rerank_k`` (30, the default) of Stage II's
list, as mining does; its list for p@100 is those 30 followed by places 31-100 of the same
Stage II list (Stage III only re-orders the head). The mined subset of a configuration is the
union of every anchor's first 10 (``per_anchor``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from simdex.bench import add_result_args, load_results, run_and_publish
from simdex.bench import data as bd
from simdex.bench.runs import (
    CONFIGS,
    LIST_K,
    MINED_K,
    QUICK,
    RetrievalConfig,
    mine_config,
    run_config,
    score_runs,
    slug,
)

log = logging.getLogger(__name__)

CORRUPTED = ("recall + rank", "recall + rank + rerank", "pose: recall + rank",
             "pose: recall + rank + rerank")


def random_baseline(robot, pool, count: int, seed: int, out: Path) -> dict:
    """Skill shares of an equal-size random draw, and its precision (the anchor skill's share)."""
    from simdex.cascade.mine import sample_random
    from simdex.cascade.run import Run

    sample_random(pool, count, seed, out)
    eps = Run.open(out).mined.column("episode").to_numpy()
    pool_task = np.asarray(pool.column("task"))
    shares = bd.skill_shares(eps, pool_task, bd.TARGETS)
    truth = bd.robot_truth(robot)
    from simdex.cascade.mine import anchor_samples

    a_task = truth[robot.sample_episode[anchor_samples(robot, 10)]]
    p = float(np.mean([shares.get(t, 0.0) for t in a_task]))
    return {"p": {1: p, 10: p, 100: p}, "shares": shares, "mined": int(len(eps))}


def run_benchmark(work: str | Path, cfg: RetrievalConfig) -> dict:
    """Build the inputs, mine every configuration (clean and corrupted), score, compare peers."""
    from simdex.bench.peers import compare_peers
    from simdex.bench.real import real_table

    work = Path(work)
    t0 = time.perf_counter()
    pool = bd.human_pool(work, cfg.per_skill, cfg.seed, cfg.frames, cfg.workers, cfg.real)
    robot = bd.robot_store(work, "robot", bd.TARGETS, cfg.robot_episodes, cfg.seed + 1)
    emb = bd.offset_embodiment(work / "robot_ds" / "embodiment", work / "embodiment_offset",
                               cfg.offset)
    bad = bd.robot_store(work, "robot_offset", bd.TARGETS, cfg.robot_episodes, cfg.seed + 1,
                         embodiment=emb)
    build_s = time.perf_counter() - t0
    cache = work / "flow_cache"
    for store, runs, names in ((robot, work / "runs", [c[0] for c in CONFIGS]),
                               (bad, work / "runs_offset", CORRUPTED)):
        for name in names:
            log.info("mining %s (%s)", name, runs.name)
            run_config(store, pool, runs / slug(name), mine_config(name, cfg), cache)
    clean = score_runs(robot, pool, work / "runs", [c[0] for c in CONFIGS], cfg)
    corrupted = score_runs(bad, pool, work / "runs_offset", CORRUPTED, cfg)
    rnd = random_baseline(robot, pool, clean["recall + rank + rerank"]["mined"], cfg.seed,
                          work / "random")
    res = {"config": asdict(cfg), "build_s": build_s, "clean": clean, "corrupted": corrupted,
           "random": rnd,
           "pool": {"episodes": pool.n_episodes, "samples": pool.n_samples,
                    "frames": pool.n_frames,
                    "real_episodes": int(sum(t in _real_tasks(pool) for t in
                                             pool.column("task")))},
           "robot": {"episodes": robot.n_episodes, "frames": robot.n_frames,
                     "anchors": clean["recall"]["anchors"]}}
    res["peers"] = compare_peers(work, robot, cfg)
    if cfg.real:
        res["real"] = real_table(work / "real", cfg)
    res["total_s"] = time.perf_counter() - t0
    (work / "results.json").write_text(json.dumps(res, indent=1, default=str))
    return res


def _real_tasks(pool) -> set[str]:
    from simdex.synth import SKILLS

    return {t for t in pool.column("task") if t not in SKILLS}


def _prow(name: str, r: dict) -> dict:
    p = r["p"]
    return {"configuration": name, "p@1": p[1], "p@10": p[10], "p@100": p[100]}


TITLE = ("## Precision of each cascade stage, clean and corrupted retargeting "
         "(`simdex bench retrieval`)")
"""The section's heading in docs/benchmarks.md."""


def retrieval_markdown(res: dict, figures: bool = True) -> str:
    """The ``retrieval`` section of docs/benchmarks.md (and its figure) from the results."""
    from simdex.bench import table

    clean, bad, rnd = res["clean"], res["corrupted"], res["random"]
    c = res["config"]
    out = [TITLE, "",
           f"Pool: {res['pool']['episodes']:,} episodes ({res['pool']['samples']:,} samples, "
           f"{res['pool']['real_episodes']} real), {c['per_skill']} synthetic episodes per "
           f"skill, 14 skills, seed {c['seed']}, rendered video. Robot: {res['robot']['episodes']}"
           f" Shadow-hand episodes of {', '.join(bd.TARGETS)} (seed {c['seed'] + 1}), "
           f"{res['robot']['anchors']} anchors (stride {c['anchor_stride']}). "
           f"recall_k {c['recall_k']}, rerank_k {c['rerank_k']}; inputs built in "
           f"{res['build_s']:.0f} s, whole benchmark {res['total_s']:.0f} s.", "",
           "**Precision@k of the anchor's skill** (one candidate per source episode; a "
           "re-ranked list is its top 30 followed by Stage II places 31-100):", ""]
    rows = [_prow(n, r) | {"list length": r["list_len"], "mine s": r["wall_s"]}
            for n, r in clean.items()]
    rows.append(_prow("random sampling", rnd))
    out += [table(rows), "", f"**Mined subset per skill** (union of each anchor's top "
            f"{MINED_K}; 'other' = the 11 other skills and the real episodes):", ""]
    rows = [{"configuration": n, "samples": r["mined"]} | r["shares"] for n, r in clean.items()]
    rows.append({"configuration": "random sampling (equal count)", "samples": rnd["mined"]}
                | rnd["shares"])
    out += [table(rows), "", f"**Corrupted retargeting**: the robot store imported with a "
            f"wrong wrist-frame offset {list(c['offset'])} m on both wrist sites (the clips are "
            "unchanged, drawn from the true motion):", ""]
    rows = [{"configuration": n, "clean p@1": clean[n]["p"][1], "corrupted p@1": r["p"][1],
             "clean p@10": clean[n]["p"][10], "corrupted p@10": r["p"][10],
             "corrupted p@100": r["p"][100]} for n, r in bad.items()]
    out += [table(rows), ""]
    peers = res["peers"]
    out += [f"**Peers** on a smaller pool ({peers['pool_episodes']} episodes, "
            f"{peers['pool_samples']:,} samples; {peers['anchors']} anchors), same features "
            "(speed ratio: wall time over the pose-only cascade's):", ""]
    out += [table([{"method": r["method"], "p@1": r["p"][1], "p@10": r["p"][10],
                    "p@100": r["p"][100], "wall s": r["wall_s"], "x cascade time": r["ratio"]}
                   for r in peers["rows"]]), ""]
    if "real" in res:
        real = res["real"]
        out += [f"**Real episodes, leave one out**: {real['robot_episodes']} real episodes "
                f"retargeted onto the Shadow hand; {real['anchors']} anchors of the "
                f"{len(real['episodes'])} episodes whose task has another episode; top-1 "
                f"same-task rate (chance {real['chance']:.2f}):", ""]
        rows = [{"left-out episode": r["episode"], "task": r["task"]}
                | {n: r[n] for n in real["top1"]} for r in real["episodes"]]
        rows.append({"left-out episode": "all anchors", "task": ""} | real["top1"])
        out += [table(rows), ""]
    out += ["**Reading.**", "", *reading(res), ""]
    if figures:
        from simdex.bench.plots import FIGURES, precision_figure

        precision_figure({"clean": clean, "corrupted wrist offset": bad}, rnd["p"][1],
                         FIGURES / "retrieval_precision.png")
        out += ["![precision per stage](figures/retrieval_precision.png)", ""]
    return "\n".join(out)


def _cmp(a: float, b: float) -> str:
    return "raises" if b > a + 0.02 else "lowers" if b < a - 0.02 else "keeps about"


def reading(res: dict) -> list[str]:
    """Sentences that read the measured numbers (written from them, not by hand)."""
    cl, bad, rnd = res["clean"], res["corrupted"], res["random"]
    pr, pk, pf = (cl[f"pose: {n}"]["p"] for n in ("recall", "recall + rank",
                                                   "recall + rank + rerank"))
    lines = [
        f"- Language: language-only recall reaches p@1 {cl['language: recall']['p'][1]:.2f}; "
        "the synthetic instructions are drawn from each skill's own templates, so an "
        "instruction names its skill. The pose-only rows are the real test of motion retrieval.",
        f"- Stage II (pose only) {_cmp(pr[1], pk[1])} p@1 ({pr[1]:.2f} → {pk[1]:.2f}) and "
        f"{_cmp(pr[10], pk[10])} p@10 ({pr[10]:.2f} → {pk[10]:.2f}); random sampling is "
        f"{rnd['p'][1]:.2f}.",
        f"- Stage III on clean retargeting {_cmp(pk[1], pf[1])} p@1 ({pk[1]:.2f} → "
        f"{pf[1]:.2f}) and {_cmp(pk[10], pf[10])} p@10 ({pk[10]:.2f} → {pf[10]:.2f}).",
    ]
    if pf[1] <= pk[1] + 0.02:
        lines.append("  Here simdex does not show the paper's Stage III gain: the flow descriptor "
                     "of a skeleton rendering separates the 14 skills only weakly (clips of a "
                     "robot and a human doing the same skill differ in hand shape, camera path "
                     "and timing), so it has little to add to a top-30 that Stage II mostly got "
                     "right. The paper's clips are real video, where objects and hand "
                     "appearance carry the skill.")
    ll = cl["language: recall"]["list_len"]
    if ll < LIST_K:
        lines.append(f"- Language-only lists hold {ll:.0f} episodes on average: the language "
                     "list takes recall_k samples of the most similar instructions, which come "
                     "from few episodes, so its p@100 counts the missing places as misses.")
    bk, bf = bad["pose: recall + rank"]["p"], bad["pose: recall + rank + rerank"]["p"]
    lines.append(
        f"- With the wrong wrist offset, pose-only Stage II drops to p@1 {bk[1]:.2f} (clean "
        f"{pk[1]:.2f}); Stage III {_cmp(bk[1], bf[1])} it ({bk[1]:.2f} → {bf[1]:.2f}): "
        + ("the clips are drawn from the true motion, so flow recovers part of what the "
           "corrupted kinematics lost, though only among the 30 candidates Stage II kept."
           if bf[1] > bk[1] + 0.02 else "flow does not recover what the kinematics lost: it "
           "only re-orders the 30 candidates Stage II kept, few of which have the right skill "
           "once the kinematics are wrong, and it is a weak signal itself (above)."))
    peers = {r["method"]: r for r in res["peers"]["rows"]}
    ex = next(r for m, r in peers.items() if m.startswith("exhaustive"))
    dtw = next(r for m, r in peers.items() if m.startswith("subsequence"))
    lines.append(
        f"- Peers: on {res['peers']['pool_samples']:,} samples the exhaustive search takes "
        f"{ex['ratio']:.1f}x and subsequence DTW {dtw['ratio']:.1f}x the pose-only cascade's "
        f"time (p@1 {ex['p'][1]:.2f} and {dtw['p'][1]:.2f} against "
        f"{peers['simdex pose: recall + rank']['p'][1]:.2f}). Both are linear in the pool with a "
        "larger cost per sample (1,206 features per sample, or a 31-row alignment per "
        "trajectory frame, against recall's 30-D descriptor), while the cascade's Stage II only "
        "ever sees recall_k candidates; this pool is too small to show it"
        + (": the cascade's fixed costs (index, embeddings, run files) dominate its time."
           if min(ex["ratio"], dtw["ratio"]) < 3 else "."))
    if "real" in res:
        t = res["real"]["top1"]
        lines.append(
            f"- Real episodes: the first candidate comes from a same-task episode for "
            f"{t['recall + rank']:.2f} of the anchors with language and "
            f"{t['pose: recall + rank']:.2f} with pose alone (chance {res['real']['chance']:.2f}"
            f"); Stage III gives {t['recall + rank + rerank']:.2f} (few real episodes have "
            "video here; those without keep their Stage II place).")
        if "pose: recall + rank, aligned" in t:
            lines.append(
                f"- Aligned to each leave-one-out pool (`simdex robot align`), pose-only top-1 "
                f"is {t['pose: recall + rank, aligned']:.2f} (as is "
                f"{t['pose: recall + rank']:.2f}) and with language "
                f"{t['recall + rank, aligned']:.2f} (as is {t['recall + rank']:.2f}).")
    return lines


def register(sub) -> None:
    p = sub.add_parser("retrieval", help="precision@k per cascade stage, peers, real episodes")
    add_result_args(p, "out/bench/retrieval")
    p.add_argument("--per-skill", type=int, default=None, help="synthetic episodes per skill")
    p.add_argument("--robot-episodes", type=int, default=None,
                   help="robot demonstrations per target skill")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the generated data and sampling (default 0)")
    from simdex.bench.gripper import add_args

    add_args(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.gripper:
        from simdex.bench.gripper import publish, retrieval_markdown

        return publish(args, "retrieval-gripper", retrieval_markdown)
    cfg = QUICK if args.quick else RetrievalConfig()
    changes = {k: v for k, v in (("per_skill", args.per_skill),
                                 ("robot_episodes", args.robot_episodes)) if v is not None}
    cfg = replace(cfg, seed=args.seed, workers=args.workers, **changes)
    return run_and_publish(args, "retrieval", lambda: run_benchmark(args.work, cfg),
                           retrieval_markdown, load=load_results)
