"""Stage I of the cascade, recall (SiMDex §3.2): pose and language, fused by rank.

**Pose.** A sample's descriptor is its initial fingertip state ``p_H`` (15-D per hand, frame
``t``) l2-normalised per hand; the pose score of a pool sample is the sum, over the hands valid
in the anchor, of the per-hand cosine similarities (for unit vectors ``‖a − b‖² = 2 − 2 a·b``,
so this is the per-hand Euclidean criterion of the paper, summed). A candidate must have every
hand the anchor has: Stage II gives a candidate missing one of them an infinite distance, so
recall does not spend its list on them. Hence three indexes (:mod:`simdex.cascade.pose_index`): the
samples with both hands valid (30-D, the two descriptors concatenated) for bimanual anchors,
and one per hand (15-D) for one-hand anchors. Searching one-hand anchors in a joint 30-D IVF
index would miss most of their neighbours: the lists are cut in the space of both hands, so
the samples close in one hand spread over lists of every posture of the other (recall 0.11 at
``nprobe`` 32 on the 32M benchmark pool, against 0.94 for bimanual anchors). An index is exact
(one list) up to ``exact_max`` samples and IVF (FAISS k-means on a seeded sample) above it.

**Language.** Cosine similarity of the 384-D MiniLM embeddings of the anchor's and the sample's
instructions, computed once per distinct (anchor instruction, pool instruction) pair. A sample's
language rank is the competition rank of its instruction's similarity counted in samples
(1 + the number of samples whose instruction is strictly more similar). The language list takes
the most similar instructions' samples, ties in a fixed seeded order, up to ``lang_k``.

**Fusion.** Reciprocal rank fusion over the union of the two lists,
``s = Σ_lists 1 / (rrf_k + rank)``, a list an item is absent from adding nothing; the top
``recall_k`` by ``(−s, seeded tie order)`` are the candidates.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.cascade import index_cache as ic
from simdex.cascade.pose_index import CODES, IndexBuilder, PoseIndex
from simdex.errors import DiskFullError, SimdexError, StoreError, check_int, check_number
from simdex.io import open_memmap_reserved, save_npy, thread_map
from simdex.layout import finger_columns, tips_slice
from simdex.store import LEFT, RIGHT, Store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecallConfig:
    """Stage I settings (all recorded in ``run.json``).

    Attributes
    ----------
    recall_k : candidates kept per anchor after fusion
    pose_k, lang_k : length of the pose and language lists (default: ``recall_k`` each)
    rrf_k : the reciprocal-rank-fusion constant
    use_pose, use_language : the ablations of RQ3 (at least one must be on)
    exact_max : largest pool searched exactly; above it an IVF index is used
    nlist : IVF lists per index (0: :func:`ivf_nlist`, ``sqrt(n) / 2`` as a power of two)
    nprobe : IVF lists visited per query
    train_size : vectors sampled to train the IVF quantiser
    seed : sampling seed (IVF training sample, language tie order)
    codes : how the indexes store the pool's descriptors, "float16" (half the memory; see
        :data:`simdex.cascade.pose_index.CODES`) or "float32" (faster: on the 32M benchmark
        pool, 1.35 against 2.16 ms per anchor with 2 threads, the float16 lists being converted
        as they are scanned; measured once, 2026-12-15, not in a bench section)
    """

    recall_k: int = 1000
    pose_k: int | None = None
    lang_k: int | None = None
    rrf_k: float = 60.0
    use_pose: bool = True
    use_language: bool = True
    exact_max: int = 2_000_000
    nlist: int = 0
    nprobe: int = 32
    train_size: int = 200_000
    seed: int = 0
    codes: str = "float16"

    def __post_init__(self):
        for name in ("recall_k", "nprobe", "train_size"):
            check_int(name, getattr(self, name))
        check_int("pose_k", self.pose_k, none_ok=True)
        check_int("lang_k", self.lang_k, none_ok=True)
        check_int("nlist", self.nlist, minimum=0)
        check_int("exact_max", self.exact_max, minimum=0)
        check_number("rrf_k", self.rrf_k, minimum=0)  # the paper's fusion uses 60
        if not (self.use_pose or self.use_language):
            raise SimdexError("recall needs pose or language (use_pose and use_language are "
                              "both off)")
        if self.codes not in CODES:
            raise SimdexError(f"codes must be one of {CODES}, not {self.codes!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def pose_descriptors(store: Store, samples: np.ndarray, hand_valid: np.ndarray | None = None,
                     fingers: np.ndarray | None = None) -> np.ndarray:
    """Per-hand l2-normalised initial fingertip states, concatenated.

    Parameters
    ----------
    store : the pool or robot store
    samples : int array of shape (k,)
    hand_valid : uint8 (k,) validity bits to use (default: the samples' own)
    fingers : bool (2, 5) the fingertips to compare (a robot hand lacking a finger): the
        others are zeroed and the norm taken over those kept; None: all five

    Returns
    -------
    float32 array of shape (k, 30): left 15 then right 15, zero where the hand is invalid.
    """
    samples = np.asarray(samples, dtype=np.int64)
    a = np.asarray(store.action[store.sample_start[samples]], dtype=np.float32)
    v = store.sample_valid[samples] if hand_valid is None else hand_valid
    out = np.zeros((len(samples), 30), dtype=np.float32)
    cols = finger_columns(fingers)
    for h, bit in enumerate((LEFT, RIGHT)):
        p = a[:, tips_slice(h)] if cols is None else a[:, tips_slice(h)] * cols[h]
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        ok = ((v & bit) > 0)[:, None] & (norm > 1e-9)
        out[:, 15 * h:15 * (h + 1)] = np.where(ok, p / np.maximum(norm, 1e-9), 0.0)
    return out


PARTS = (("both", LEFT | RIGHT, slice(0, 30)), ("left", LEFT, slice(0, 15)),
         ("right", RIGHT, slice(15, 30)))
"""The pose indexes: name, the hands a member sample must have, its descriptor's columns."""


def query_hands(desc: np.ndarray) -> np.ndarray:
    """Validity bits ``(a,)`` of pose queries ``(a, 30)``: the hands whose half is not zero."""
    desc = np.asarray(desc)
    return (np.any(desc[:, :15] != 0, axis=1) * LEFT
            | np.any(desc[:, 15:] != 0, axis=1) * RIGHT).astype(np.uint8)


def ivf_nlist(n: int) -> int:
    """IVF lists for an index of ``n`` vectors: ``sqrt(n) / 2`` rounded to a power of two.

    2048 for the 25M bimanual samples of a 32M pool. Building costs ``n · nlist`` products
    (the assignment) and searching ``anchors · nprobe · n / nlist``; at the paper's scale,
    nprobe 32 of 2048 lists finds 0.97 of exact search's neighbours (``simdex bench mine``).
    """
    return max(1, int(2 ** round(np.log2(np.sqrt(n) / 2))))


def ivf_plan(members: np.ndarray, cfg: RecallConfig) -> tuple[int, np.ndarray]:
    """IVF list count and the seeded, sorted training sample of an index's sample ids."""
    n = len(members)
    nlist = cfg.nlist or ivf_nlist(n)
    rng = np.random.default_rng(cfg.seed)
    size = min(n, max(cfg.train_size, 39 * nlist))  # FAISS wants >= 39 points per list
    return nlist, np.sort(rng.choice(members, size, replace=False))


def train_pose_indexes(pool: Store, indexed: np.ndarray, cfg: RecallConfig,
                       fingers: np.ndarray | None = None) -> dict[str, np.ndarray | None]:
    """Centroids of each pose index (None: exact), trained on seeded samples of its members.

    Shared by every shard of a distributed run, so all shards probe the same lists.
    """
    sv = np.asarray(pool.sample_valid)[indexed]
    out: dict[str, np.ndarray | None] = {}
    for name, bits, cols in PARTS:
        members = indexed[(sv & bits) == bits]
        if len(members) <= cfg.exact_max:
            out[name] = None
            continue
        nlist, sample = ivf_plan(members, cfg)
        log.info("training %s pose IVF%d on %d of %d descriptors", name, nlist, len(sample),
                 len(members))
        out[name] = PoseIndex.train(pose_descriptors(pool, sample, fingers=fingers)[:, cols],
                                    nlist, cfg.seed)
    return out


def build_pose_indexes(pool: Store, indexed: np.ndarray,
                       centroids: dict[str, np.ndarray | None], block: int = 1 << 20,
                       fingers: np.ndarray | None = None, codes: str = "float16",
                       out: Path | None = None) -> dict[str, PoseIndex]:
    """The three pose indexes over ``indexed`` sample ids, in blocks of the pool.

    In memory (``out`` None), or written into the directory ``out`` in two passes (the lists
    first, then the vectors scattered into memory-mapped files), so that the pool's vectors are
    never held twice; the files are then memory-mapped (:mod:`simdex.cascade.index_cache`).
    """
    if out is None:
        builders = {name: IndexBuilder(PoseIndex(cols.stop - cols.start, centroids[name],
                                                 codes)) for name, _, cols in PARTS}
        for ids, desc, m in _descriptor_blocks(pool, indexed, block, fingers, codes):
            for name, _, cols in PARTS:
                builders[name].add(ids[m[name]], desc[m[name]][:, cols])
        return {name: b.finish() for name, b in builders.items()}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    empty = {name: PoseIndex(cols.stop - cols.start, centroids[name], codes)
             for name, _, cols in PARTS}
    lists: dict[str, list[np.ndarray]] = {name: [] for name, _, _ in PARTS}
    # the first pass keeps the descriptors in a scratch file, read back in order by the
    # second: gathering them from the pool again cost ~30 s of a 200 s build at 32M
    scratch = out / "descriptors.scratch"
    kept = open_memmap_reserved(scratch, codes, (len(indexed), 30))
    for b, (_, desc, m) in enumerate(_descriptor_blocks(pool, indexed, block, fingers, codes)):
        kept[b * block:b * block + len(desc)] = desc
        for name, _, cols in PARTS:
            lists[name].append(empty[name].assign(desc[m[name]][:, cols]).astype(np.int32))
    files = {}
    for name, _, _ in PARTS:
        ix = empty[name]
        counts = sum((np.bincount(b, minlength=ix.nlist) for b in lists[name]),
                     np.zeros(ix.nlist, np.int64))
        ix.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        n = int(ix.offsets[-1])
        save_npy(out / f"{name}.offsets.npy", ix.offsets)
        if ix.centroids is not None:
            save_npy(out / f"{name}.centroids.npy", ix.centroids)
        files[name] = (
            open_memmap_reserved(out / f"{name}.ids.npy", np.int64, (n,)),
            open_memmap_reserved(out / f"{name}.vectors.npy", codes,
                                      (n * ix.dim,)))
    cursor = {name: empty[name].offsets[:-1].copy() for name in empty}
    # blocks come in id order, so every list is filled in id order: sorted, as in memory
    sv = np.asarray(pool.sample_valid)
    for b, lo in enumerate(range(0, len(indexed), block)):
        ids = indexed[lo:lo + block]
        desc, m = np.asarray(kept[lo:lo + block]), _members(sv[ids])
        for name, _, cols in PARTS:
            lst = lists[name][b].astype(np.int64)
            order = np.argsort(lst, kind="stable")
            sl = lst[order]
            start = np.searchsorted(sl, np.arange(empty[name].nlist))
            dest = cursor[name][sl] + (np.arange(len(sl)) - start[sl])
            f_ids, f_vec = files[name]
            f_ids[dest] = ids[m[name]][order]
            empty[name].put_rows(f_vec, dest, desc[m[name]][:, cols][order])
            cursor[name] += np.bincount(sl, minlength=empty[name].nlist)
    del kept
    scratch.unlink()
    for name, (f_ids, f_vec) in files.items():
        f_ids.flush()
        f_vec.flush()
        empty[name].ids, empty[name].packed = f_ids, f_vec
    return empty


def _descriptor_blocks(pool: Store, indexed: np.ndarray, block: int,
                       fingers: np.ndarray | None, codes: str):
    """``(ids, descriptors as codes, {index name: member mask})`` per block of ``indexed``."""
    sv = np.asarray(pool.sample_valid)
    for i in range(0, len(indexed), block):
        ids = indexed[i:i + block]
        yield ids, pose_descriptors(pool, ids, fingers=fingers).astype(codes), _members(sv[ids])


def _members(bits: np.ndarray) -> dict[str, np.ndarray]:
    """Per pose index, which samples of validity ``bits (m,)`` it holds (bool ``(m,)``)."""
    return {name: (bits & want) == want for name, want, _ in PARTS}


def index_kind(centroids: dict[str, np.ndarray | None], nprobe: int) -> str:
    """What ``run.json`` records of the pose indexes trained with ``centroids``
    (:func:`train_pose_indexes`): ``"flat"`` if every one is exact, else e.g.
    ``"both=ivf2048,left=…,nprobe=32"``."""
    if all(c is None for c in centroids.values()):
        return "flat"
    return ",".join(f"{n}={'flat' if c is None else f'ivf{len(c)}'}"
                    for n, c in centroids.items()) + f",nprobe={nprobe}"


def pose_search(indexes: dict[str, PoseIndex], queries: np.ndarray, k: int, nprobe: int,
                threads: int = 1, scan: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each query's exact top ``k`` pool samples by pose score (then sample id).

    Parameters
    ----------
    indexes : from :func:`build_pose_indexes`
    queries : float32 (a, 30), a hand invalid in the anchor zeroed (:func:`pose_descriptors`)
    k : list length;  nprobe : IVF lists visited
    threads : each index searches runs of consecutive queries on this many threads
        (:meth:`PoseIndex.search`); a query's list never depends on the others,
        so neither does the result
    scan : one of :data:`simdex.cascade.pose_index.SCANS` (None: the default); speed only

    Returns
    -------
    ids : int64 (a, k), −1 pads;  score : float64 (a, k), −inf pads
    """
    a = len(queries)
    ids, score = np.full((a, k), -1, np.int64), np.full((a, k), -np.inf)
    hands = query_hands(queries)
    for name, bits, cols in PARTS:
        rows = np.flatnonzero(hands == bits)
        if len(rows):
            ids[rows], score[rows] = indexes[name].search(
                np.asarray(queries)[rows][:, cols], k, nprobe, threads=threads, scan=scan)
    return ids, score


class Recall:
    """Stage I: ``Recall(config).build(pool)`` then ``.search(...)`` per batch of anchors.

    ``fingers`` (2, 5) bool: the fingertips the robot's hands have (None: all five); the pool's
    descriptors are then built over the same fingers, and queries must be too
    (``pose_descriptors(robot, anchors, fingers=recall.fingers)``).
    """

    def __init__(self, config: RecallConfig | None = None, fingers: np.ndarray | None = None,
                 threads: int = 1):
        self.config = config or RecallConfig()
        self.threads = threads  # pose search threads (speed only; see pose_search)
        self.fingers = None if fingers is None or np.all(fingers) else np.asarray(fingers, bool)

    # -- index ----------------------------------------------------------------------------
    def build(self, pool: Store, block: int = 1 << 20, include: np.ndarray | None = None,
              index_dir: str | Path | None = None, rebuild_index: bool = False,
              language: bool = True) -> Recall:
        """Index every pool sample with at least one valid hand (see :func:`build_pose_indexes`)
        and, if given, ``include (n_samples,)`` True (e.g. not idle).

        ``language`` False leaves the language lists (and the seeded tie order) to the first
        search: a process that only builds the index for others to search skips them.

        ``index_dir``: where the pose indexes are persisted and looked up
        (:mod:`simdex.cascade.index_cache`; ``simdex mine`` uses ``<pool>/indexes``); None
        builds them in memory. ``index_status`` says "loaded", "extended", "built" or
        "memory"; the results are the same whichever it is.
        """
        cfg = self.config
        if not (cfg.use_pose or cfg.use_language):
            raise SimdexError("recall needs pose, language or both")
        self.pool = pool
        sv = np.asarray(pool.sample_valid)
        ok = (sv & (LEFT | RIGHT)) > 0
        if include is not None:
            ok &= np.asarray(include, bool)
        self.indexed = np.flatnonzero(ok).astype(np.int64)
        if len(self.indexed) == 0:
            raise SimdexError(f"{pool.path}: no pool sample to index (every valid window is "
                              "excluded, e.g. idle; --keep-idle indexes them)")
        self.index_kind, self.index_status = "none", "none"
        if cfg.use_pose:
            if index_dir is None:
                centroids = train_pose_indexes(pool, self.indexed, cfg, self.fingers)
                self.indexes = build_pose_indexes(pool, self.indexed, centroids, block,
                                                  self.fingers, cfg.codes)
                self.index_status = "memory"
            else:
                self.indexes, self.index_status = cached_pose_indexes(
                    pool, self.indexed, cfg, self.fingers, Path(index_dir), block,
                    rebuild_index)
            self.index_kind = index_kind({n: ix.centroids for n, ix in self.indexes.items()},
                                         cfg.nprobe)
        self._language_ready = False
        if language:
            self._prepare_language()
        return self

    def _prepare_language(self) -> None:
        pool, cfg = self.pool, self.config
        instr = np.asarray(pool.sample_instruction(self.indexed), dtype=np.int64)
        # indexed samples grouped by instruction, each group in a fixed seeded order
        rng = np.random.default_rng(cfg.seed + 1)
        tie = rng.permutation(len(instr))
        # = np.lexsort((tie, instr)) in O(n): positions in tie order, then a stable sort by
        # instruction (a radix sort for small keys); 1 s instead of 17 s at 32M samples
        # (32-bit positions and 16-bit keys: these random gathers and scatters over every
        # indexed sample are memory-bound, so half the bytes is about half the time)
        pos = np.int32 if len(tie) < 1 << 31 else np.int64
        by_tie = np.empty(len(tie), pos)
        by_tie[tie] = np.arange(len(tie), dtype=pos)
        del tie
        small = len(pool.instructions) <= 1 << 16
        key = (instr.astype(np.uint16) if small else instr)[by_tie]
        order = by_tie[np.argsort(key, kind="stable")]
        del key, by_tie
        # the lists are held by every worker process: 32-bit sample ids and 16-bit
        # instructions where they fit (0.19 GiB less per worker at 32M samples)
        self._by_instr = self.indexed[order].astype(np.int32 if pool.n_samples < 1 << 31
                                                    else np.int64)
        counts = np.bincount(instr, minlength=len(pool.instructions))
        self._instr_counts = counts
        self._instr_first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._sample_instr = np.full(pool.n_samples, -1, dtype=np.int16 if
                                     len(pool.instructions) < 1 << 15 else np.int32)
        self._sample_instr[self.indexed] = instr
        self._tie = np.zeros(pool.n_samples, dtype=pos)  # the seeded order breaks ties
        self._tie[self._by_instr] = np.arange(len(self._by_instr), dtype=pos)
        self._language_ready = True

    # -- search ---------------------------------------------------------------------------
    def language_similarity(self, anchor_emb: np.ndarray) -> np.ndarray:
        """Cosine similarities ``(a, n_pool_instructions)`` of anchor instruction embeddings
        ``(a, 384)`` (one row per *distinct* anchor instruction)."""
        return np.asarray(anchor_emb, np.float32) @ np.asarray(self.pool.embeddings).T

    def _language(self, sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Language ranks of every instruction, and the language list, for one anchor instruction.

        Returns (rank_of_instruction (n_instr,) int64, list (≤ lang_k,) sample ids).
        """
        counts = self._instr_counts
        order = np.lexsort((np.arange(len(sim)), -sim))
        # competition rank in samples: 1 + samples of strictly more similar instructions
        csum = np.concatenate([[0], np.cumsum(counts[order])])
        sorted_sim = sim[order]
        first_of_tie = np.searchsorted(-sorted_sim, -sorted_sim, side="left")
        rank = np.empty(len(sim), dtype=np.int64)
        rank[order] = 1 + csum[first_of_tie]
        lang_k = self.config.lang_k or self.config.recall_k
        ids, got = [], 0
        for i in order:
            if got >= lang_k:
                break
            take = min(counts[i], lang_k - got)
            if take:
                ids.append(self._by_instr[self._instr_first[i]:self._instr_first[i] + take])
                got += take
        lst = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        return rank, lst

    def search(self, anchor_desc: np.ndarray, anchor_instr: np.ndarray, anchor_emb: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Candidates for a batch of anchors.

        Parameters
        ----------
        anchor_desc : float32 (a, 30)   pose queries (:func:`pose_descriptors` with the anchors'
                                       validity; zero rows when pose is off)
        anchor_instr : int (a,)         index of each anchor's instruction in ``anchor_emb``
        anchor_emb : float32 (u, 384)   embeddings of the distinct anchor instructions

        Returns
        -------
        cand : int64 (a, recall_k)       pool sample ids, best first (−1 pads short lists)
        score : float32 (a, recall_k)    fused RRF score
        pose_rank, lang_rank : int64 (a, recall_k)  1-based ranks in each list (0 = absent)
        """
        cfg = self.config
        a = len(anchor_desc)
        pose_k = cfg.pose_k or cfg.recall_k
        if cfg.use_pose:
            # exact scores decide the order, so sharded indexes give the same lists
            pose_ids, _ = pose_search(self.indexes, anchor_desc, pose_k, cfg.nprobe,
                                      self.threads)
        else:
            pose_ids = np.full((a, 0), -1, np.int64)
        return self.fuse(pose_ids, anchor_instr, anchor_emb)

    def fuse(self, pose_ids: np.ndarray, anchor_instr: np.ndarray, anchor_emb: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reciprocal rank fusion of pose lists ``(a, ≤pose_k)`` (−1 pads, best first) with the
        language lists; returns :meth:`search`'s four arrays. A sharded pose search (one
        list per shard, merged) ends here too.

        Whole blocks of anchors are fused at once (row-wise sorts, no loop per anchor); an
        anchor's lists are those it would get alone.
        """
        cfg = self.config
        a = len(pose_ids)
        out = [np.full((a, cfg.recall_k), v, dt) for v, dt in
               ((-1, np.int64), (0.0, np.float32), (0, np.int64), (0, np.int64))]
        if a == 0:
            return tuple(out)  # type: ignore[return-value]
        if not self._language_ready:
            self._prepare_language()
        pose_ids = np.asarray(pose_ids, np.int64)
        width = 0  # of the padded language lists
        if cfg.use_language:
            uniq, which = np.unique(np.asarray(anchor_instr), return_inverse=True)
            sims = self.language_similarity(anchor_emb)
            got = [self._language(sims[int(u)]) for u in uniq]
            inst_rank = np.stack([r for r, _ in got])                   # (u, n_instr)
            width = max(len(ids) for _, ids in got)
            lang_ids = np.full((len(uniq), width), -1, np.int64)        # (u, ≤lang_k)
            for j, (_, ids) in enumerate(got):
                lang_ids[j, :len(ids)] = ids
        # rows per block: about 2M ids of the union in flight; the blocks (row-wise sorts,
        # which release the GIL) run on the search's threads, each filling its own rows
        block = max(1, min((1 << 21) // max(1, pose_ids.shape[1] + width),
                           -(-a // max(1, self.threads))))

        def fuse_rows(lo: int) -> None:
            rows = slice(lo, min(a, lo + block))
            P = pose_ids[rows]
            if cfg.use_language:
                M = np.concatenate([P, lang_ids[which[rows]]], axis=1)
            else:
                M = P
            ids, pr, ok = _union_ranks(P, M)
            if cfg.use_language:
                lr = inst_rank[which[rows][:, None], self._sample_instr[np.maximum(ids, 0)]]
                lr = np.where(ok, lr, 0)
            else:
                lr = np.zeros(ids.shape, np.int64)
            s = np.where(pr > 0, 1.0 / (cfg.rrf_k + pr), 0.0)
            s = s + np.where(lr > 0, 1.0 / (cfg.rrf_k + lr), 0.0)
            # order by (-s, seeded tie) per row, the padding last
            o = _order_by_score_then_tie(np.where(ok, -s, np.inf),
                                         np.where(ok, self._tie[np.maximum(ids, 0)], 0)
                                         )[:, :cfg.recall_k]
            m = np.minimum(ok.sum(axis=1), cfg.recall_k)
            fill = np.arange(o.shape[1]) < m[:, None]
            for dst, src, pad in ((out[0], ids, -1), (out[1], s, 0.0), (out[2], pr, 0),
                                  (out[3], lr, 0)):
                dst[rows, :o.shape[1]] = np.where(fill, np.take_along_axis(src, o, axis=1), pad)

        thread_map(fuse_rows, range(0, a, block), self.threads)
        return tuple(out)  # type: ignore[return-value]


def _order_by_score_then_tie(key: np.ndarray, tie: np.ndarray) -> np.ndarray:
    """Per row, the order of ``key (b, m)`` float ascending, ties by ``tie (b, m)`` (unique
    non-negative integers < 2³¹ where ``key`` is finite): ``np.lexsort((tie, key), axis=1)``.

    Two unstable sorts instead of lexsort's two stable ones (about 3× faster): each key is
    replaced by its dense rank in its row, which with the tie makes one unique int64 key.
    """
    by_key = np.argsort(key, axis=1)
    srt = np.take_along_axis(key, by_key, axis=1)
    step = np.ones(key.shape, np.int64)
    step[:, 1:] = srt[:, 1:] != srt[:, :-1]
    dense = np.empty(key.shape, np.int64)
    np.put_along_axis(dense, by_key, np.cumsum(step, axis=1), axis=1)
    return np.argsort((dense << 32) | np.asarray(tie, np.int64), axis=1)


def _union_ranks(P: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row, the distinct ids of ``M (b, m)`` sorted, each one's 1-based rank in the pose
    list ``P (b, p)`` (0 = absent), and which entries are real (not a pad or a repeat).

    ``P`` is a prefix of ``M``'s columns; both pad with −1.
    """
    m, p = M.shape[1], P.shape[1]
    # one sort of (id, column) packed in an int64: the ids come out sorted, and of an id's
    # repeats the first is its earliest column, the pose list's where it is in it (one
    # sort instead of a sort, an argsort and a search; pads, −1, pack below every id)
    bits = max(1, int(m - 1).bit_length())
    key = np.sort((np.asarray(M, np.int64) << bits) | np.arange(m, dtype=np.int64), axis=1)
    ids = key >> bits
    col = key & ((1 << bits) - 1)
    ok = ids >= 0
    ok[:, 1:] &= ids[:, 1:] != ids[:, :-1]
    pr = np.where(ok & (col < p), col + 1, 0)
    return ids, pr, ok


def cached_pose_indexes(pool, indexed: np.ndarray, cfg, fingers: np.ndarray | None, root: Path,
                  block: int = 1 << 20, rebuild: bool = False
                  ) -> tuple[dict[str, PoseIndex], str]:
    """The pose indexes of ``pool`` over ``indexed`` for ``cfg`` (a
    :class:`~simdex.cascade.recall.RecallConfig`), and how they were had: "loaded", "extended"
    (from the pool this one grew from) or "built". Writes a new set under ``root``; where
    ``root`` is not writable, builds in memory and says so."""
    root = Path(root)
    settings = ic.index_settings(pool, indexed, cfg, fingers)
    key = ic.settings_key(settings)
    d = ic.find_set(root, key)
    if d.exists() and not rebuild:
        try:
            return ic.load(d, key), "loaded"
        except StoreError as e:
            log.warning("%s; rebuilding the index", e)
            shutil.rmtree(d, ignore_errors=True)
    if not rebuild:
        got = _extend_from_parent(pool, indexed, cfg, fingers, root, settings, key, block)
        if got is not None:
            return got, "extended"
    centroids = train_pose_indexes(pool, indexed, cfg, fingers)
    tmp = None
    try:
        tmp = ic.tmp_dir(d)
        built = build_pose_indexes(pool, indexed, centroids, block, fingers, cfg.codes, tmp)
        ic.publish(tmp, d, built, settings, key)
        del built
    except (OSError, DiskFullError) as e:  # e.g. a full disk: nothing half-written stays
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        log.warning("%s: cannot write the pose index there (%s); building it in memory, and "
                    "the next run builds it again", root, getattr(e, "strerror", None) or e)
        return build_pose_indexes(pool, indexed, centroids, block, fingers, cfg.codes), "built"
    ic.prune(root, d, settings["pool_sha256"])
    return ic.load(d, key, full=False), "built"


def _extend_from_parent(pool, indexed, cfg, fingers, root, settings, key, block
                        ) -> dict[str, PoseIndex] | None:
    """Extend the index set of the pool this one grew from (``simdex pool add``), if there is
    one for the same settings and its samples are this pool's first ones, unchanged."""
    parent = pool.manifest.get("grown_from") or {}
    n_old = parent.get("n_samples")
    if not parent.get("sha256") or not isinstance(n_old, int):
        return None
    old_idx = indexed[indexed < n_old]
    want = {**settings, "pool_sha256": parent["sha256"], "n_samples": n_old,
            "indexed_sha256": ic.indexed_digest(old_idx, n_old), "n_indexed": int(len(old_idx))}
    for d_old, info in ic.sets_of(root):
        if info.get("settings") != want:
            continue
        try:
            old = ic.load(d_old, ic.settings_key(want))
        except StoreError as e:
            log.warning("%s; not extending it", e)
            return None
        log.info("%s: extending the pose index of the pool it grew from (%d new samples)",
                 pool.path, len(indexed) - len(old_idx))
        new_ids = indexed[indexed >= n_old]
        sv = np.asarray(pool.sample_valid)[indexed]
        for name, bits, _ in PARTS:  # an exact index that outgrew exact_max is rebuilt as IVF
            if old[name].centroids is None and int(((sv & bits) == bits).sum()) > cfg.exact_max:
                return None
        adds: dict[str, list] = {name: [[], []] for name, _, _ in PARTS}
        for ids, desc, m in _descriptor_blocks(pool, new_ids, block, fingers, cfg.codes):
            for name, _, cols in PARTS:
                adds[name][0].append(ids[m[name]])
                adds[name][1].append(desc[m[name]][:, cols])
        d = ic.find_set(root, key)
        try:
            tmp = ic.tmp_dir(d)
        except OSError as e:
            tmp = None
            log.warning("%s: cannot write the pose index there (%s)", root, e.strerror or e)
        grown = {}
        try:
            for name, _, cols in PARTS:
                dim = cols.stop - cols.start
                ids = np.concatenate(adds[name][0]) if adds[name][0] else np.zeros(0, np.int64)
                vec = (np.concatenate(adds[name][1]) if adds[name][1]
                       else np.zeros((0, dim), cfg.codes))
                # streamed into the new set's files: the old index is never copied into memory
                grown[name] = ic.extend(old[name], ids, vec, tmp, name)
            if tmp is None:
                return grown
            ic.publish(tmp, d, grown, settings, key)
        except BaseException:
            if tmp is not None:  # a full disk, an interrupt: no half-written set stays
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        ic.prune(root, d, settings["pool_sha256"])
        return ic.load(d, key, full=False)
    return None
