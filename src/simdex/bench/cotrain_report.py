"""The section of docs/benchmarks.md that ``simdex bench cotrain`` writes (the haystack
design, :mod:`simdex.bench.cotrain_saving`): the saving with its interval, the ceiling it is
read against, mining efficiency, the declared RQ2 contrast, the sweep, and every cell.

It is rendered from ``results.json`` alone (the analysis is computed again from the cells), so
``--report-only`` renders a finished run again.
"""

from __future__ import annotations

import numpy as np

from simdex.bench import cotrain_design as cd
from simdex.bench import data as bd
from simdex.bench.cotrain_metric import GROUPS, HEADLINE
from simdex.bench.cotrain_saving import _config, analyse

TITLE = "## How much robot data does mining save? Haystack co-training (`simdex bench cotrain`)"


def _ci(v: list | tuple, mult: float = 1.0, fmt: str = "{:.3f}") -> str:
    m, lo, hi = v
    if not np.isfinite(lo):
        return fmt.format(m * mult)
    return f"{fmt.format(m * mult)} [{fmt.format(lo * mult)}, {fmt.format(hi * mult)}]"


def _x(v: float) -> str:
    return "> top scale" if not np.isfinite(v) else f"{v:.2f}×"


def _pct(g: dict) -> str:
    ep = (f"; with the test episodes [{100 * g['lo_ep']:+.1f}, {100 * g['hi_ep']:+.1f}]"
          if "lo_ep" in g else "")
    return (f"{100 * g['mean']:+.1f}% [{100 * g['lo']:+.1f}, {100 * g['hi']:+.1f}]{ep}"
            f" ({g['lower']}/{g['n']} draws lower)")


def markdown(res: dict, figures: bool = True) -> str:
    """The benchmark's section of docs/benchmarks.md."""
    cfg = res["config"]
    a = analyse(res["cells"], _config(cfg), res["scored_on"], _streams(res))
    w = res["world"]
    prof = res.get("profile", "default")
    lines = [TITLE, ""]
    if prof != "default":
        lines += [f"**This is the `{prof}` profile** (smaller world, fewer draws and shorter "
                  "training than the published design): its numbers check the pipeline, "
                  "they are not the benchmark's result.", ""]
    from simdex.synth.skills import CONFUSER_OF

    conf = ", ".join(f"{k} (of {v})" for k, v in CONFUSER_OF.items())
    two_way = a["test_episodes"] is not None
    over = (f"draws and the {a['test_episodes']} test episodes" if two_way else "draws")
    lines += [
        f"**World.** A synthetic pool of {w['pool_samples']:,} samples; each target skill "
        f"({', '.join(bd.TARGETS)}) is {100 * cfg['target_share']:g} % of the episodes, each "
        f"near-confuser {100 * cfg['confuser_share']:g} % ({conf}: the target's grip, place "
        "and orientation, another motion), the other 11 skills the rest. Of the "
        f"{w['eligible']:,} windows mining may return (a valid hand, not idle), "
        f"{100 * w['relevant']:.1f} % are of a target skill; random and ideal draw from "
        "those windows only.",
        f"**Robot.** Shadow-hand demos of the targets, base {cfg['base_episodes']} episodes "
        f"per skill at 1×, scales {', '.join(f'{s:g}×' for s in cfg['scales'])}; "
        f"{cfg['draws_small']} draws at ≤ 0.5×, {cfg['draws_large']} at ≥ 1× (draw d: its "
        "own demonstrations and training seed). Test stores: dev and final, "
        f"{cfg['test_episodes']} other episodes per skill each"
        + (f" (the final store's round {cfg['final_round']}: drawn afresh after round "
           f"{cfg['final_round'] - 1} was read)" if cfg.get("final_round") else "")
        + f"; this run scores the **{res['scored_on']}** store (phase `{res['phase']}`).",
        f"**Arms.** Robot only; + random, + mined (Stage I + II, the best of each anchor's "
        f"list round-robin), + ideal (for each mined sample a window of its anchor's own skill: "
        f"same count, same masking), at one human budget, {res['budget']:,} samples = "
        f"{cfg['budget_factor']:g}× the robot samples at 1× ({res['robot_1x']:,}), at every "
        f"scale; the sweep at {cfg['sweep_at']:g}× at human:robot "
        f"{', '.join(f'{r:g}' for r in cfg['ratios'])}; secondary: {cd.PROPORTIONAL} "
        f"({cfg['per_anchor']} per anchor).",
        f"**Score** (headline, lower is better): the mean of the normalised errors of the mean "
        f"of {cfg['k_samples']} samples on {cfg['eval_samples']} test windows: wrist "
        "translation, wrist rotation, fingertips (each divided by the test data's spread for "
        "the group) and the wrist-position trajectory over the chunk. 42-D and 88-D MSE "
        "(x1e3) are secondary columns.",
        "", "**The saving** (robot data robot only needs to match each arm at "
        f"{cfg['sweep_at']:g}×, log-scale interpolation, 95 % bootstrap over {over}"
        + ("; the interval over the draws alone beside it" if two_way else "") + "):", "",
        "| arm | saving S | " + ("over the draws only | " if two_way else "")
        + "mining efficiency (S − 1)/(S_ideal − 1) |",
        "|---|---|" + ("---|" if two_way else "") + "---|"]
    sav = a["savings"]
    for arm, s in sav.items():
        eff = (f"{s['efficiency']:.2f} [{s['eff_lo']:.2f}, {s['eff_hi']:.2f}]"
               if "efficiency" in s and np.isfinite(s["efficiency"]) else "—")
        alone = f"[{_x(s['lo_draws'])}, {_x(s['hi_draws'])}] | " if two_way else ""
        lines.append(f"| {arm} | {_x(s['S'])} [{_x(s['lo'])}, {_x(s['hi'])}] | {alone}{eff} |")
    lines += ["", "**Reading.**", ""] + checks(res, a) + reading(res, a) + stores(res, a) + [""]
    hs = a["sweep"]["human samples"]
    lines += [f"**Human:robot sweep at {cfg['sweep_at']:g}×** (headline, mean [95 % t]; "
              "human samples per cell, mean over draws, in brackets: fewer than the ratio "
              "asks where the anchors' lists unite to fewer distinct windows):", "",
              "| arm | " + " | ".join(f"{r:g}:1 ({hs[f'{r:g}']:,.0f})" for r in cfg["ratios"])
              + " |",
              "|---|" + "---|" * len(cfg["ratios"])]
    for arm in cd.HUMAN_ARMS:
        lines.append(f"| {arm} | " + " | ".join(_ci(a["sweep"][arm][f"{r:g}"])
                                                for r in cfg["ratios"]) + " |")
    lines.append(f"| robot only (no human) | {_ci(a['sweep']['robot only']['0'])} |"
                 + " |" * (len(cfg["ratios"]) - 1))
    lines += ["", "**Mining quality** at the fixed budget (mean over draws):", "",
              "| scale | human samples | mined precision (anchor's own skill) | mined: any "
              "target | random: any target | ideal precision |", "|---|---|---|---|---|---|"]
    for s, q in a["mining"].items():
        lines.append(f"| {float(s):g}× | {q['count']:,.0f} | {q['precision']:.3f} | "
                     f"{q['mined_relevant']:.3f} | {q['random_relevant']:.3f} | "
                     f"{q['ideal_precision']:.3f} |")
    lines += ["", "**Every cell** (mean over draws; headline with 95 % t-interval):", "",
              "| scale | arm | budget | draws | headline | wrist trans. | wrist rot. | "
              "fingertips | trajectory | held state (headline) | 42-D MSE x1e3 | 88-D MSE "
              "x1e3 | kept step |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in a["table"]:
        lines.append(
            f"| {r['scale']:g}× | {r['arm']} | {r['tag']} | {r['draws']} | {_ci(r[HEADLINE])} | "
            f"{r['wrist_trans']:.3f} | {r['wrist_rot']:.3f} | {r['tips']:.3f} | "
            f"{r['traj']:.3f} | {r[f'hold_{HEADLINE}']:.3f} | {1e3 * r['mse_mean_shared']:.3f} "
            f"| {1e3 * r['mse_mean_all']:.3f} | {r['steps']:.0f} |")
    lines += ["", "**Paired gains** per draw ((base − arm)/base, mean [95 % t-interval over "
              "draws]" + ("; then the 95 % bootstrap interval over draws and test episodes"
                          if two_way else "") + "; positive = lower error):", "",
              "| scale | + mined vs + random | + mined vs robot only | + random vs robot only |"
              " + ideal vs robot only |", "|---|---|---|---|---|"]
    for s, g in a["gains"].items():
        lines.append(f"| {float(s):g}× | {_pct(g['+ mined vs + random'])} | "
                     f"{_pct(g['+ mined vs robot only'])} | {_pct(g['+ random vs robot only'])}"
                     f" | {_pct(g['+ ideal vs robot only'])} |")
    fz = res["frozen"]
    lines += ["", f"**Frozen settings** (digest `{fz['digest']}`, in `results.json`); RQ2 "
              f"declared before the run: {fz['rq2_declared']['contrast']} "
              f"({fz['rq2_declared']['gain']}; {fz['rq2_declared']['interval']}). Every "
              "setting was chosen on the dev store; the final store is built and opened only "
              "in the final phase (test: `tests/test_cotrain_saving.py`).", "",
              _times(res) + _time_target(res)]
    if res.get("g1"):
        from simdex.bench.cotrain import CotrainConfig, _g1_md

        oc = CotrainConfig()
        g1 = _g1_md(res["g1"], oc.batch_size, oc.g1_per_anchor)
        g1[0] = g1[0].replace("**Real robot (G1 + Inspire)**",
                              "**Check: real human data does not hurt (G1 + Inspire; the real "
                              f"EgoDex pool behind it has {res['g1']['pool_episodes']} usable "
                              "episodes)**")
        lines += [""] + g1
    return "\n".join(lines)


def checks(res: dict, a: dict) -> list[str]:
    """What the numbers can bear: human budgets the mined lists did not reach, cells the step
    cap ended, cells no better than holding the state."""
    cfg, out = res["config"], []
    short = [(float(s), q["count"]) for s, q in a["mining"].items()
             if q["count"] < 0.95 * res["budget"]]
    if short:
        out.append("- Budget not reached: the anchors' mined lists united to fewer distinct "
                   "windows than the fixed budget of " + f"{res['budget']:,} at "
                   + ", ".join(f"{s:g}× ({c:,.0f})" for s, c in short)
                   + "; random and ideal take the same count, so the arms stay equal in size.")
    cells = res["cells"]
    capped = sum(not c.get("stopped_early") for c in cells)
    if capped:
        out.append(f"- Step cap: {capped} of {len(cells)} cells ended at the cap of "
                   f"{cfg['max_steps']:,} steps, not by early stopping: not trained to "
                   "convergence, so their errors overstate what the data allow.")
    which = res["scored_on"]
    worse = sum(c["scores"][which][HEADLINE] >= c["scores"][which][f"hold_{HEADLINE}"]
                for c in cells)
    if worse:
        out.append(f"- Held state: {worse} of {len(cells)} cells score no better than holding "
                   "the state (pose held, wrists still) on the headline; gains between arms "
                   "there compare policies a trivial predictor beats.")
    return out


def stores(res: dict, a: dict) -> list[str]:
    """A final-phase run's savings read on the dev store too (the same models). Where the
    intervals resample the draws only, the two stores' disagreement is the part of the
    uncertainty they leave out; where they resample the test episodes too, it is a check that
    they cover it."""
    if res["scored_on"] != "final" or not all("dev" in c["scores"] for c in res["cells"]):
        return []
    dev = analyse(res["cells"], _config(res["config"]), "dev", _streams(res))["savings"]

    def both(arm: str) -> str:
        f, d = a["savings"][arm], dev[arm]
        return (f"{arm} {_x(f['S'])} [{_x(f['lo'])}, {_x(f['hi'])}] on the final store, "
                f"{_x(d['S'])} [{_x(d['lo'])}, {_x(d['hi'])}] on the dev store")

    n = res["config"]["test_episodes"]
    agree = all(max(a["savings"][k]["lo"], dev[k]["lo"]) <= min(a["savings"][k]["hi"],
                                                                 dev[k]["hi"])
                for k in cd.HUMAN_ARMS)
    two_way = a["test_episodes"] is not None
    what = ("draws and the test episodes" if two_way else
            "training draws, not the test episodes")
    verdict = (": the stores' intervals overlap for every arm." if agree else
               ": for at least one arm the stores' intervals do not overlap, so the choice of "
               "test episodes moves the saving by more than the intervals say, and a reading "
               "of this run holds for these test episodes only.")
    return ["- The two test stores, the same models: " + "; ".join(both(k) for k in
            cd.HUMAN_ARMS) + f". Each store holds {n} episodes per skill, and the intervals "
            f"resample the {what}" + verdict]


def _streams(res: dict) -> dict:
    """``results.json``'s streams (the first form of 2026-12-22 kept each draw's budgets
    beside its sizes, not under ``tags``)."""
    sizes = ("robot_samples", "anchors")
    return {k: v if "tags" in v else {**{s: v[s] for s in sizes},
                                      "tags": {t: i for t, i in v.items() if t not in sizes}}
            for k, v in res["streams"].items()}


def reading(res: dict, a: dict) -> list[str]:
    """The target wording: S_ideal and what limits it, efficiency, S_mined against 1, RQ2."""
    cfg = res["config"]
    sav = a["savings"]
    si, sm, sr = sav["+ ideal"], sav["+ mined"], sav["+ random"]
    out = [f"- Ideal arm: S_ideal = {_x(si['S'])} [{_x(si['lo'])}, {_x(si['hi'])}] "
           f"({si['n_low']} draws at ≤ {cfg['sweep_at']:g}×, {si['n_high']} above)."]
    if not si["S"] >= 3:
        lim = a["limits"]

        def closed(v: dict) -> str:  # a share only where robot only's own gap is real
            gap = v["robot_at"] - v["robot_top"]
            if not gap > 0.01 * abs(v["robot_at"]):
                return (f"no gap to close (robot only {v['robot_at']:.3f} at "
                        f"{cfg['sweep_at']:g}×, {v['robot_top']:.3f} at the top scale)")
            return f"{100 * v['closed']:.0f} %"

        parts = [f"{g} {closed(v)}" for g, v in lim.items() if g in GROUPS]
        out.append("- S_ideal < 3×. What limits it, measured: the share of robot only's gap "
                   f"between {cfg['sweep_at']:g}× and {max(cfg['scales']):g}× that the ideal "
                   f"stream closes at {cfg['sweep_at']:g}×, per error group: "
                   + "; ".join(parts) + f"; 88-D MSE {closed(lim['mse_mean_all'])}"
                   " (the 46 robot dims no human row supervises). The groups it closes least "
                   "are the part of the held-out error no 42-D human stream reduces here.")
    eff = sm.get("efficiency", float("nan"))
    reff = sr.get("efficiency", float("nan"))
    if np.isfinite(eff):
        ok = "target ≥ 0.7: met" if eff >= 0.7 else "target ≥ 0.7: not met"
        out.append(f"- Mining efficiency (S_mined − 1)/(S_ideal − 1) = {eff:.2f} "
                   f"[{sm['eff_lo']:.2f}, {sm['eff_hi']:.2f}] ({ok}); random's "
                   f"{reff:.2f} [{sr['eff_lo']:.2f}, {sr['eff_hi']:.2f}].")
    elif not np.isfinite(si["S"]):
        # S_ideal is beyond the top scale, so it is at least top / at: efficiency is at most
        top = max(cfg["scales"]) / cfg["sweep_at"]
        bound = (sm["S"] - 1.0) / (top - 1.0) if np.isfinite(sm["S"]) else float("nan")
        met = "not met" if bound < 0.7 else "not shown"
        out.append(f"- Mining efficiency (S_mined − 1)/(S_ideal − 1) is at most {bound:.2f} "
                   f"(target ≥ 0.7: {met}): the ideal arm's saving lies beyond the top scale "
                   f"(robot only does not reach + ideal's error by {max(cfg['scales']):g}×), "
                   f"so S_ideal ≥ {top:g}× and the ratio of the point estimates has only "
                   f"this bound; random's {(sr['S'] - 1.0) / (top - 1.0):.2f} on the same "
                   "bound.")
    else:
        out.append("- Mining efficiency is undefined: the ideal arm saves nothing measurable "
                   f"(S_ideal = {_x(si['S'])}).")
    if np.isfinite(eff) and not si["lo"] > 1:
        out.append(f"  The ratio is ill-conditioned here: S_ideal's interval reaches "
                   f"{_x(si['lo'])}, so its denominator S_ideal − 1 can be 0 or negative; read "
                   "the savings themselves, not their ratio.")
    top = max(cfg["scales"]) / cfg["sweep_at"]
    low = (eff < 0.7 if np.isfinite(eff) else
           not np.isfinite(si["S"]) and np.isfinite(sm["S"]) and (sm["S"] - 1) / (top - 1) < 0.7)
    if low:
        q = a["mining"][str(cfg["sweep_at"])]
        out.append(f"  Measured reason: at {cfg['sweep_at']:g}× mined precision is "
                   f"{q['precision']:.2f} (the ideal stream's 1.00; random's relevant share "
                   f"{q['random_relevant']:.2f}), so {100 * (1 - q['precision']):.0f} % of the "
                   "mined windows are of another skill.")
    excl = ("excludes 1: + mined saves robot data" if sm["lo"] > 1 else
            f"lies below 1: + mined does worse than robot only at {cfg['sweep_at']:g}×"
            if sm["hi"] < 1 else "does not exclude 1")
    out.append(f"- S_mined against robot only = {_x(sm['S'])} [{_x(sm['lo'])}, {_x(sm['hi'])}]"
               f": its interval {excl}. S_random = {_x(sr['S'])} [{_x(sr['lo'])}, "
               f"{_x(sr['hi'])}].")
    g = a["gains"][str(cfg["sweep_at"])]["+ mined vs + random"]
    out.append(f"- Mined against random at {cfg['sweep_at']:g}×, paired: {_pct(g)}.")
    r = a["rq2"]
    out.append(f"- RQ2, as declared: the gain of + mined over robot only at ≤ {cfg['rq2_low']:g}× "
               f"({100 * r['low']:+.1f}%) less that at ≥ {cfg['rq2_high']:g}× "
               f"({100 * r['high']:+.1f}%) = {100 * r['diff']:+.1f} points "
               f"[{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}] (draws {r['n'][0]} / {r['n'][1]})"
               + ("; the interval excludes 0" if r["lo"] > 0 or r["hi"] < 0
                  else "; the interval includes 0")
               + (f"; over the draws and the test episodes [{100 * r['lo_ep']:+.1f}, "
                  f"{100 * r['hi_ep']:+.1f}], which "
                  + ("excludes 0." if r["lo_ep"] > 0 or r["hi_ep"] < 0 else "includes 0.")
                  if "lo_ep" in r else "."))
    return out


TIME_TARGET_MIN = {"default": 150, "quick": 15}


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _phase_times(r: dict, n_cells: int) -> str:
    return (f"inputs {r['prep_s']:.0f} s; cells {r['train_wall_s']:.0f} s of wall time "
            f"({r['trained']} trained in it, {n_cells - r['trained']} from the cache; worker "
            f"time {r['cell_s']:.0f} s); {r['total_s'] / 60:.1f} min; load average at the end "
            f"{r['load_avg']:.1f} on {_cores()} cores")


def _dev_phase(res: dict) -> dict | None:
    """The dev phase's record behind a final-phase run (``results.json``'s ``dev_run``), or
    None where the run timed itself (a dev run, or a final run with no dev record)."""
    return res.get("dev_run") if res.get("phase") == "final" else None


def _times(res: dict) -> str:
    """The run's time: the final phase of a published run follows the dev phase that trained
    its models, so both are given."""
    dev = _dev_phase(res)
    if dev is None:
        return f"Times: {_phase_times(res, len(res['cells']))}."
    what = ("the world, every model, the dev scores" if dev["trained"] == dev["cells"] else
            f"the dev scores; {dev['cells'] - dev['trained']} of its {dev['cells']} models "
            "trained by an earlier invocation")
    return (f"Times: the dev phase ({what}): "
            f"{_phase_times(dev, dev['cells'])}. This final phase (the same models scored on "
            f"the final store): {_phase_times(res, len(res['cells']))}. Together "
            f"{(dev['total_s'] + res['total_s']) / 60:.1f} min.")


def _time_target(res: dict) -> str:
    """The profile's time target against this run: the dev phase that trained every cell
    in one invocation (a run resumed from its cache is not a measure of it), plus the final
    phase's scoring where this is the final phase."""
    cap = TIME_TARGET_MIN.get(res.get("profile", ""))
    if cap is None:
        return ""
    dev = _dev_phase(res) or res
    if dev["trained"] < len(res["cells"]):
        # unmeasured is not met: the standing table keeps the row, read as not shown
        return (f"\n\nRun time from scratch: not measured by this run, "
                f"{len(res['cells']) - dev['trained']} of whose {len(res['cells'])} models an "
                f"earlier invocation trained (target ≤ {cap} min: not met, not measured).")
    total = dev["total_s"] + (res["total_s"] if dev is not res else 0.0)
    met = "met" if total / 60 <= cap else "not met"
    return (f"\n\nRun time from scratch{' (dev phase + final phase)' if dev is not res else ''}: "
            f"{total / 60:.1f} min (target ≤ {cap} min: {met}).")
