"""Stage I of the cascade, recall (SiMDex §3.2): pose and language, fused by rank.

**Pose.** A sample's descriptor is its initial fingertip state ``p_H`` (15-D per hand, frame
``t``) l2-normalised per hand. The two hands are combined by concatenation into 30-D, with an
invalid hand set to zero; the anchor's query zeroes a hand that is invalid in the anchor, so it
does not vote. FAISS then searches by inner product: for unit vectors
``‖a − b‖² = 2 − 2 a·b``, so the score is the sum over the anchor's valid hands of the per-hand
Euclidean nearest-neighbour criterion of the paper, and a pool hand that is invalid scores 0
(as far as an orthogonal posture). The index is exact (``IndexFlatIP``) up to
``exact_max`` samples and IVF (``IndexIVFFlat``, trained on a seeded sample) above it.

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
from dataclasses import asdict, dataclass

import numpy as np

from simdex.layout import tips_slice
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
    nlist : IVF lists (0: :func:`ivf_plan`, ``sqrt(n)`` as a power of two)
    nprobe : IVF lists visited per query
    train_size : vectors sampled to train the IVF quantiser
    seed : sampling seed (IVF training sample, language tie order)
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

    def to_dict(self) -> dict:
        return asdict(self)


def pose_descriptors(store: Store, samples: np.ndarray, hand_valid: np.ndarray | None = None
                     ) -> np.ndarray:
    """Per-hand l2-normalised initial fingertip states, concatenated.

    Parameters
    ----------
    store : the pool or robot store
    samples : int array of shape (k,)
    hand_valid : uint8 (k,) validity bits to use (default: the samples' own)

    Returns
    -------
    float32 array of shape (k, 30): left 15 then right 15, zero where the hand is invalid.
    """
    samples = np.asarray(samples, dtype=np.int64)
    a = np.asarray(store.action[store.sample_start[samples]], dtype=np.float32)
    v = store.sample_valid[samples] if hand_valid is None else hand_valid
    out = np.zeros((len(samples), 30), dtype=np.float32)
    for h, bit in enumerate((LEFT, RIGHT)):
        p = a[:, tips_slice(h)]
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        ok = ((v & bit) > 0)[:, None] & (norm > 1e-9)
        out[:, 15 * h:15 * (h + 1)] = np.where(ok, p / np.maximum(norm, 1e-9), 0.0)
    return out


# A float32 inner product of two 30-D vectors of norm <= sqrt(2) is off by at most
# ~30 * 2 * 2**-24 ~ 3.6e-6: a vector FAISS ranked below the list's end cannot beat the k-th
# exact score by more than twice that. (1e-4 made dense 32M-sample pools search again and
# again: there the 1000th and 1144th scores are often closer than 1e-4.)
POSE_EPS = 8e-6
"""Bound on FAISS's float32 error of a 30-D inner product of unit vectors (pairs of hands)."""
"""Restarts of a dead shard actor, and retries of a call it was running."""


def exact_scores(desc: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Inner products ``(m,)`` float64 of descriptors ``(m, 30)`` float32 with ``query (30,)``.

    Products of float32 are exact in float64 and the sum runs over the columns in a fixed
    order, so a pair's score never depends on the index layout, the batch or the shard.
    """
    p = np.asarray(desc, np.float64) * np.asarray(query, np.float64)
    acc = p[:, 0].copy()
    for j in range(1, p.shape[1]):
        acc += p[:, j]
    return acc


def pose_topk(index, indexed: np.ndarray, store: Store, queries: np.ndarray, k: int,
              eps: float = POSE_EPS) -> tuple[np.ndarray, np.ndarray]:
    """The exact top ``k`` of a FAISS index by (exact score desc, sample id asc).

    FAISS proposes a longer list; its members are re-scored with :func:`exact_scores`. A
    vector FAISS left out scores at most (its last score + ``eps``), so while the k-th exact
    score is not above that bound, the query is searched again with a list twice as long.

    Parameters
    ----------
    index : a FAISS index whose vector ``i`` is the descriptor of sample ``indexed[i]``
    indexed : int64 (n,) sample ids in index order
    store : the store the descriptors come from (:func:`simdex.recall.pose_descriptors`)
    queries : float32 (a, 30)
    k : list length (shorter when the index holds fewer vectors)

    Returns
    -------
    ids : int64 (a, min(k, n)), −1 pads;  score : float64 (a, min(k, n)), −inf pads
    """
    n = int(index.ntotal)
    k = min(k, n)
    a = len(queries)
    ids = np.full((a, k), -1, np.int64)
    score = np.full((a, k), -np.inf)
    todo, kk = np.arange(a), min(n, k + max(16, k // 8))
    while len(todo) and k:
        D, I = index.search(np.ascontiguousarray(queries[todo], np.float32), kk)
        uniq = np.unique(I[I >= 0])
        desc = pose_descriptors(store, indexed[uniq])
        again = []
        for j, r in enumerate(todo):
            ok = I[j] >= 0
            rows = np.searchsorted(uniq, I[j][ok])
            cand, ex = indexed[I[j][ok]], exact_scores(desc[rows], queries[r])
            top = np.lexsort((cand, -ex))[:k]
            ids[r, :len(top)], score[r, :len(top)] = cand[top], ex[top]
            if ok.all() and kk < n and len(top) == k and ex[top[-1]] <= D[j, -1] + eps:
                again.append(r)  # a vector beyond FAISS's list could still be in the top k
        todo, kk = np.asarray(again, np.int64), min(n, 2 * kk)
    return ids, score


def ivf_plan(indexed: np.ndarray, cfg: RecallConfig) -> tuple[int, np.ndarray]:
    """IVF list count and the seeded, sorted training sample of sample ids.

    ``sqrt(n)`` lists rounded to a power of two (4096 for 32M): assigning 32M vectors to 16K
    lists costs about 4× more than to 4K on 2 cores, while probing 32 of 4K lists still finds
    ≥ 0.95 of exact search's neighbours (``simdex bench mine``).
    """
    n = len(indexed)
    nlist = cfg.nlist or int(2 ** round(np.log2(np.sqrt(n))))
    rng = np.random.default_rng(cfg.seed)
    size = min(n, max(cfg.train_size, 39 * nlist))  # FAISS wants >= 39 points per list
    return nlist, np.sort(rng.choice(indexed, size, replace=False))


class Recall:
    """Stage I: ``Recall(config).build(pool)`` then ``.search(...)`` per batch of anchors."""

    def __init__(self, config: RecallConfig | None = None):
        self.config = config or RecallConfig()

    # -- index ----------------------------------------------------------------------------
    def build(self, pool: Store, block: int = 1 << 20) -> Recall:
        """Index every pool sample with at least one valid hand (in blocks; constant memory)."""
        import faiss

        cfg = self.config
        if not (cfg.use_pose or cfg.use_language):
            from simdex.errors import SimdexError

            raise SimdexError("recall needs pose, language or both")
        self.pool = pool
        sv = np.asarray(pool.sample_valid)
        self.indexed = np.flatnonzero(sv & (LEFT | RIGHT)).astype(np.int64)
        self.index_kind = "none"
        if cfg.use_pose:
            n = len(self.indexed)
            if n <= cfg.exact_max:
                index = faiss.IndexFlatIP(30)
                self.index_kind = "flat"
            else:
                nlist, sample = ivf_plan(self.indexed, cfg)
                quant = faiss.IndexFlatIP(30)
                index = faiss.IndexIVFFlat(quant, 30, nlist, faiss.METRIC_INNER_PRODUCT)
                log.info("training IVF%d on %d of %d descriptors", nlist, len(sample), n)
                index.train(pose_descriptors(pool, sample))
                index.nprobe = cfg.nprobe
                self.index_kind = f"ivf{nlist},nprobe{cfg.nprobe}"
            for i in range(0, n, block):
                index.add(pose_descriptors(pool, self.indexed[i:i + block]))
            self.index = index
        self._prepare_language()
        return self

    def _prepare_language(self) -> None:
        pool, cfg = self.pool, self.config
        instr = np.asarray(pool.sample_instruction(self.indexed), dtype=np.int64)
        # indexed samples grouped by instruction, each group in a fixed seeded order
        rng = np.random.default_rng(cfg.seed + 1)
        tie = rng.permutation(len(instr))
        order = np.lexsort((tie, instr))
        self._by_instr = self.indexed[order]
        counts = np.bincount(instr, minlength=len(pool.instructions))
        self._instr_counts = counts
        self._instr_first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._sample_instr = np.full(pool.n_samples, -1, dtype=np.int32)
        self._sample_instr[self.indexed] = instr
        self._tie = np.zeros(pool.n_samples, dtype=np.int64)  # the seeded order breaks ties
        self._tie[self._by_instr] = np.arange(len(self._by_instr))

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
            pose_ids, _ = pose_topk(self.index, self.indexed, self.pool, anchor_desc, pose_k)
        else:
            pose_ids = np.full((a, 0), -1, np.int64)
        return self.fuse(pose_ids, anchor_instr, anchor_emb)

    def fuse(self, pose_ids: np.ndarray, anchor_instr: np.ndarray, anchor_emb: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reciprocal rank fusion of pose lists ``(a, ≤pose_k)`` (−1 pads, best first) with the
        language lists; returns :meth:`search`'s four arrays. A sharded pose search (one
        list per shard, merged) ends here too."""
        cfg = self.config
        a = len(pose_ids)
        lang = {}
        if cfg.use_language:
            sims = self.language_similarity(anchor_emb)
            lang = {u: self._language(sims[u]) for u in np.unique(anchor_instr)}
        out = [np.full((a, cfg.recall_k), v, dt) for v, dt in
               ((-1, np.int64), (0.0, np.float32), (0, np.int64), (0, np.int64))]
        for i in range(a):
            p_ids = pose_ids[i][pose_ids[i] >= 0]
            if cfg.use_language:
                inst_rank, l_ids = lang[int(anchor_instr[i])]
                ids = np.union1d(p_ids, l_ids)
                lr = inst_rank[self._sample_instr[ids]]
            else:
                ids, lr = np.sort(p_ids), np.zeros(len(p_ids), np.int64)
            pr = np.zeros(len(ids), np.int64)
            pos = np.searchsorted(ids, p_ids)
            pr[pos] = np.arange(1, len(p_ids) + 1)
            s = np.where(pr > 0, 1.0 / (cfg.rrf_k + pr), 0.0)
            s = s + np.where(lr > 0, 1.0 / (cfg.rrf_k + lr), 0.0)
            top = np.lexsort((self._tie[ids], -s))[:cfg.recall_k]
            m = len(top)
            out[0][i, :m], out[1][i, :m] = ids[top], s[top]
            out[2][i, :m], out[3][i, :m] = pr[top], lr[top]
        return tuple(out)  # type: ignore[return-value]
