"""The gripper benchmark's sections read their numbers off the results (the
measurement itself is ``simdex bench robustness --gripper``, docs/benchmarks.md), and the fit
it measures recovers an injected offset on the quick inputs."""

from __future__ import annotations

import argparse

from simdex.bench.gripper import (
    VARIANTS,
    default_variant,
    retrieval_markdown,
    robustness_markdown,
)


def _results(aligned_offset_p10: float) -> dict:
    def fit(off):
        h = {"offset": list(off), "rotation": [0.0, 0.0, 0.1], "scale": 1.0}
        return {"hands": {"left": h, "right": h}}

    rows = []
    for name, inj, p_al in (("clean", (0.0, 0.0, 0.0), 0.4),
                            ("offset 8 cm x", (0.08, 0.0, 0.0), aligned_offset_p10)):
        for v in VARIANTS:
            p10 = {"as is": 0.1, default_variant(): p_al}.get(v, 0.3)
            rows.append({"corruption": name, "family": "offset", "variant": v,
                         "p": {1: p10, 10: p10}, "anchors": 12, "mine_s": 1.0,
                         "injected": {"offset": list(inj)},
                         "fit": None if v == "as is" else fit((0.05 - inj[0], 0.0, 0.0))})
    return {"config": {"per_skill": 30, "anchor_stride": 10, "recall_k": 1000, "quick": False},
            "rows": rows, "chance": 0.07, "pool": {"episodes": 420, "samples": 50_000},
            "robot": {"episodes": 12, "frames": 2400, "anchors": 12}, "total_s": 60.0}


def test_target_is_read_off_the_numbers():
    ok = robustness_markdown(_results(0.38))
    assert "(offset 8 cm x), 0.95 of its clean p@10 0.40: target ≥ 0.9 × clean met" in ok
    assert "| offset 8 cm x | 0.0, 5.7, 1.00 |" in ok  # the fit moved by −e: recovered
    bad = robustness_markdown(_results(0.3))
    assert "target ≥ 0.9 × clean not met" in bad
    text = retrieval_markdown(_results(0.38))
    assert "at p@10 0.40, 5.7x chance" in text and "as is, p@10 0.10" in text
    assert f"| gripper, {default_variant()} (robot align's) | 0.4 | 0.4 |" in text


def test_flag_is_on_both_benchmarks():
    from simdex.bench import retrieval, robustness

    for mod in (retrieval, robustness):
        p = argparse.ArgumentParser()
        mod.register(p.add_subparsers())
        args = p.parse_args([mod.__name__.rsplit(".", 1)[1], "--gripper", "--quick"])
        assert args.gripper and args.quick


def test_a_grippers_fit_recovers_an_injected_offset_exactly(tmp_path):
    # the bench's quick inputs (synthetic pool, ALOHA by whole-chain IK); a start at the named
    # wrist site once made the 8 cm z offset settle 25 mm off, in another basin
    import numpy as np

    from simdex.bench import gripper as g
    from simdex.bench.robustness import CORRUPTIONS, _slug, corrupt_store
    from simdex.robot.align import fit_alignment

    pool, clean = g.inputs(tmp_path, g.QUICK)
    settings = g._settings(default_variant(), 0)
    base = fit_alignment(clean, pool, settings)
    for c in (c for c in CORRUPTIONS if c.name in ("offset 8 cm z", "offset 6.7 cm x-y")):
        fit = fit_alignment(corrupt_store(clean, tmp_path / _slug(c.name), c), pool, settings)
        for h in ("left", "right"):
            moved = np.subtract(fit.hands[h].offset, base.hands[h].offset)
            assert np.abs(moved + np.asarray(c.offset)).max() < 1e-3, (c.name, h, moved)
