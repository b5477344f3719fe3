"""Flow matching as π0 does it (SiMDex §3.3, "Training objective").

Training: draw ``τ ~ Beta(1.5, 1)`` scaled into ``(0.001, 1]``, noise ``ε ~ N(0, I)``, and regress
the velocity ``u = ε − a`` at ``x_τ = τ·ε + (1 − τ)·a``. The loss is the masked mean squared error
``Σ m (û − u)² / Σ m`` over the horizon and the 88 action dims, so human samples are supervised on
the 42 shared dims only. Inference integrates ``dx/dτ = û`` from noise at ``τ = 1`` to ``τ = 0`` in
10 Euler steps.

Every random draw takes an explicit :class:`torch.Generator`, so a training step is a pure function
of its seed and its batch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from simdex.train.model import Observation, Policy

TAU_MIN = 0.001
"""Smallest τ drawn in training (π0: ``Beta(1.5, 1) · 0.999 + 0.001``)."""
EULER_STEPS = 10


def sample_tau(n: int, generator: torch.Generator) -> torch.Tensor:
    """Flow times for a batch.

    ``Beta(1.5, 1)`` has CDF ``x^1.5``, so it is drawn by inverting the CDF of a uniform draw; this
    keeps every draw on the explicit generator (``torch.distributions.Beta`` takes none).

    Returns
    -------
    float32 tensor of shape (n,), values in (0.001, 1]
    """
    import torch

    u = 1.0 - torch.rand(n, generator=generator)  # (n,) in (0, 1], so the power is never 0
    return u.pow(1.0 / 1.5) * (1.0 - TAU_MIN) + TAU_MIN


def interpolate(actions: torch.Tensor, noise: torch.Tensor,
                tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The noisy chunk and its flow target.

    Parameters
    ----------
    actions : float tensor of shape (B, H, D)   ground-truth chunk ``a`` (normalised units)
    noise : float tensor of shape (B, H, D)     ``ε``
    tau : float tensor of shape (B,)

    Returns
    -------
    x_tau : float tensor of shape (B, H, D)     ``τ·ε + (1 − τ)·a``
    target : float tensor of shape (B, H, D)    ``u = ε − a``
    """
    t = tau[:, None, None]
    return t * noise + (1.0 - t) * actions, noise - actions


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``Σ m (û − u)² / Σ m``; 0 (not NaN) when nothing is valid.

    ``torch.where`` rather than a multiplication by the mask, so the gradient at a masked entry
    is exactly zero even where a placeholder is huge or not finite.

    Parameters
    ----------
    pred, target : float tensors of shape (B, H, D)
    mask : bool tensor of shape (B, H, D)

    Returns
    -------
    scalar float tensor
    """
    import torch

    diff = torch.where(mask, pred - target, 0.0)  # (B, H, D)
    return (diff * diff).sum() / mask.sum().clamp(min=1)


def flow_loss(policy: Policy, actions: torch.Tensor, mask: torch.Tensor, obs: Observation,
              generator: torch.Generator) -> torch.Tensor:
    """One flow-matching loss evaluation on a batch.

    Parameters
    ----------
    policy : anything with ``velocity(x_tau, tau, obs)`` (:class:`simdex.train.model.Policy`)
    actions : float32 tensor of shape (B, H, 88)   normalised chunk, 0 where masked
    mask : bool tensor of shape (B, H, 88)
    obs : :class:`simdex.train.model.Observation` of batch size B
    generator : draws τ and ε

    Returns
    -------
    scalar float tensor
    """
    import torch

    tau = sample_tau(actions.shape[0], generator)                            # (B,)
    noise = torch.randn(actions.shape, generator=generator, dtype=actions.dtype)  # (B, H, 88)
    x_tau, target = interpolate(actions, noise, tau)                         # (B, H, 88) each
    pred = policy.velocity(x_tau, tau, obs)                                  # (B, H, 88)
    return masked_mse(pred, target, mask)


def sample_chunk(policy: Policy, obs: Observation, shape: tuple[int, int, int],
                 generator: torch.Generator, steps: int = EULER_STEPS) -> torch.Tensor:
    """Integrate the learnt flow from noise (τ = 1) to an action chunk (τ = 0).

    Parameters
    ----------
    policy : anything with ``velocity(x_tau, tau, obs)``
    obs : observation of batch size B
    shape : (B, H, D)
    generator : draws the starting noise
    steps : Euler steps (10 as in π0)

    Returns
    -------
    float32 tensor of shape (B, H, D), normalised units
    """
    import torch

    x = torch.randn(shape, generator=generator)  # (B, H, D) at τ = 1
    dt = -1.0 / steps
    with torch.no_grad():
        for k in range(steps):
            tau = torch.full((shape[0],), 1.0 + k * dt)  # (B,)
            x = x + dt * policy.velocity(x, tau, obs)
    return x
