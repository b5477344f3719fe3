"""The run report of a real run (real G1 anchors, the real EgoDex pool), checked in Chromium."""

from __future__ import annotations

import base64
import filecmp
import json
import re
import shutil
import subprocess
import time
import urllib.request
from contextlib import ExitStack
from pathlib import Path

import cv2
import numpy as np
import pytest

from simdex.cascade.mine import MineConfig, mine, sample_random
from simdex.cascade.run import Run
from simdex.cli import main
from simdex.errors import SimdexError
from simdex.report.page import choose_anchors, write_report
from simdex.store import write_sealed

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
VIEWPORT = (1366, 900)  # a laptop screen


@pytest.fixture(scope="module")
def run_dir(g1_store, real_pool, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report_run") / "run"
    mine(g1_store, real_pool, out, MineConfig(anchor_stride=100, batch=128))
    return out


@pytest.fixture(scope="module")
def report(run_dir, tmp_path_factory) -> Path:
    return write_report(run_dir, tmp_path_factory.mktemp("report") / "report")


def _img_srcs(html: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', html)


# ---------------------------------------------------------------------------------------------
# Chromium over the DevTools protocol.


class Browser:
    """Headless Chromium driven over the DevTools protocol (a websocket per page)."""

    def __init__(self, profile: Path):
        if not Path(CHROMIUM).exists():
            pytest.fail("no chromium: the report test needs Debian's (apt-get install chromium)")
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--no-first-run", f"--user-data-dir={profile}", "--remote-debugging-port=0",
             f"--window-size={VIEWPORT[0]},{VIEWPORT[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        for _ in range(300):
            if port_file.exists() and port_file.read_text().strip():
                break
            time.sleep(0.05)
        else:
            self.proc.kill()
            pytest.fail(f"chromium did not start: no {port_file}")
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        from websockets.sync.client import connect

        self.stack = ExitStack()
        self.stack.callback(self._stop)
        self.ws = self.stack.enter_context(
            connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10))
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, timeout: float = 30.0, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.next_id:
                assert "error" not in msg, msg
                return msg["result"]
            self.events.append(msg)

    def wait_for(self, method: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == method for e in self.events):
            self.events.append(json.loads(self.ws.recv(
                timeout=max(0.1, deadline - time.monotonic()))))

    def errors(self) -> list[str]:
        """Console errors, uncaught exceptions and failed loads seen so far."""
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"]))
            elif m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert"):
                out.append(json.dumps(p["args"]))
            elif m == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"]["text"])
            elif m == "Network.loadingFailed":
                out.append(f"load failed: {p.get('errorText')}")
        return out

    def _stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)

    def close(self) -> None:
        self.stack.close()


def load_page(index: Path, profile: Path, shots: dict[str, Path]) -> tuple[list, list[str]]:
    """Open ``index`` in Chromium; per image (src, complete, naturalWidth), errors; screenshots.

    ``shots`` maps an element id ("" for the top of the page) to the PNG to save of the
    viewport scrolled to it.
    """
    b = Browser(profile)
    try:
        for domain in ("Page", "Runtime", "Log", "Network"):
            b.call(f"{domain}.enable")
        b.call("Emulation.setDeviceMetricsOverride", width=VIEWPORT[0], height=VIEWPORT[1],
               deviceScaleFactor=1, mobile=False)
        b.call("Page.navigate", url=index.resolve().as_uri())
        b.wait_for("Page.loadEventFired")
        imgs = b.call("Runtime.evaluate", returnByValue=True, expression=(
            "Array.from(document.images).map(i => [i.getAttribute('src'), i.complete,"
            " i.naturalWidth])"))["result"]["value"]
        for target, path in shots.items():
            b.call("Runtime.evaluate", expression=(
                f"document.getElementById('{target}').scrollIntoView()" if target
                else "window.scrollTo(0, 0)"))
            time.sleep(0.2)
            shot = b.call("Page.captureScreenshot", format="png")
            path.write_bytes(base64.b64decode(shot["data"]))
        return imgs, b.errors()
    finally:
        b.close()


# ---------------------------------------------------------------------------------------------
# Tests.


def test_page_loads_in_chromium(report, tmp_path):
    shots = {"": tmp_path / "top.png", "anchor-0": tmp_path / "anchor.png",
             "composition": tmp_path / "composition.png"}
    imgs, errors = load_page(report, tmp_path / "profile", shots)
    srcs = _img_srcs(report.read_text())
    assert [i[0] for i in imgs] == srcs and len(srcs) >= 8
    bad = [i for i in imgs if not (i[1] and i[2] > 0)]
    assert not bad, f"images that did not load: {bad}"
    assert errors == [], errors
    for path in shots.values():
        img = cv2.imread(str(path))
        assert img.shape[:2] == (VIEWPORT[1], VIEWPORT[0])
        assert img.std() > 20  # text and figures, not a blank page
    # the anchor screenshot shows a figure: it holds many non-white, non-grey pixels
    anchor = cv2.imread(str(shots["anchor-0"])).astype(int)
    colour = np.abs(anchor - anchor.mean(axis=2, keepdims=True)).max(axis=2) > 40
    assert colour.mean() > 0.001


def test_page_contents(report, run_dir, g1_store, real_pool):
    html = report.read_text()
    run = Run.open(run_dir)
    for sid in ("summary", "anchors", "composition", "scores", "skipped"):
        assert f'<section id="{sid}">' in html
    # every image is a local PNG next to index.html; nothing is fetched from elsewhere
    for src in _img_srcs(html):
        assert "/" not in src and (report.parent / src).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r"(src|href)=\"(https?:)?//", html) and "<script" not in html
    # (a thumbnail of the every-anchor section is written once, shown for each anchor choosing it)
    assert sorted(p.name for p in report.parent.glob("*.png")) == sorted(set(_img_srcs(html)))
    # summary: counts and the per-stage table
    assert f"{run.info['counts']['anchors']:,}" in html
    for stage in ("index", "recall", "rank", "rerank"):
        assert f"<tr><td>{stage}</td><td>{run.info['time_s'][stage]:.2f}</td>" in html
    # default anchors: 3 for the one robot task, from distinct episodes with video
    shown = re.findall(r'<h3 id="anchor-\d+">Anchor \d+: robot episode (\d+), frame (\d+)', html)
    assert len(shown) == 3 and len({e for e, _ in shown}) == 3
    assert all(g1_store.column("has_video")[int(e)] for e, _ in shown)
    # each anchor: its motion figure, its own video strip and one row per stage's top
    for k in range(3):
        assert f"fig-anchor{k:02d}-motion.png" in html
        assert f"fig-anchor{k:02d}-video-anchor.png" in html
    assert html.count("<td>rerank top</td>") == 3 and html.count("<td>recall top</td>") == 3
    # composition: mined samples per human task add up to the mined subset
    mined = run.mined.column("task").to_pylist()
    for task in set(mined):
        assert f"<td>{task}</td><td>{mined.count(task):,}</td>" in html.replace("&amp;", "&")
    assert f"{len(mined):,} mined samples" in html
    # skipped inputs: the stores' error lists (empty here) and the run's flagged videos
    assert f"pool (errors.parquet): {real_pool.errors.num_rows}" in html
    assert f"robot store (errors.parquet): {g1_store.errors.num_rows}" in html


def test_cli_same_bytes_and_no_stale_figures(report, run_dir, tmp_path, capsys):
    # the CLI into a copy of the 3-anchor report: the figures of anchors 2 and 3 go
    out = tmp_path / "cli"
    shutil.copytree(report.parent, out)
    assert main(["report", str(run_dir), "--out", str(out), "--anchors", "1"]) == 0
    assert capsys.readouterr().out.strip() == str(out / "index.html")
    assert (out / "fig-anchor00-motion.png").exists()
    assert not (out / "fig-anchor01-motion.png").exists()
    assert sorted(p.name for p in out.glob("*.png")) == sorted(
        set(_img_srcs((out / "index.html").read_text())))
    # the same report written afresh: the same files, byte for byte
    again = write_report(run_dir, tmp_path / "again", anchors=1).parent
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    _, mismatch, errors = filecmp.cmpfiles(out, again, names, shallow=False)
    assert mismatch == [] and errors == []


def test_choose_anchors(run_dir, g1_store):
    cand = {c: Run.open(run_dir).candidates.column(c).to_numpy()
            for c in ("anchor_episode", "anchor_frame")}
    video = g1_store.column("has_video")
    five = choose_anchors(cand, g1_store, 5)
    assert len(five) == 5 and all(video[e] for e, _ in five)
    assert choose_anchors(cand, g1_store, None, per_task=2) == five[:2]
    pick = [(int(cand["anchor_episode"][-1]), int(cand["anchor_frame"][-1]))]
    assert choose_anchors(cand, g1_store, pick) == pick
    with pytest.raises(SimdexError, match="not anchors of this run"):
        choose_anchors(cand, g1_store, [(0, 7)])


def test_unreadable_videos_are_listed_not_fatal(run_dir, real_pool, tmp_path):
    """A pool whose videos are broken: the report says so for each, and still loads."""
    pool = tmp_path / "pool"
    shutil.copytree(real_pool.path, pool)
    root = tmp_path / "videos"
    for rel in real_pool.column("video"):
        if rel:
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(b"not a video")
    manifest = json.loads((pool / "manifest.json").read_text())
    manifest["source_root"] = str(root)
    write_sealed(pool / "manifest.json", manifest)  # a pool moved away from its videos
    index = write_report(run_dir, tmp_path / "rep", anchors=1, pool=pool)
    html = index.read_text()
    listed = re.search(r"videos this report could not read: (\d+)", html)
    assert listed and int(listed.group(1)) >= 1 and "video unreadable" in html
    assert str(root) in html
    imgs, errors = load_page(index, tmp_path / "profile", {})
    assert all(i[1] and i[2] > 0 for i in imgs) and errors == []


def test_random_run_report(real_pool, tmp_path):
    sample_random(real_pool, 40, 0, tmp_path / "random")
    html = write_report(tmp_path / "random", tmp_path / "rep").read_text()
    assert "Not a mining run" in html and "pool (errors.parquet)" in html


def test_recall_only_run(g1_store, real_pool, tmp_path):
    """Only the stages that ran are shown: a recall-only run has no rank/rerank columns."""
    mine(g1_store, real_pool, tmp_path / "run", MineConfig(stages=("recall",), anchor_stride=300))
    html = write_report(tmp_path / "run", tmp_path / "rep", anchors=1).read_text()
    assert "<td>recall top</td>" in html and "rank top" not in html
    assert "<th>recall rank / score</th>" in html and "rerank rank" not in html
    assert "<tr><td>recall</td>" in html and "<tr><td>rank</td>" not in html
