"""Co-training on robot demonstrations and mined human samples: the loop, top to bottom.

A model directory describes itself::

    model.json                        format, step, policy and train config, normalisation stats,
                                      sampler state, inputs, loss history, checkpoint file names
                                      and their sha256 (written last, atomically)
    checkpoints/step-NNNNNNN/
        model.safetensors             policy parameters
        ema.safetensors               their exponential moving average (``TrainConfig.ema``)
        optimizer.safetensors         AdamW moments (param groups are in model.json)

No pickles: tensors are safetensors, everything else JSON. Running :func:`train` again on the
same directory resumes from the last checkpoint; the sampler state and per-step seeds make the
resumed run bitwise identical to an uninterrupted one.

**Early stopping** (``TrainConfig.patience > 0``): part of the robot store's own training data is
held out (:func:`simdex.train.data.validation_split`: whole episodes per task, or the documented
fallback of each episode's last windows), the flow-matching loss on it is measured every
``val_every`` steps with fixed τ and ε, and training stops after ``patience`` checks without
improvement; ``steps`` is then only a cap. The best-scoring parameters are kept in
``best/model.safetensors`` and are what :func:`load_policy` returns. Test data is never seen.
The held-out part costs training data: a fifth of the episodes (at two demonstrations per
task, often one task's second one), or under the split's fallback (too few episodes to spare
one) the end of every demonstration. So by default (``TrainConfig.refit = "always"``, as
scikit-learn's ``GridSearchCV(refit=True)`` refits the chosen model on the whole training set)
the validation only chooses the step: a second run on every robot window, same seed,
initial parameters and schedule, stops at the kept step (``refit/``, a model directory of its
own), and that is what :func:`load_policy` returns. ``"fallback"`` refits after the fallback
split only, ``"never"`` keeps the validated run.

**EMA** (``TrainConfig.ema > 0``): an exponential moving average of the parameters is kept beside
them, as diffusion and flow policies usually are (Diffusion Policy, LeRobot). It is what the
validation checks score, what early stopping keeps, and what :func:`load_policy` returns: with a
few demonstrations and a small batch, the raw parameters at any one step carry that step's noise.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.io import atomic_write_json, disk_full, read_json, sha256_file
from simdex.store import Store
from simdex.train.data import (
    HUMAN_STREAM,
    REFIT_FLAGS,
    REFITS,
    ROBOT_STREAM,
    TARGETS,
    Batch,
    ChunkSource,
    NormStats,
    StreamSampler,
    check_playback,
    draw_batch,
    load_mined,
    playback_rate,
    validation_split,
)
from simdex.train.model import PolicyConfig

log = logging.getLogger(__name__)

FORMAT = "simdex-policy"
VERSION = 1
TRAINER_VERSION = 2
"""Bumped when the same config and inputs train a different model (2: AdamW's foreach update);
caches of trained results key on it (``simdex bench cotrain``'s cells)."""
# Config fields a resumed run may change; any other difference is a different run.
RESUMABLE_CHANGES = ("steps", "checkpoint_every", "refit")  # refit: a step after the run


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run, apart from its inputs."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    min_lr_frac: float = 0.1     # cosine decay from lr to lr * min_lr_frac
    warmup: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    human_weight: float = 1.0    # robot stream weight is 1
    checkpoint_every: int = 250
    images: bool = False
    norm: str = "robot"          # normalisation statistics from "robot" data only, or "pooled"
    target: str = "relative"     # regress the chunk "relative" to the held state, or "absolute"
    patience: int = 0            # early stopping: validation checks without improvement; 0 = off
    val_every: int = 100         # steps between validation checks
    val_frac: float = 0.2        # share of the robot training data held out for validation
    val_samples: int = 256       # validation windows scored per check (seeded subset)
    val_draws: int = 4           # (τ, ε) draws per validation window
    ema: float = 0.0             # decay of an exponential moving average of the parameters
    #                              (validated, kept and sampled from); 0 = off
    refit: str = "always"        # train again on every robot window to the kept step, and
    #                              keep that (REFITS): "always" after either split, "fallback"
    #                              after the fallback split only (validation_split's
    #                              "windows"), or "never"
    human_playback: float | str = "auto"   # human windows played this many times slower
    #                              (ChunkSource.playback); "auto": the robot store's fitted
    #                              speed ratio (simdex robot align), 1 where it has none
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self):
        if self.norm not in ("robot", "pooled"):
            raise SimdexError(f"norm must be 'robot' or 'pooled', not {self.norm!r}")
        if self.target not in TARGETS:
            raise SimdexError(f"target must be one of {TARGETS}, not {self.target!r}")
        if not 0.0 <= self.ema < 1.0:
            raise SimdexError(f"ema decay must be in [0, 1), not {self.ema}")
        check_playback(self.human_playback)
        if self.refit not in REFITS:
            raise SimdexError(f"refit must be one of {REFITS}, not {self.refit!r}")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "policy": self.policy.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        # runs written before targets existed regressed the absolute chunk; before playback
        # existed, human windows were read at their own pace; refit was once a flag for the
        # fallback split alone
        d = {"target": "absolute", "human_playback": 1.0, **d}
        if isinstance(d.get("refit"), bool):
            d["refit"] = REFIT_FLAGS[d["refit"]]
        return cls(**{**d, "policy": PolicyConfig.from_dict(d["policy"])})


def human_playback(robot: Store, c: TrainConfig) -> float:
    """The playback rate of the human stream for ``robot`` (``TrainConfig.human_playback``):
    the configured rate, or under "auto" the robot store's fitted speed ratio (at least 1;
    1 where the store has no alignment)."""
    return playback_rate(robot, c.human_playback)


@dataclass
class TrainResult:
    model: Path
    step: int
    loss: float              # mean loss over the last logged interval
    steps_per_s: float       # this call's throughput
    stopped_early: bool = False   # early stopping (not the step cap) ended training
    best_step: int | None = None  # step of the kept parameters (early stopping on)
    val_loss: float | None = None  # their validation loss
    validation: dict | None = None  # the split's rule and sizes (ValidationSplit.to_dict)
    refit_step: int | None = None  # steps of the refit on every window (TrainConfig.refit)


def lr_at(step: int, c: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``lr · min_lr_frac`` at ``steps``."""
    if step < c.warmup:
        return c.lr * (step + 1) / c.warmup
    frac = min(1.0, (step - c.warmup) / max(1, c.steps - c.warmup))
    return c.lr * (c.min_lr_frac + (1 - c.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * frac)))


def ema_decay(step: int, c: TrainConfig) -> float:
    """The EMA decay after ``step`` optimiser steps: ``min(ema, (1 + step) / (10 + step))``, so
    the first steps' average is not held near the initial parameters (TensorFlow's
    ``num_updates`` rule)."""
    return min(c.ema, (1.0 + step) / (10.0 + step))


def _seed_of(*entropy: int) -> int:
    """A 64-bit seed drawn from ``entropy`` alone (numpy's SeedSequence)."""
    return int(np.random.SeedSequence(list(entropy)).generate_state(1, np.uint64)[0])


def step_generator(seed: int, step: int):
    """The torch generator that draws τ and ε of one step, from ``(seed, step)`` alone."""
    import torch

    return torch.Generator().manual_seed(_seed_of(seed, step))


def batch_tensors(batch: Batch, norm: NormStats):
    """Normalised torch tensors of a batch.

    Returns
    -------
    actions : float32 tensor of shape (B, 30, 88)   the normalised regression target
        (:meth:`NormStats.encode_chunk`: absolute, or relative to the held state), 0 where
        masked
    mask : bool tensor of shape (B, 30, 88)         the entries supervised
    obs : :class:`simdex.train.model.Observation`
    """
    import torch

    from simdex.train.model import Observation

    image = valid = None
    if batch.image is not None:
        image = torch.from_numpy(batch.image).float() / 255.0      # (B, 3, S, S)
        valid = torch.from_numpy(batch.image_valid)
    obs = Observation(torch.from_numpy(norm.normalize(batch.state, batch.state_mask)),
                      torch.from_numpy(batch.state_mask), torch.from_numpy(batch.lang),
                      image, valid)
    target, mask = norm.encode_chunk(batch.actions, batch.mask, batch.state, batch.state_mask)
    return torch.from_numpy(target), torch.from_numpy(mask), obs


def open_robot(path: str | Path) -> Store:
    """A robot store, checked to have the 46 robot dims and a mask."""
    store = Store.open(path)
    if store.robot is None or store.mask is None:
        raise InputError(str(path), "not a robot store (no frames/robot.npy and frames/mask.npy)")
    if store.n_samples == 0:
        raise InputError(str(path), "has no 31-frame samples to train on")
    return store


def train(robot: str | Path, out: str | Path, human: str | Path | None = None,
          pool: str | Path | None = None, config: TrainConfig | None = None,
          on_step: Callable[[int, float, float], None] | None = None,
          lineage: dict | None = None, stop_at: int | None = None,
          on_refit: Callable[[int], None] | None = None) -> TrainResult:
    """Train (or resume training) a policy on a robot store and, optionally, a mined run.

    Parameters
    ----------
    robot : robot store directory
    out : model directory; an existing one with a checkpoint is resumed
    human : mined (or random) run directory with ``mined.parquet``; None for robot only
    pool : the pool of ``human``; default the run's ``run.json`` ``inputs.pool.path``
    config : :class:`TrainConfig` (defaults if None)
    on_step : called as ``on_step(step, loss, lr)`` after every step (progress bars)
    stop_at : end the run at this step, on the schedule of ``config.steps`` (the refit)
    on_refit : called as ``on_refit(steps)`` before the refit (``TrainConfig.refit``) trains
        that many steps; ``on_step`` then reports the refit's steps, from 1
    lineage : JSON-able provenance kept in ``model.json`` (``simdex.train.flywheel``: the round,
        the run that fed this model and the model whose errors chose that run)
    """
    import torch

    from simdex.train.flow import flow_loss
    from simdex.train.model import build_policy

    c, out = config or TrainConfig(), Path(out)
    c = replace(c, policy=replace(c.policy, image=c.images))
    sources, inputs = _open_sources(robot, human, pool, c)
    split = val = None
    if c.patience > 0:
        split = validation_split(sources[ROBOT_STREAM].store, c.val_frac)
        if len(split.val) == 0 or len(split.train) == 0:
            raise InputError(str(robot), "too few windows to hold out a validation split; "
                             "train without early stopping (patience 0)")
        val = ChunkSource(sources[ROBOT_STREAM].store, split.val, images=c.images,
                          image_size=c.policy.image_size)
        sources[ROBOT_STREAM] = ChunkSource(sources[ROBOT_STREAM].store, split.train,
                                            images=c.images, image_size=c.policy.image_size)
    sampler = StreamSampler([len(s) if s else 0 for s in sources], [1.0, c.human_weight], c.seed)
    torch.manual_seed(c.seed)  # parameter init
    policy = build_policy(c.policy)
    params = list(policy.parameters())  # listed once: a step need not walk the module tree
    ema = _ema_copy(policy) if c.ema > 0 else None
    ema_pairs = _ema_pairs(ema, policy) if ema is not None else None
    optim = torch.optim.AdamW(params, lr=c.lr, weight_decay=c.weight_decay,
                              betas=(0.9, 0.95), foreach=True)
    meta = _resume_meta(out, c, inputs)
    if meta is None:
        # "robot": one set of statistics for every arm of a comparison that shares the robot
        # data (robot only, + random, + mined), so no arm wins by its own normalisation
        stats_from = ([sources[0]] if c.norm == "robot" and sources[0] is not None
                      else [s for s in sources if s is not None])
        norm = NormStats.compute(stats_from, target=c.target)
        meta = {"step": 0, "history": []}
        if lineage is not None:
            meta["lineage"] = lineage
        if split is not None:
            meta["val"] = {**split.to_dict(), "history": [], "best_step": None,
                           "best_loss": None, "bad": 0, "stopped": False}
        log.info("%s: new run, %d robot and %d human samples", out, *sampler.sizes)
    else:
        norm = NormStats.from_dict(meta["norm"])
        _load_checkpoint(out, meta, policy, optim)
        if ema is not None:
            ema.load_state_dict(_load_tensors(out, meta, "ema"))
        sampler.load_state_dict(meta["sampler"])
        log.info("%s: resuming at step %d", out, meta["step"])

    step, history, window = meta["step"], meta["history"], []
    vstate = meta.get("val")
    best = None  # the best parameters so far (early stopping)
    if vstate is not None and vstate["best_step"] is not None:
        best = _load_tensors(out, meta, "best")
    val_batch = _val_tensors(val, norm, c) if val is not None else None
    start_step, t0 = step, time.perf_counter()
    end = c.steps if stop_at is None else min(stop_at, c.steps)
    policy.train()
    between_steps = True  # params, optimiser and sampler all agree with ``step``

    def save() -> None:  # reads step and best when called
        _save(out, policy, optim, c, norm, sampler, inputs, step, history, vstate, best,
              meta.get("lineage"), ema)

    try:
        while step < end and not (vstate and vstate["stopped"]):
            between_steps = False
            for group in optim.param_groups:
                group["lr"] = lr_at(step, c)
            batch = draw_batch(sources, sampler.next_indices(c.batch_size))
            actions, mask, obs = batch_tensors(batch, norm)        # (B, 30, 88) x2, obs
            if c.policy.dropout > 0:  # dropout draws from torch's global generator: seeded
                torch.manual_seed(_seed_of(c.seed, step, 49979687))  # per step, so a
                #                                          resumed run draws the same masks
            loss = flow_loss(policy, actions, mask, obs, step_generator(c.seed, step))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, c.grad_clip)
            optim.step()
            if ema_pairs is not None:
                _ema_update(ema_pairs, ema_decay(step, c))
            step += 1
            between_steps = True
            loss_value = loss.item()
            window.append(loss_value)
            if step % 50 == 0 or step == end:
                history.append([step, float(np.mean(window))])
                window = []
            if vstate is not None and (step % c.val_every == 0 or step == c.steps):
                scored = policy if ema is None else ema
                v = _val_loss(scored, val_batch, c)
                vstate["history"].append([step, v])
                if vstate["best_loss"] is None or v < vstate["best_loss"]:
                    vstate.update(best_step=step, best_loss=v, bad=0)
                    best = {k: t.detach().clone() for k, t in scored.state_dict().items()}
                else:
                    vstate["bad"] += 1
                    vstate["stopped"] = vstate["bad"] >= c.patience
                if vstate["stopped"]:
                    log.info("%s: early stop at step %d (best %d, validation loss %.4f)",
                             out, step, vstate["best_step"], vstate["best_loss"])
                    save()
            if step % c.checkpoint_every == 0 or step == end:
                save()
            if on_step is not None:
                on_step(step, loss_value, lr_at(step - 1, c))
    except KeyboardInterrupt:
        if between_steps:  # else a half-done step: the last periodic checkpoint stands
            save()
        raise
    rate = (step - start_step) / max(time.perf_counter() - t0, 1e-9)
    last = history[-1][1] if history else float("nan")
    if vstate is None:
        return TrainResult(out, step, last, rate)
    if _refits(c, vstate["rule"]) and vstate["best_step"]:
        if "refit" not in vstate:  # train on every window to the kept step, then record it
            if on_refit is not None:
                on_refit(vstate["best_step"])
            _refit(robot, out, human, pool, c, vstate["best_step"], meta.get("lineage"),
                   on_step)
            vstate["refit"] = {"dir": "refit", "step": vstate["best_step"]}
            save()
    return TrainResult(out, step, last, rate, bool(vstate["stopped"]), vstate["best_step"],
                       vstate["best_loss"], {k: vstate[k] for k in
                                             ("rule", "reason", "train_samples", "val_samples")},
                       (vstate.get("refit") or {}).get("step"))


def _refits(c: TrainConfig, rule: str) -> bool:
    """Whether a run of ``c`` whose validation split took ``rule`` ("episodes" or "windows")
    is trained again on every robot window to its kept step."""
    return c.refit == "always" or (c.refit == "fallback" and rule == "windows")


def _refit(robot, out: Path, human, pool, c: TrainConfig, step: int,
           lineage: dict | None, on_step=None) -> TrainResult:
    """The run of ``c`` without a validation split, on every robot window, to ``step``: the
    same seed, initial parameters and learning-rate schedule, so only the data differ."""
    log.info("%s: validation chose step %d; training again on every robot window to it "
             "(refit/)", out, step)
    return train(robot, out / "refit", human=human, pool=pool, lineage=lineage,
                 config=replace(c, patience=0, refit="never", checkpoint_every=step),
                 stop_at=step, on_step=on_step)


def _ema_copy(policy):
    """A frozen copy of ``policy`` that holds the moving average."""
    import copy

    ema = copy.deepcopy(policy)
    ema.requires_grad_(False)
    return ema


def _ema_pairs(ema, policy) -> tuple[list, list, list]:
    """The tensors :func:`_ema_update` reads, listed once (loading a state dict copies into
    these same tensors, so the lists stay valid): the average's parameters, the policy's, and
    (average, policy) buffer pairs."""
    return (list(ema.parameters()), list(policy.parameters()),
            list(zip(ema.buffers(), policy.buffers(), strict=True)))


def _ema_update(pairs: tuple[list, list, list], decay: float) -> None:
    """``ema ← decay · ema + (1 − decay) · policy``, parameter by parameter (buffers copied);
    ``pairs`` from :func:`_ema_pairs`."""
    import torch

    ema_params, params, buffers = pairs
    with torch.no_grad():
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        for b_ema, b in buffers:
            b_ema.copy_(b)


def _val_tensors(val: ChunkSource, norm: NormStats, c: TrainConfig):
    """The fixed validation batch: a seeded subset of ``val`` as normalised tensors."""
    rng = np.random.default_rng([c.seed, 15485863])
    idx = np.arange(len(val))
    if len(idx) > c.val_samples:
        idx = np.sort(rng.choice(len(idx), c.val_samples, replace=False))
    return batch_tensors(val.gather(idx), norm)


def _val_loss(policy, val_batch, c: TrainConfig) -> float:
    """Flow-matching loss on the validation batch, averaged over ``val_draws`` fixed (τ, ε)
    draws (the same at every check, so checks differ only by the parameters)."""
    import torch

    from simdex.train.flow import flow_loss

    actions, mask, obs = val_batch
    gen = torch.Generator().manual_seed(_seed_of(c.seed, 32452843))
    policy.train(False)
    with torch.no_grad():
        v = float(np.mean([flow_loss(policy, actions, mask, obs, gen).item()
                           for _ in range(c.val_draws)]))
    policy.train(True)
    return v


def _open_sources(robot: str | Path, human: str | Path | None, pool: str | Path | None,
                  c: TrainConfig) -> tuple[list[ChunkSource | None], dict]:
    """The robot and human streams (human None without a run) and the resolved input paths."""
    inputs = {"robot": str(Path(robot).resolve()), "human": None, "pool": None}
    sources: list[ChunkSource | None] = [None, None]
    sources[ROBOT_STREAM] = ChunkSource(open_robot(robot), images=c.images,
                                        image_size=c.policy.image_size)
    if human is not None:
        pool_store, samples = load_mined(human, pool)
        rate = human_playback(sources[ROBOT_STREAM].store, c)
        sources[HUMAN_STREAM] = ChunkSource(pool_store, samples, images=c.images,
                                            image_size=c.policy.image_size, playback=rate)
        inputs.update(human=str(Path(human).resolve()), pool=str(pool_store.path.resolve()),
                      human_playback=rate)
    return sources, inputs


def _resume_meta(out: Path, c: TrainConfig, inputs: dict) -> dict | None:
    """The saved model.json when ``out`` holds a compatible run; None for a new directory."""
    if not (out / "model.json").exists():
        return None
    meta = read_model_json(out)
    # the saved settings read as a config, so a setting added since holds its default there
    saved, now = TrainConfig.from_dict(meta["train"]).to_dict(), c.to_dict()
    # the playback setting is compared as resolved, among the inputs (runs from before it
    # existed read human windows at their own pace)
    diff = sorted(k for k in now if k not in RESUMABLE_CHANGES + ("human_playback",)
                  and saved.get(k) != now[k])
    old = {"human_playback": 1.0} if meta["inputs"].get("human") else {}
    diff += sorted(k for k in inputs if {**old, **meta["inputs"]}.get(k) != inputs[k])
    if diff:
        raise SimdexError(f"{out}: holds a run with other {', '.join(diff)}; "
                          "choose another --out to start a new run")
    return meta


def read_model_json(model: str | Path) -> dict:
    path = Path(model) / "model.json"
    if not path.exists():
        raise InputError(str(path), "no model.json: not a simdex model directory")
    meta = read_json(path)
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputError(str(path), f"format {meta.get('format')!r} version "
                         f"{meta.get('version')!r}, expected {FORMAT!r} {VERSION}")
    try:
        PolicyConfig.from_dict(meta["policy"])
    except (KeyError, TypeError, AttributeError, SimdexError) as e:
        detail = "no policy settings" if isinstance(e, KeyError) else str(e)
        raise InputError(str(path), f"unusable policy settings: {detail}") from None
    return meta


def _save(out: Path, policy, optim, c: TrainConfig, norm: NormStats, sampler: StreamSampler,
          inputs: dict, step: int, history: list, val: dict | None = None,
          best: dict | None = None, lineage: dict | None = None, ema=None) -> None:
    """Write a checkpoint; model.json last, then remove older checkpoints."""
    from safetensors.torch import save_file

    rel = Path("checkpoints") / f"step-{step:07d}"
    ck = out / rel
    ck.mkdir(parents=True, exist_ok=True)
    opt = optim.state_dict()
    moments = {f"{i}.{k}": v.contiguous() for i, st in opt["state"].items()
               for k, v in st.items()}
    files = {"model": rel / "model.safetensors", "optimizer": rel / "optimizer.safetensors"}
    parts = [("model", policy.state_dict()), ("optimizer", moments)]
    if ema is not None:
        files["ema"] = rel / "ema.safetensors"
        parts.append(("ema", ema.state_dict()))
    if best is not None:  # early stopping: the parameters of the best validation check
        files["best"] = Path("best") / "model.safetensors"
        (out / "best").mkdir(parents=True, exist_ok=True)
        parts.append(("best", best))
    for name, tensors in parts:
        tmp = out / files[name].with_name(f".{files[name].name}.tmp")
        try:
            save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp))
        except Exception as e:
            tmp.unlink(missing_ok=True)
            if "(os error 28)" in str(e) or "(os error 122)" in str(e):  # ENOSPC, EDQUOT
                raise disk_full(out / files[name], sum(
                    v.numel() * v.element_size() for v in tensors.values())) from None
            raise
        os.replace(tmp, out / files[name])
    atomic_write_json(out / "model.json", {
        "format": FORMAT, "version": VERSION, "step": step, "policy": c.policy.to_dict(),
        "train": c.to_dict(), "norm": norm.to_dict(), "sampler": sampler.state_dict(),
        "inputs": inputs, "history": history, "param_groups": opt["param_groups"],
        "files": {k: str(v) for k, v in files.items()}, **({"val": val} if val else {}),
        **({"lineage": lineage} if lineage else {}),
        "sha256": {k: sha256_file(out / v) for k, v in files.items()},
    })
    for old in (out / "checkpoints").iterdir():
        if old.name != rel.name:
            shutil.rmtree(old, ignore_errors=True)
    log.info("%s: checkpoint at step %d", out, step)


def _load_tensors(model: Path, meta: dict, name: str) -> dict:
    from safetensors.torch import load_file

    path = model / meta["files"][name]
    if not path.exists() or sha256_file(path) != meta["sha256"][name]:
        raise InputError(str(path), "missing or does not match its sha256 in model.json")
    return load_file(str(path))


def _load_checkpoint(model: Path, meta: dict, policy, optim) -> None:
    policy.load_state_dict(_load_tensors(model, meta, "model"))
    state: dict[int, dict] = {}
    for key, v in _load_tensors(model, meta, "optimizer").items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    optim.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def load_policy(model: str | Path, refit: bool = True):
    """A trained policy, ready for sampling.

    Parameters
    ----------
    model : model directory
    refit : the refit on every robot window where the run has one (``TrainConfig.refit``);
        False for the validated run's own kept parameters, which never trained on its
        held-out windows (the flywheel scores those windows)

    Returns
    -------
    policy : the reference policy in eval mode
    norm : :class:`NormStats` it was trained with
    meta : the model directory's model.json
    """
    from simdex.train.model import build_policy

    model = Path(model)
    meta = read_model_json(model)
    again = (meta.get("val") or {}).get("refit")
    if again and refit:  # the refit on every window (TrainConfig.refit)
        if not isinstance(again, dict) or again.get("dir") != "refit":
            raise InputError(str(model / "model.json"), f"val.refit is {again!r}, expected "
                             "the refit/ directory that simdex train writes")
        policy, norm, _ = load_policy(model / "refit")
        return policy, norm, meta
    policy = build_policy(PolicyConfig.from_dict(meta["policy"]))
    # with early stopping, the parameters of the best validation check; else their moving
    # average when one was kept
    files = meta["files"]
    name = "best" if "best" in files else "ema" if "ema" in files else "model"
    policy.load_state_dict(_load_tensors(model, meta, name))
    policy.train(False)  # inference mode
    return policy, NormStats.from_dict(meta["norm"]), meta
