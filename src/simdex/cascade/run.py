"""The mined subset and the per-stage candidate lists: the tables of a run directory.

``candidates.parquet`` (long format, one row per anchor, kept candidate and stage that ran):

=================  ======  ==========================================================
anchor_episode     int32   robot episode id (``episodes.parquet`` of the robot store)
anchor_frame       int32   the anchor's start frame in that episode
episode            int32   pool episode id
start_frame        int32   the candidate window's start frame in that episode
stage              string  "recall", "rank" or "rerank"
rank               int32   1-based rank of the candidate for the anchor at that stage: its
                           place in the fused recall list (recall), or in the list
                           deduplicated by source episode (rank, rerank)
score              float64 recall: fused RRF score (higher is better); rank: the rank sum
                           r_tr + r_rot + r_fg + r_ee (lower is better); rerank: optical-flow
                           cosine similarity (higher is better; NaN without video)
pose_rank          int32   recall rows: rank in the pose list (0 = absent)
lang_rank          int32   recall rows: language rank (0 = language off)
r_tr … r_ee        int32   rank rows: the four component ranks among the recall candidates
no_video           bool    rerank rows: either clip had no video; the Stage II order is kept
mined              bool    final-stage rows: the pair is in the mined subset (its top
                           ``per_anchor``, hubs capped: ``simdex.cascade.hubs``)
time_scale         float32 rank, rerank rows: the playback rate of the anchor at which the
                           candidate matched best (``MineConfig.time_scales``); 1 otherwise
=================  ======  ==========================================================

Kept candidates are each anchor's deduplicated Stage II list (``per_anchor``, or ``rerank_k``
when Stage III runs), not all ``recall_k`` recall candidates: at the paper's scale those would
be 135M rows.

``mined.parquet``: one row per mined pool sample, sorted by ``best_rank`` then ``score``:
``sample`` (pool sample id), ``episode``, ``start_frame``, ``task``, ``best_rank`` (best final
rank over the anchors that chose it), ``n_anchors`` (how many anchors chose it), ``score``
(``Σ 1/rank`` over those anchors).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from simdex.errors import StoreError
from simdex.io import read_json
from simdex.store import SEAL, Store

log = logging.getLogger(__name__)

MINED_COLUMNS = ("sample", "episode", "start_frame", "task", "best_rank", "n_anchors", "score")


def _col(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False)


def final_stage(table: pa.Table) -> str:
    for stage in ("rerank", "rank", "recall"):
        if f"{stage}_rank" in table.column_names:
            return stage
    raise ValueError("no stage columns")


def candidates_table(table: pa.Table, robot: Store, pool: Store, cfg) -> pa.Table:
    """Long-format candidates from the wide per-batch rows (columns in the module docstring)."""
    anchor = _col(table, "anchor")
    sample = _col(table, "sample")
    a_ep = robot.sample_episode[anchor].astype(np.int32)
    a_fr = robot.sample_frame(anchor).astype(np.int32)
    p_ep = pool.sample_episode[sample].astype(np.int32)
    p_fr = pool.sample_frame(sample).astype(np.int32)
    n = table.num_rows
    parts = []
    zero = np.zeros(n, np.int32)
    for stage in cfg.stages:
        if f"{stage}_rank" not in table.column_names:
            continue
        cols = {
            "anchor_episode": a_ep, "anchor_frame": a_fr, "episode": p_ep, "start_frame": p_fr,
            "stage": pa.array([stage] * n, pa.string()),
            "rank": _col(table, f"{stage}_rank").astype(np.int32),
            "score": _col(table, f"{stage}_score").astype(np.float64),
        }
        for name in ("pose_rank", "lang_rank", "r_tr", "r_rot", "r_fg", "r_ee"):
            own = (stage == "recall") == (name in ("pose_rank", "lang_rank"))
            src = name in table.column_names and own
            cols[name] = _col(table, name).astype(np.int32) if src else zero
        nv = _col(table, "no_video") if ("no_video" in table.column_names
                                          and stage == "rerank") else np.zeros(n, bool)
        cols["no_video"] = nv.astype(bool)
        final = stage == cfg.stages[-1] and "mined" in table.column_names
        cols["mined"] = (_col(table, "mined") if final else np.zeros(n, bool)).astype(bool)
        ts = "time_scale" in table.column_names and stage != "recall"
        cols["time_scale"] = (_col(table, "time_scale") if ts else np.ones(n)).astype(np.float32)
        parts.append(pa.table(cols))
    out = pa.concat_tables(parts)
    keys = [(c, "ascending") for c in ("anchor_episode", "anchor_frame")]
    order = pa.compute.sort_indices(
        out.append_column("_s", pa.array(np.concatenate(
            [np.full(n, i) for i in range(len(parts))]))),
        sort_keys=keys + [("_s", "ascending"), ("rank", "ascending")])
    return out.take(order)


def _united(sample: np.ndarray, rank: np.ndarray):
    """Per distinct sample of the kept rows: the ids, best rank, anchor count and Σ 1/rank,
    and the subset's order (best rank first, then Σ 1/rank, then id)."""
    uniq, inv = np.unique(sample, return_inverse=True)
    rank = rank.astype(np.int64)
    best = np.full(len(uniq), np.iinfo(np.int64).max)
    np.minimum.at(best, inv, rank)
    n_anchors = np.bincount(inv, minlength=len(uniq))
    score = np.bincount(inv, weights=1.0 / rank, minlength=len(uniq))
    return uniq, best, n_anchors, score, np.lexsort((uniq, -score, best))


def subset_order(sample: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """The distinct samples of the kept rows ``sample``, ``rank`` (n,), best first: a cap on
    the mined subset keeps a prefix (``MineConfig.budget``, ``max_pool_share``)."""
    uniq, _, _, _, order = _united(sample, rank)
    return uniq[order]


def select_mined(anchor: np.ndarray, sample: np.ndarray, rank: np.ndarray, per_anchor: int,
                 cap: int | None, subset_cap: int | None) -> tuple[np.ndarray, int]:
    """Which final-stage (anchor, candidate) rows ``(m,)`` make the mined subset: each anchor's
    top ``per_anchor``, a sample serving at most ``cap`` anchors (the next candidates refill:
    :func:`simdex.cascade.hubs.cap_hubs`), and at most ``subset_cap`` distinct samples, the
    best-ranked (every row of the others unflagged). Returns the flags ``bool (m,)`` and how
    many samples the lists united to before the subset cap. One rule for ``mine`` and for
    :mod:`simdex.curation`."""
    from simdex.cascade.hubs import cap_hubs

    chosen = cap_hubs(anchor, sample, rank, per_anchor, cap)
    order = subset_order(sample[chosen], rank[chosen])
    if subset_cap is not None and len(order) > subset_cap:
        chosen &= np.isin(sample, order[:subset_cap])
    return chosen, len(order)


def mined_table(table: pa.Table, pool: Store, cfg) -> pa.Table:
    """The mined subset: each anchor's top ``per_anchor`` of its final stage (the ``mined`` rows:
    hubs capped by :func:`simdex.cascade.hubs.cap_hubs` and the subset cap applied by
    ``simdex.cascade.mine.finish_run``), united. A table without those flags takes each
    anchor's top ``per_anchor`` and applies the subset cap here."""
    stage = final_stage(table)
    rank = _col(table, f"{stage}_rank")
    flagged = "mined" in table.column_names
    keep = _col(table, "mined").astype(bool) if flagged else rank <= cfg.per_anchor
    uniq, best, n_anchors, score, order = _united(_col(table, "sample")[keep], rank[keep])
    cap = None if flagged else cfg.subset_cap(pool.n_samples)
    if cap is not None:
        order = order[:cap]
    s = uniq[order]
    ep = pool.sample_episode[s]
    tasks = pool.column("task")
    return pa.table({
        "sample": pa.array(s, pa.int64()),
        "episode": pa.array(ep.astype(np.int32), pa.int32()),
        "start_frame": pa.array(pool.sample_frame(s).astype(np.int32), pa.int32()),
        "task": pa.array(tasks[ep].tolist() if len(s) else [], pa.string()),
        "best_rank": pa.array(best[order].astype(np.int32), pa.int32()),
        "n_anchors": pa.array(n_anchors[order].astype(np.int32), pa.int32()),
        "score": pa.array(score[order], pa.float64()),
    })


class Run:
    """A finished run directory (``mine``, ``sample-random``, a flywheel round):
    ``Run.open(path)``, the one way every reader (``train``, ``export``, ``report``,
    ``flywheel``, ``verify``) reads a run, so each checks it alike."""

    TABLES = ("mined.parquet", "candidates.parquet")
    KNOWN = ("run.json", "_work", "flow_cache", "wall.json")
    """Entries of a run directory that ``run.json``'s ``files`` does not list but that are its
    own: the record itself, a rerun's work in progress, Stage III's descriptor cache (keyed by
    its settings), a benchmark's wall time. Anything else unlisted is unknown."""

    def __init__(self, path: Path, info: dict):
        self.path = Path(path)
        self.info = info
        self.mined = pq.read_table(self.path / "mined.parquet")
        listed = info.get("files", {})
        # only tables run.json lists are read: a stray candidates.parquet is not this run's
        self.candidates = (pq.read_table(self.path / "candidates.parquet")
                           if "candidates.parquet" in listed else None)
        self.sealed = SEAL in info

    VERIFY_ON_OPEN_BYTES = Store.VERIFY_ON_OPEN_BYTES
    """Runs up to this size have their tables checked against ``run.json``'s sha256 on open
    (the stores' limit)."""

    @classmethod
    def open(cls, path: str | Path, verify: bool | None = None) -> Run:
        """Open a finished run; :class:`StoreError` (one line naming the file) if it is
        unfinished, tampered, truncated or not a run. Always: ``run.json`` against its
        self-checksum, every table's size, and its counts against the tables; sha256 of the
        tables as ``verify`` says (as in ``Store.open``: None checks them up to
        :attr:`VERIFY_ON_OPEN_BYTES`). Files ``run.json`` does not list are logged, not read."""
        from simdex.store import check_listed, check_seal

        path = Path(path)
        if not path.is_dir():
            raise StoreError(f"{path}: no such run directory")
        if not (path / "run.json").exists() or not (path / "mined.parquet").exists():
            raise StoreError(f"{path}: not a finished simdex run (no run.json / mined.parquet)")
        try:
            info = read_json(path / "run.json")
        except (OSError, ValueError) as e:
            raise StoreError(f"{path / 'run.json'}: unreadable ({type(e).__name__}: {e})"
                             ) from None
        if not isinstance(info, dict) or info.get("format") != "simdex-run":
            raise StoreError(f"{path / 'run.json'}: not a simdex run description")
        check_seal(path / "run.json", info, remedy="mine it again")
        check_listed(path, path / "run.json", info.get("files"), verify,
                     cls.VERIFY_ON_OPEN_BYTES, remedy="mine it again")
        if "mined.parquet" not in info["files"]:
            raise StoreError(f"{path / 'run.json'}: does not list mined.parquet (incomplete or "
                             "edited; mine it again)")
        try:
            run = cls(path, info)
        except (OSError, ValueError) as e:
            raise StoreError(f"{path}: unreadable run table ({type(e).__name__}: {e})") from None
        run.check_counts()
        extra = run.unknown_files()
        if extra:
            log.warning("%s: %d file(s) run.json does not list, not read: %s", path, len(extra),
                        ", ".join(extra[:5]) + (" …" if len(extra) > 5 else ""))
        return run

    def unknown_files(self) -> list[str]:
        """Files in the run directory that ``run.json`` does not list (never read)."""
        from simdex.store import unknown_files

        return unknown_files(self.path, self.info.get("files", {}), self.KNOWN)

    def check_counts(self) -> None:
        """``run.json``'s counts against the tables: :class:`StoreError` on a disagreement."""
        counts = self.info.get("counts") or {}
        subset = self.info.get("subset") or {}
        checks = [("counts.mined", counts.get("mined"), self.mined.num_rows, "mined.parquet"),
                  ("subset.kept", subset.get("kept"), self.mined.num_rows, "mined.parquet")]
        if self.candidates is not None:
            checks.append(("counts.candidate_rows", counts.get("candidate_rows"),
                           self.candidates.num_rows, "candidates.parquet"))
        for name, said, got, where in checks:
            if said is not None and said != got:
                raise StoreError(f"{self.path / 'run.json'}: {name} says {said!r}, {where} "
                                 f"holds {got:,} rows (edited or damaged; mine it again)")

    def verify(self) -> None:
        """Check the run's tables against the sha256 in ``run.json``."""
        from simdex.store import check_files

        check_files(self.path, self.info["files"], checksums=True, remedy="mine it again")

    @property
    def pool_path(self) -> Path:
        return Path(self.info["inputs"]["pool"]["path"])

    def samples(self) -> np.ndarray:
        """Pool sample ids ``(k,)`` of the mined subset."""
        return _col(self.mined, "sample").astype(np.int64)
