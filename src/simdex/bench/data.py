"""Inputs and scores shared by the retrieval and co-training benchmarks.

- :func:`human_pool`: synthetic EgoDex episodes of every skill (HDF5 + rendered mp4) plus the
  bundled real episodes, built into a pool store;
- :func:`robot_store`: Shadow-hand demonstrations of the target skills (``synth_robot``, with
  head-camera clips), imported into a robot store;
- :func:`robot_truth`: each robot-store episode's true skill (from ``simdex_synth.json``);
- :func:`stage_lists` and :func:`precision_at`: per-anchor candidate lists of a run and the
  share of the anchor's skill among the first ``k``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from simdex.store import Store

TARGETS = ("press_trigger", "flick", "pick_and_place")
"""Analogues of the paper's Drill, Flick Wheel and Pick & Place."""
REAL = Path(__file__).resolve().parents[3] / "data" / "egodex_sample"


def _write_skills(task: tuple[str, tuple[str, ...], int, int, tuple[int, int], bool]) -> int:
    """One unit of work: ``per_skill`` episodes of each of ``skills`` (picklable)."""
    from simdex.synth import SynthConfig, write_egodex

    out, skills, per_skill, seed, frames, video = task
    cfg = SynthConfig(seed=seed, skills=skills, episodes=per_skill * len(skills), frames=frames,
                      video=video)
    return len(write_egodex(out, cfg))


def write_human(root: Path, per_skill: int, seed: int, frames: tuple[int, int],
                workers: int = 2, real: bool = True, video: bool = True) -> Path:
    """Synthetic episodes of all skills under ``root/synth`` and the real ones under ``root/real``.

    An episode depends only on (seed, skill, number), so splitting the skills among workers
    does not change any file.
    """
    from simdex.engines.local import LocalEngine
    from simdex.synth import SKILLS

    names = tuple(SKILLS)
    groups = [names[i::workers] for i in range(workers)]
    marker = root / ".done.json"
    settings = {"per_skill": per_skill, "seed": seed, "frames": list(frames), "real": real,
                "video": video}
    if marker.exists() and json.loads(marker.read_text()) == settings:
        return root
    shutil.rmtree(root, ignore_errors=True)
    LocalEngine(workers).map(_write_skills, [(str(root / "synth"), g, per_skill, seed, frames,
                                              video) for g in groups if g])
    if real:
        shutil.copytree(REAL, root / "real", ignore=shutil.ignore_patterns("*.md"))
    marker.write_text(json.dumps(settings))
    return root


def human_pool(work: Path, per_skill: int, seed: int, frames: tuple[int, int],
               workers: int = 2, real: bool = True, video: bool = True) -> Store:
    """The retrieval pool: synthetic (with video, unless ``video`` is False: Stages I and II
    read no clip) plus the bundled real episodes."""
    from simdex.pool import Pool

    root = write_human(work / "human", per_skill, seed, frames, workers, real, video)
    return Pool.build(root, work / "pool", workers=workers)


def robot_store(work: Path, name: str, skills: tuple[str, ...], episodes: int, seed: int,
                embodiment: Path | None = None, video: bool = True,
                egodex: list | None = None, root: Path | None = None) -> Store:
    """A Shadow-hand dataset ``work/<name>_ds`` and its robot store ``work/<name>``.

    ``embodiment`` imports with another embodiment folder (the corrupted variant); the dataset
    is made once and reused.
    """
    from simdex.robot import RobotStore
    from simdex.synth.robot import synth_robot

    ds = work / f"{name}_ds"
    if not (ds / "meta" / "info.json").exists():
        synth_robot(ds, egodex=egodex or [], root=root, skills=list(skills), episodes=episodes,
                    seed=seed, video=video, overwrite=True)
    return RobotStore.import_dataset(ds, embodiment or ds / "embodiment", work / name, workers=1)


def offset_embodiment(src: Path, out: Path, offset: tuple[float, float, float]) -> Path:
    """A copy of an embodiment folder whose wrist sites carry a wrong ``offset`` (m, wrist
    frame): a retargeting error on the robot side. Returns the new TOML."""
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(src, out)
    toml = next(p for p in out.glob("*.toml"))
    text = toml.read_text()
    off = ", ".join(f"{v:g}" for v in offset)
    for side in ("lh", "rh"):
        text = text.replace(f'wrist = {{ site = "{side}_wrist" }}',
                            f'wrist = {{ site = "{side}_wrist", offset = [{off}] }}')
    toml.write_text(text)
    return toml


def robot_truth(robot: Store) -> np.ndarray:
    """True task of each robot-store episode, from its dataset's ``simdex_synth.json``.

    Returns
    -------
    str array of shape (n_episodes,)
    """
    root = Path(robot.manifest["source_root"])
    prov = json.loads((root / "simdex_synth.json").read_text())["episodes"]
    by_index = {int(e["episode_index"]): e["task"] for e in prov}
    meta = [json.loads(m) for m in robot.column("metadata")]
    return np.array([by_index[int(m["episode_index"])] for m in meta])


def stage_lists(candidates, stage: str) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Per anchor ``(anchor_episode, anchor_frame, pool episodes, start frames)``, best first,
    of one stage of a run's ``candidates.parquet``."""
    t = candidates.filter(pc.equal(candidates["stage"], stage))
    ae = t["anchor_episode"].to_numpy()
    af = t["anchor_frame"].to_numpy()
    ep = t["episode"].to_numpy()
    fr = t["start_frame"].to_numpy()
    order = np.lexsort((t["rank"].to_numpy(), af, ae))
    ae, af, ep, fr = ae[order], af[order], ep[order], fr[order]
    cut = np.flatnonzero((np.diff(ae) != 0) | (np.diff(af) != 0)) + 1
    bounds = np.r_[0, cut, len(ae)]
    return [(int(ae[a]), int(af[a]), ep[a:b], fr[a:b]) for a, b in zip(bounds[:-1], bounds[1:],
                                                                        strict=True) if b > a]


def extend(head: list, tail: list) -> list:
    """Each anchor's ``head`` list followed by the entries of its ``tail`` list not in it
    (a re-ranked top followed by the rest of the Stage II list)."""
    rest = {(a, f): (e, s) for a, f, e, s in tail}
    out = []
    for a, f, e, s in head:
        te, ts = rest.get((a, f), (np.zeros(0, np.int64), np.zeros(0, np.int64)))
        seen = set(zip(e.tolist(), s.tolist(), strict=True))
        keep = np.array([(x, y) not in seen for x, y in zip(te.tolist(), ts.tolist(),
                                                             strict=True)], bool)
        out.append((a, f, np.r_[e, te[keep]] if len(te) else e,
                    np.r_[s, ts[keep]] if len(ts) else s))
    return out


def precision_at(lists: list, pool_task: np.ndarray, truth: np.ndarray,
                 ks: tuple[int, ...] = (1, 10, 100)) -> dict[int, float]:
    """Mean over anchors of the share of the first ``k`` candidates whose pool episode has the
    anchor episode's true task; a list shorter than ``k`` counts its missing places as misses."""
    out = {}
    for k in ks:
        vals = [np.sum(pool_task[ep[:k]] == truth[a]) / k for a, _, ep, _ in lists]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def skill_shares(episodes: np.ndarray, pool_task: np.ndarray, skills: tuple[str, ...]
                 ) -> dict[str, float]:
    """Share of samples (given by their pool episodes) per skill, the rest as "other"."""
    task = pool_task[np.asarray(episodes, np.int64)]
    n = max(len(task), 1)
    out = {s: float(np.sum(task == s)) / n for s in skills}
    out["other"] = 1.0 - sum(out.values()) if len(task) else 0.0
    return out


def lerobot_subset(src: Path, out: Path, episodes: list[int]) -> Path:
    """A LeRobot v2.1 dataset ``out`` holding only ``episodes`` of ``src`` (frames and videos
    linked, not copied; the episode metadata filtered), for robot stores of a few episodes.
    Made once: an ``out`` with the same episodes is reused."""
    keep = sorted(int(e) for e in episodes)
    marker = out / "meta" / "simdex_subset.json"
    if marker.exists() and json.loads(marker.read_text()) == {"src": str(src), "episodes": keep}:
        return out
    shutil.rmtree(out, ignore_errors=True)
    (out / "meta").mkdir(parents=True)
    for sub in ("data", "videos"):
        if (src / sub).exists():
            (out / sub).symlink_to((src / sub).resolve(), target_is_directory=True)
    wanted = set(keep)
    for name in sorted(p.name for p in (src / "meta").iterdir()):
        text = (src / "meta" / name).read_text()
        if name in ("episodes.jsonl", "episodes_stats.jsonl"):
            lines = [ln for ln in text.splitlines()
                     if ln.strip() and json.loads(ln)["episode_index"] in wanted]
            text = "\n".join(lines) + "\n"
        elif name == "info.json":
            info = json.loads(text)
            info["total_episodes"] = len(keep)
            text = json.dumps(info, indent=4)
        (out / "meta" / name).write_text(text)
    marker.write_text(json.dumps({"src": str(src), "episodes": keep}))
    return out
