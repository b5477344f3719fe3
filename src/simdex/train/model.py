"""The policy interface and a small reference policy that trains on CPU in minutes.

The training loop, the sampler and ``simdex eval`` only ever call :meth:`Policy.velocity`, so any
model with that method (a π0-style VLA, a diffusion transformer) can be swapped in; everything it
sees is in normalised units (:class:`simdex.train.data.Normalizer`).

The reference policy (:class:`ChunkTransformer`) is a pre-norm transformer over the 30 action-chunk
tokens plus a few conditioning tokens: the flow time τ, the proprio state with its mask, the
instruction embedding and, when enabled, one token from a small image encoder.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

# torch at module level: the modules below subclass nn.Module. Nothing imports this module
# until a train or eval command runs, so ``simdex --help`` stays instant.
import torch
import torch.nn.functional as F
from torch import nn

from simdex.embed import EMBED_DIM
from simdex.errors import SimdexError
from simdex.layout import ACTION_DIM, HORIZON


@dataclass
class Observation:
    """What a policy sees at time t, batched (torch tensors).

    Attributes
    ----------
    state : float32 tensor of shape (B, 88)        normalised proprio state, 0 where masked
    state_mask : bool tensor of shape (B, 88)
    lang : float32 tensor of shape (B, 384)        instruction embedding
    image : float32 tensor of shape (B, 3, S, S) in [0, 1], or None when images are off
    image_valid : bool tensor of shape (B,), or None; False where the episode has no video
    """

    state: torch.Tensor
    state_mask: torch.Tensor
    lang: torch.Tensor
    image: torch.Tensor | None = None
    image_valid: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.state.shape[0])


class Policy(Protocol):
    """A velocity field over action chunks: the one method the trainer and evaluator call."""

    def velocity(self, x_tau: torch.Tensor, tau: torch.Tensor,
                 obs: Observation) -> torch.Tensor:
        """Predicted flow velocity.

        Parameters
        ----------
        x_tau : float32 tensor of shape (B, 30, 88)   noisy chunk at flow time τ
        tau : float32 tensor of shape (B,)            1 = pure noise, 0 = data
        obs : Observation of batch size B

        Returns
        -------
        float32 tensor of shape (B, 30, 88)
        """
        ...


@dataclass(frozen=True)
class PolicyConfig:
    """Size of the reference policy (defaults train at tens of steps/s on two CPU cores)."""

    d_model: int = 128
    n_layers: int = 3
    n_heads: int = 4
    d_ff: int = 512
    horizon: int = HORIZON
    action_dim: int = ACTION_DIM
    lang_dim: int = EMBED_DIM
    image: bool = False        # image features off by default
    image_size: int = 64
    patch: int = 1             # chunk timesteps per action token (a divisor of horizon)
    dropout: float = 0.0       # attention and residual dropout (nanoGPT's), in training only

    def __post_init__(self):
        for name in ("d_model", "n_layers", "n_heads", "d_ff", "horizon", "action_dim",
                     "lang_dim", "image_size", "patch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SimdexError(f"{name} must be a positive integer, not {v!r}")
        if not isinstance(self.image, bool):
            raise SimdexError(f"image must be true or false, not {self.image!r}")
        # the heads split d_model, and the time features are sin/cos pairs
        if self.d_model % self.n_heads or self.d_model % 2:
            raise SimdexError(f"d_model must be even and a multiple of n_heads "
                              f"{self.n_heads}, not {self.d_model}")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, int | float) \
                or not 0.0 <= self.dropout < 1.0:
            raise SimdexError(f"dropout must be in [0, 1), not {self.dropout!r}")
        if self.horizon % self.patch:
            raise SimdexError(f"patch must divide the horizon {self.horizon}, not {self.patch}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def _time_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features ``(B, dim)`` of τ ``(B,)`` over periods 1e-3 … 4 (as π0)."""
    half = dim // 2
    frac = torch.linspace(0.0, 1.0, half)
    period = 1e-3 * (4.0 / 1e-3) ** frac                   # (half,)
    ang = 2 * math.pi * tau[:, None] / period[None, :]      # (B, half)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class Block(nn.Module):
    """Pre-norm self-attention and MLP (nanoGPT's block, without the causal mask), with
    nanoGPT's attention and residual dropout ``p`` while training."""

    def __init__(self, d: int, n_heads: int, d_ff: int, p: float = 0.0):
        super().__init__()
        self.n_heads, self.p = n_heads, float(p)
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, d_ff), nn.GELU(), nn.Linear(d_ff, d))
        # no module (and no random draw) at p = 0, so such a policy trains as before dropout
        self.drop = nn.Dropout(self.p) if self.p > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=-1)             # (B, N, d) each
        q, k, v = (t.view(b, n, self.n_heads, -1).transpose(1, 2) for t in (q, k, v))
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.p if self.training else 0.0)     # (B, heads, N, d/heads)
        x = x + self.drop(self.proj(y.transpose(1, 2).reshape(b, n, d)))
        return x + self.drop(self.mlp(self.ln2(x)))


class ImageEncoder(nn.Module):
    """Four stride-2 convolutions and a global average: one token per frame."""

    def __init__(self, d: int):
        super().__init__()
        chans = (3, 16, 32, 64, 64)
        layers: list[nn.Module] = []
        for c_in, c_out in zip(chans[:-1], chans[1:], strict=True):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GELU()]
        self.net = nn.Sequential(*layers)
        self.out = nn.Linear(chans[-1], d)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.out(self.net(image).mean(dim=(2, 3)))           # (B, d)


class ChunkTransformer(nn.Module):
    """Reference policy; see the module docstring. Implements :class:`Policy`."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        c, d = config, config.d_model
        self.config = config
        # ``patch`` timesteps share one token (as a vision transformer's image patches): the
        # sequence, and so the cost of every layer, shrinks by that factor
        self.action_in = nn.Linear(c.patch * c.action_dim, d)
        self.pos = nn.Parameter(torch.randn(c.horizon // c.patch, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.state_in = nn.Linear(2 * c.action_dim, d)   # state and its mask
        self.lang_in = nn.Linear(c.lang_dim, d)
        self.image_in = ImageEncoder(d) if c.image else None
        self.blocks = nn.ModuleList(Block(d, c.n_heads, c.d_ff, c.dropout)
                                    for _ in range(c.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, c.patch * c.action_dim)

    def velocity(self, x_tau: torch.Tensor, tau: torch.Tensor,
                 obs: Observation) -> torch.Tensor:
        b, h, a = x_tau.shape
        p = self.config.patch
        t = self.time_mlp(_time_features(tau, self.config.d_model))       # (B, d)
        # τ is both a token and added to every action token, so no layer has to route it.
        act = self.action_in(x_tau.reshape(b, h // p, p * a)) + self.pos + t[:, None]
        #                                                                  (B, H / patch, d)
        state = torch.cat([obs.state, obs.state_mask.to(obs.state.dtype)], dim=-1)
        cond = [t, self.state_in(state), self.lang_in(obs.lang)]         # (B, d) each
        if self.image_in is not None and obs.image is not None:
            img = self.image_in(obs.image)                               # (B, d)
            if obs.image_valid is not None:
                img = img * obs.image_valid[:, None].to(img.dtype)
            cond.append(img)
        x = torch.cat([torch.stack(cond, dim=1), act], dim=1)           # (B, C + H, d)
        for block in self.blocks:
            x = block(x)
        out = self.head(self.ln_f(x[:, -act.shape[1]:]))         # (B, H / patch, patch · 88)
        return out.reshape(b, h, a)                                      # (B, H, 88)

    def forward(self, x_tau: torch.Tensor, tau: torch.Tensor,
                obs: Observation) -> torch.Tensor:
        return self.velocity(x_tau, tau, obs)


def build_policy(config: PolicyConfig) -> ChunkTransformer:
    """A freshly initialised reference policy (uses torch's global RNG; seed it first)."""
    return ChunkTransformer(config)
