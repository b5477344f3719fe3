"""A pool store of synthetic episodes written directly, without HDF5 (scale tests, up to 32M).

    >>> from simdex.synth import SynthConfig, synth_pool
    >>> pool = synth_pool("out/pool32m", 32_034_551, SynthConfig(seed=0))   # doctest: +SKIP

The requested sample count is cut into shards of :data:`SHARD_SAMPLES` window samples (the last
shard takes the remainder). A shard draws episodes from a generator seeded by
(seed, shard index) until its quota is met, shortening its last episode to exactly the samples
left (an episode of ``n`` frames gives ``n − 30`` samples), runs each through
:func:`simdex.sources.egodex.process_episode` (the same code path as real files) and writes one
store shard. So the pool has exactly the requested samples, each shard is independent of every
other and of the worker count, memory stays constant (one shard at a time per worker), and a
killed build resumes from its finished shards.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.layout import HORIZON
from simdex.sources.egodex import EgoDexConfig, process_episode
from simdex.store import shard_done, write_shard
from simdex.synth.egodex import SynthConfig, generate_episode

log = logging.getLogger(__name__)

SHARD_SAMPLES = 65536
"""Window samples per shard: about 80K frames, some 25 MB of arrays in memory per worker."""
_POOL_STREAM = 1  # keeps pool seeds apart from write_egodex's (seed, crc32(skill), i)


@dataclass(frozen=True)
class PoolShard:
    """One unit of work: shard ``index`` of ``n_samples`` samples → store shard ``out``."""

    index: int
    n_samples: int
    out: str
    config: SynthConfig
    key: str = ""


def synth_shard(task: PoolShard) -> str:
    """Generate and write one shard (skipped when already complete); returns its directory."""
    out = Path(task.out)
    if shard_done(out, task.key):
        return task.out
    cfg = task.config
    names = cfg.skill_names()
    prob = cfg.probabilities()
    lo, hi = cfg.frames
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, _POOL_STREAM, task.index]))
    records, errors = [], []
    left, j = task.n_samples, 0
    while left > 0:
        # uniform pools keep their draw; weighted ones (a haystack) draw by chance
        skill = names[int(rng.integers(len(names)) if prob is None
                          else rng.choice(len(names), p=prob))]
        n = int(rng.integers(max(lo, HORIZON + 1), max(hi, HORIZON + 1) + 1))
        n = min(n, left + HORIZON)  # the last episode gives exactly the samples left
        path = f"synth/{skill}/{task.index:06d}-{j:05d}"
        try:
            records.append(process_episode(generate_episode(rng, skill, cfg, path=path,
                                                            n_frames=n)))
        except InputError as e:  # not expected; reported like a bad real file
            errors.append((e.path, e.reason))
        left -= n - HORIZON
        j += 1
    write_shard(out, records, errors, robot=False, key=task.key)
    return task.out


def _settings(n_samples: int, cfg: SynthConfig, shard_samples: int) -> dict:
    s = {"synth": cfg.to_dict(), "n_samples": int(n_samples), "shard_samples": shard_samples,
         "egodex": EgoDexConfig().to_dict()}
    return json.loads(json.dumps(s))  # as the manifest reads back (tuples become lists)


def synth_pool(out: str | Path, n_samples: int, config: SynthConfig | None = None,
               workers: int | None = None, engine=None,
               progress: Callable[[int, int], None] | None = None,
               shard_samples: int = SHARD_SAMPLES):
    """Write (or resume writing) a pool store of ``n_samples`` synthetic window samples.

    Parameters
    ----------
    out : the pool directory
    n_samples : exact number of 31-frame window samples in the result
    config : generator settings (``video`` is ignored: a pool has no videos)
    workers : processes for the local engine (default: all cores)
    engine : an engine from :func:`simdex.engines.local.get_engine` (default
        ``LocalEngine(workers)``)
    progress : called as ``progress(done, total)`` in shards
    shard_samples : samples per shard (part of the settings: it changes the episodes drawn)

    Returns
    -------
    simdex.pool.Pool
        Byte-for-byte the same for any worker count.
    """
    from simdex.build import build_store, digest
    from simdex.pool import Pool

    cfg = config or SynthConfig()
    cfg.skill_names()  # fail early on bad settings
    if n_samples < 1 or shard_samples < 1:
        raise SimdexError(f"n_samples ({n_samples}) and shard_samples ({shard_samples}) must be "
                          "at least 1")
    out = Path(out)
    settings = _settings(n_samples, cfg, shard_samples)
    quotas = [shard_samples] * (n_samples // shard_samples)
    quotas += [n_samples % shard_samples] if n_samples % shard_samples else []

    def make_tasks(shard_root: Path) -> list[PoolShard]:
        return [PoolShard(k, q, str(shard_root / f"{k:06d}"), cfg, key=digest([settings, k, q]))
                for k, q in enumerate(quotas)]

    log.info("synth pool: %d samples", n_samples)
    build_store(out, "pool", settings, {}, make_tasks, synth_shard, "synth pool", source_root="",
                engine=engine, workers=workers, progress=progress)
    return Pool.open(out)
