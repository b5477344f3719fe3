"""Train a LeRobot policy (ACT, diffusion) on a simdex export with the two weighted streams and
the masked loss of SiMDex §3.3.

    python -m simdex.integrations.lerobot_train --dataset out/lerobot --policy act \\
        --steps 20000 --batch-size 8 --out out/act

``lerobot-train`` cannot do this: each policy computes its own loss inside ``policy.forward``
(ACT's L1 + KL, diffusion's noise MSE) with no place for a per-dim mask, and its sampler draws
frames uniformly (human frames are 2.4 % of a G1 export). So this loop keeps everything else of
LeRobot's (``make_policy``, its pre/post-processors with the export's valid-only
``meta/stats.json``, the policy's optimiser and scheduler presets, ``save_pretrained``) and
changes two things:

- **Sampler.** :func:`simdex.integrations.lerobot.stream_sampler`: sample starts only, the robot
  and human streams drawn ``1 : human_weight`` (the paper's 1:1).
- **Loss.** :func:`policy_loss` is the policy's own loss with ``mask.action`` applied (human
  rows never supervise the 46 robot dims): ACT's masked L1 plus its KL term; diffusion's masked
  MSE on its target (noise or sample). LeRobot's preprocessor drops keys it does not know, so the
  mask is taken from the raw batch, with ``delta_timestamps`` equal to the action's; masked
  entries are set to 0 after normalising (:func:`prepare`).

pi0 is not supported: its processor loads the PaliGemma tokenizer (and its training the 3B
weights) from the Hugging Face hub, so it cannot run offline.

The output folder holds ``pretrained_model/`` in LeRobot's layout (config, weights, processors:
``PreTrainedPolicy.from_pretrained`` and ``lerobot-eval --policy.path`` load it) and
``train.json`` (settings, per-step losses, the drawn stream fractions). Needs ``lerobot``
(0.4.x), which simdex does not depend on: ``make venv-lerobot`` builds an environment with both.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from simdex.errors import SimdexError
from simdex.integrations.lerobot import HUMAN, masked_loss, stream_sampler

log = logging.getLogger(__name__)

POLICIES = ("act", "diffusion")
ACT_DEFAULTS = {"chunk_size": 30, "n_action_steps": 30,  # the paper's 30-step chunks
                "pretrained_backbone_weights": None}     # ImageNet weights need a download
MASK = "mask.action"
MASKED = {"action": MASK, "observation.state": "mask.state"}  # feature -> its mask


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`train` (recorded in ``train.json``).

    Attributes
    ----------
    policy : "act" or "diffusion"
    steps, batch_size : optimiser steps, frames per batch
    human_weight : the human stream's draw weight against the robot stream's 1
    seed : seeds torch and the sampler
    device : torch device of the policy ("cpu", "cuda")
    num_workers : DataLoader workers
    video_backend : LeRobot's video decoder ("pyav", "torchcodec"); None for LeRobot's default
    overrides : policy config fields, e.g. ``{"dim_model": 64}`` (ACT defaults: ACT_DEFAULTS)
    """

    policy: str = "act"
    steps: int = 1000
    batch_size: int = 8
    human_weight: float = 1.0
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0
    video_backend: str | None = "pyav"
    overrides: dict = field(default_factory=dict)


@dataclass
class TrainResult:
    """What :func:`train` did: ``losses`` per step, ``human_fraction`` of the drawn frames."""

    out: Path
    losses: list[float]
    human_fraction: float
    seconds: float


def policy_loss(policy, batch: dict, mask) -> tuple:
    """The policy's own training loss with the action mask applied.

    Parameters
    ----------
    policy : a LeRobot ``ACTPolicy`` or ``DiffusionPolicy`` (``policy.name``)
    batch : the preprocessed (normalised) batch: ``action`` (B, T, 88), ``action_is_pad``
        (B, T), the policy's observation keys
    mask : bool (B, T, 88), ``mask.action`` for the same frames as ``batch["action"]``

    Returns
    -------
    (loss, info): a scalar tensor, and a dict of floats for logging. Masked entries get exactly
    zero gradient: the action head's rows of the 46 robot dims learn nothing from human rows.
    """
    import torch

    name = getattr(policy, "name", type(policy).__name__)
    cfg = policy.config
    if name == "act":
        batch = dict(batch)
        if cfg.image_features:
            batch["observation.images"] = [batch[k] for k in cfg.image_features]
        pred, (mu, log_sigma_x2) = policy.model(batch)                  # (B, T, 88)
        l1 = masked_loss(pred, {**batch, MASK: mask}, error="l1")
        info = {"l1_loss": l1.item()}
        if not cfg.use_vae:
            return l1, info
        # ACT's KL term, unchanged: it concerns the latent, not the action dims
        kld = (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1).mean()
        info["kld_loss"] = kld.item()
        return l1 + cfg.kl_weight * kld, info
    if name == "diffusion":
        batch = dict(batch)
        if cfg.image_features:
            for k in cfg.image_features:
                if cfg.n_obs_steps == 1 and batch[k].ndim == 4:
                    batch[k] = batch[k].unsqueeze(1)
            batch["observation.images"] = torch.stack([batch[k] for k in cfg.image_features],
                                                      dim=-4)
        pred, target = _diffusion_pred(policy.diffusion, batch)          # (B, horizon, 88)
        terms = {"action": target, MASK: mask}
        if cfg.do_mask_loss_for_padding:
            terms["action_is_pad"] = batch["action_is_pad"]
        loss = masked_loss(pred, terms)
        return loss, {"mse_loss": loss.item()}
    raise SimdexError(f"policy {name!r}: the masked loss supports {', '.join(POLICIES)}")


def _diffusion_pred(model, batch: dict) -> tuple:
    """``DiffusionModel.compute_loss`` up to its loss: (prediction, target), (B, horizon, D)."""
    import torch

    global_cond = model._prepare_global_conditioning(batch)            # (B, cond)
    trajectory = batch["action"]
    eps = torch.randn(trajectory.shape, device=trajectory.device)
    t = torch.randint(0, model.noise_scheduler.config.num_train_timesteps,
                      (trajectory.shape[0],), device=trajectory.device).long()
    noisy = model.noise_scheduler.add_noise(trajectory, eps, t)
    pred = model.unet(noisy, t, global_cond=global_cond)
    kind = model.config.prediction_type
    if kind not in ("epsilon", "sample"):
        raise SimdexError(f"diffusion prediction_type {kind!r}: 'epsilon' or 'sample'")
    return pred, (eps if kind == "epsilon" else trajectory)


def prepare(pre, raw: dict, device) -> tuple[dict, object]:
    """LeRobot's preprocessing of a raw batch, then masked entries set to 0 (the valid mean).

    Masked dims hold 0 in the export, which normalising moves to ``-mean / std`` of the robot's
    values (tens of stds on some dims); after this they sit at the mean, so human rows do not
    feed the policy extreme robot-state inputs. Returns (batch, mask.action (B, T, 88) bool).
    """
    import torch

    batch = pre(raw)
    for key, mask in MASKED.items():
        if key in batch and mask in raw:
            m = raw[mask].to(device=batch[key].device, dtype=torch.bool)
            batch[key] = torch.where(m, batch[key], torch.zeros_like(batch[key]))
    return batch, raw[MASK].to(device=batch["action"].device, dtype=torch.bool)


def make_policy_and_data(dataset: str | Path, cfg: TrainConfig):
    """LeRobot's policy, processors and dataset for an export (delta timestamps from the policy,
    ``mask.action`` given the action's). Returns (policy, preprocessor, postprocessor, ds)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    if cfg.policy not in POLICIES:
        raise SimdexError(f"--policy {cfg.policy}: one of {', '.join(POLICIES)}")
    root = Path(dataset)
    if not (root / "meta" / "info.json").is_file():
        raise SimdexError(f"{root}: no meta/info.json (not a simdex export)")
    meta = LeRobotDatasetMetadata(root.name, root=root)
    if MASK not in meta.features:
        raise SimdexError(f"{root}: no {MASK} feature (not a simdex export)")
    options = {**(ACT_DEFAULTS if cfg.policy == "act" else {}), **cfg.overrides}
    try:
        pcfg = make_policy_config(cfg.policy, device=cfg.device, push_to_hub=False, **options)
    except TypeError as e:  # an unknown --set field
        raise SimdexError(f"{cfg.policy} policy config: {e}") from e
    policy = make_policy(pcfg, ds_meta=meta)
    pre, post = make_pre_post_processors(pcfg, dataset_stats=meta.stats)
    delta = resolve_delta_timestamps(pcfg, meta) or {}
    for key, mask in MASKED.items():
        if key in delta:
            delta[mask] = delta[key]
    ds = LeRobotDataset(root.name, root=root, delta_timestamps=delta,
                        video_backend=cfg.video_backend)
    return policy, pre, post, ds


def train(dataset: str | Path, out: str | Path, cfg: TrainConfig | None = None,
          overwrite: bool = False, progress=None) -> TrainResult:
    """Train a LeRobot policy on export ``dataset`` with the stream sampler and masked loss.

    Parameters
    ----------
    dataset : a ``simdex export lerobot`` folder
    out : the folder to write (``pretrained_model/``, ``train.json``), built beside it and moved
        into place at the end
    cfg : :class:`TrainConfig`
    overwrite : replace an existing ``out``
    progress : called as ``progress(step, steps)``

    Raises
    ------
    SimdexError
        When ``out`` exists without ``overwrite``, the policy is unsupported or the dataset is
        not an export.
    """
    import torch

    cfg = cfg or TrainConfig()
    out = Path(out)
    if out.exists() and not overwrite:
        raise SimdexError(f"{out}: exists (pass overwrite to replace it)")
    torch.manual_seed(cfg.seed)
    policy, pre, post, ds = make_policy_and_data(dataset, cfg)
    sampler = stream_sampler(dataset, cfg.human_weight, cfg.steps * cfg.batch_size, cfg.seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, sampler=sampler,
                                         num_workers=cfg.num_workers, drop_last=True)
    pcfg = policy.config
    opt_cfg = pcfg.get_optimizer_preset()
    opt = opt_cfg.build(policy.get_optim_params())
    sched_cfg = pcfg.get_scheduler_preset()
    sched = sched_cfg.build(opt, cfg.steps) if sched_cfg is not None else None
    policy.train()
    losses, human, drawn, t0 = [], 0, 0, time.perf_counter()
    for step, raw in enumerate(loader, 1):
        human += int((raw["source"] == HUMAN).sum())
        drawn += len(raw["source"])
        loss, info = policy_loss(policy, *prepare(pre, raw, pcfg.device))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm)
        opt.step()
        if sched is not None:
            sched.step()
        losses.append(float(loss.item()))
        log.info("step %d/%d loss %.4f %s", step, cfg.steps, losses[-1], info)
        if progress:
            progress(step, cfg.steps)
    seconds = time.perf_counter() - t0
    staging = out.parent / f".{out.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    policy.save_pretrained(staging / "pretrained_model")
    pre.save_pretrained(staging / "pretrained_model")
    post.save_pretrained(staging / "pretrained_model")
    record = {"dataset": str(Path(dataset).resolve()), "config": asdict(cfg),
              "losses": losses, "human_fraction": human / max(drawn, 1), "seconds": seconds}
    (staging / "train.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    if out.exists():
        shutil.rmtree(out)
    staging.rename(out)
    return TrainResult(out, losses, human / max(drawn, 1), seconds)


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE")
    return key, _literal(value)


_PY_WORDS = {"True": True, "False": False, "None": None}


def _literal(value: str) -> object:
    """A ``--set`` value parsed as JSON (numbers, true/false/null, lists), Python's True, False,
    None and ``(a, b)`` tuples too; anything else is a plain string. Never evaluated."""
    if value in _PY_WORDS:
        return _PY_WORDS[value]
    tuple_ = value.startswith("(") and value.endswith(")")
    try:
        got = json.loads("[" + value[1:-1].rstrip().rstrip(",") + "]" if tuple_ else value)
    except ValueError:
        return value
    return tuple(got) if tuple_ else got


def main(argv: list[str] | None = None) -> int:
    from simdex.cli.common import nonneg_float, nonneg_int, positive_int

    p = argparse.ArgumentParser(prog="python -m simdex.integrations.lerobot_train",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="the simdex export (LeRobot v3.0 folder)")
    p.add_argument("--out", required=True, help="output folder (pretrained_model/, train.json)")
    p.add_argument("--policy", choices=POLICIES, default="act", help="LeRobot policy type")
    p.add_argument("--steps", type=positive_int, default=1000,
                   help="optimiser steps (default 1000)")
    p.add_argument("--batch-size", type=positive_int, default=8,
                   help="frames per batch (default 8)")
    p.add_argument("--human-weight", type=nonneg_float, default=1.0,
                   help="human stream weight against the robot stream's 1 (default 1: 1:1)")
    p.add_argument("--seed", type=int, default=0, help="seed of torch and the sampler")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--num-workers", type=nonneg_int, default=0,
                   help="DataLoader workers (default 0)")
    p.add_argument("--video-backend", default="pyav",
                   help="LeRobot video decoder: pyav (default) or torchcodec")
    p.add_argument("--set", dest="overrides", action="append", type=_override, default=[],
                   metavar="KEY=VALUE", help="a policy config field, e.g. --set dim_model=64 "
                   "(repeatable; values parsed as Python literals)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    cfg = TrainConfig(policy=a.policy, steps=a.steps, batch_size=a.batch_size,
                      human_weight=a.human_weight, seed=a.seed, device=a.device,
                      num_workers=a.num_workers, video_backend=a.video_backend,
                      overrides=dict(a.overrides))
    try:
        res = train(a.dataset, a.out, cfg, overwrite=a.overwrite)
    except SimdexError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = {"out": str(res.out), "steps": len(res.losses),
               "final_loss": res.losses[-1] if res.losses else None,
               "human_fraction": res.human_fraction, "seconds": res.seconds}
    print(json.dumps(summary) if a.json else
          f"{res.out}: {len(res.losses)} steps in {res.seconds:.1f} s, final loss "
          f"{summary['final_loss']:.4f}, human frames {res.human_fraction:.1%} of those drawn")
    return 0


if __name__ == "__main__":
    sys.exit(main())
