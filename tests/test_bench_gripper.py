"""The gripper benchmark's sections read their numbers off the results (no run here: the
measurement itself is ``simdex bench robustness --gripper``, docs/benchmarks.md)."""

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
