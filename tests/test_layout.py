"""The package's layering rules (docs/design.md), read from the import statements themselves."""

from __future__ import annotations

import ast
from pathlib import Path

import simdex

PKG = Path(simdex.__file__).parent
STAGES = ("pose_scan", "pose_index", "index_cache", "recall", "ranking", "flow", "rerank")
RUN_LAYER = ("simdex.cascade.mine", "simdex.cascade.mine_ray", "simdex.cascade.run",
             "simdex.engines")


def imports(path: Path) -> set[str]:
    """Every ``simdex`` module a file imports, at load time or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import"
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m == "simdex" or m.startswith("simdex.")}


def test_stage_modules_never_import_the_run_or_engine_layers():
    for stage in STAGES:
        path = PKG / "cascade" / f"{stage}.py"
        bad = {m for m in imports(path) if m.startswith(RUN_LAYER)}
        assert not bad, f"cascade/{stage}.py imports {sorted(bad)}"


def test_stages_import_only_earlier_stages():
    for i, stage in enumerate(STAGES):
        deps = {m.rsplit(".", 1)[1] for m in imports(PKG / "cascade" / f"{stage}.py")
                if m.startswith("simdex.cascade.")}
        assert deps <= set(STAGES[:i]), f"cascade/{stage}.py imports later stages {deps}"


def test_bench_retrieval_peers_real_form_no_circle():
    shared = {"simdex.bench.retrieval", "simdex.bench.peers", "simdex.bench.real"}
    for name in ("peers", "real"):
        got = imports(PKG / "bench" / f"{name}.py") & shared
        assert not got, f"bench/{name}.py imports {sorted(got)}"
    assert "simdex.bench.runs" in imports(PKG / "bench" / "retrieval.py")


def test_old_top_level_module_paths_are_gone():
    old = ("mine", "mine_ray", "recall", "pose_index", "ranking", "rerank", "rerank_stage",
           "manifest", "engine", "engine_ray", "report_plots")
    assert not [m for m in old if (PKG / f"{m}.py").exists()]
    for path in PKG.rglob("*.py"):
        stale = {m for m in imports(path) if m.removeprefix("simdex.") in old}
        assert not stale, f"{path} imports {sorted(stale)}"
