"""The network: token embeddings, the gated cross-attention fusion, a transformer trunk and a
flow-matching action head (the study's eqs. 2-7, at small scale)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from evalharness.policies.learned.tokens import GEOMETRIC_DIM, N_POINTS, VISUAL_DIM

VARIANTS = ("baseline", "early_fusion", "late_fusion")
ACTION_DIM = 4


@dataclass(frozen=True)
class ModelConfig:
    variant: str
    tasks: tuple[str, ...]
    d_model: int = 64
    heads: int = 4
    layers: int = 2
    chunk: int = 4  # H: actions predicted per call
    euler_steps: int = 8  # K: integration steps at inference

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


class GatedCrossAttention(nn.Module):
    """Fuse geometric tokens G into policy tokens X (shapes (B, Px, D), (B, Pg, D)):

        Q = X W_Q, K = G W_K, V = G W_V, Y = softmax(Q K^T / sqrt(d)) V   (multi-head)
        Z = Y W_O,  A = tanh(X W_A + b_A),  X~ = X + A * Z

    The gate's weights and bias start at zero, so the module starts as the identity and the
    geometric information is let in gradually (tanh(0) = 0 exactly)."""

    def __init__(self, d_model: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)  # W_Q/K/V and W_O
        self.gate = nn.Linear(d_model, d_model)
        nn.init.zeros_(self.gate.weight)
        nn.init.zeros_(self.gate.bias)

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        z, _ = self.attn(x, g, g, need_weights=False)
        return x + torch.tanh(self.gate(x)) * z


class FlowPolicyNet(nn.Module):
    """Visual tokens (+ geometric tokens) + task -> velocity field over action chunks."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"unknown variant {cfg.variant!r}")
        self.cfg = cfg
        d = cfg.d_model
        self.embed_visual = nn.Linear(VISUAL_DIM, d)
        self.pos_visual = nn.Parameter(torch.zeros(N_POINTS + 1, d))  # + the task token
        self.task_embed = nn.Embedding(len(cfg.tasks), d)
        nn.init.normal_(self.pos_visual, std=0.02)
        if cfg.variant != "baseline":
            self.embed_geometric = nn.Linear(GEOMETRIC_DIM, d)
            self.pos_geometric = nn.Parameter(torch.zeros(N_POINTS, d))
            nn.init.normal_(self.pos_geometric, std=0.02)
            self.fusion = GatedCrossAttention(d, cfg.heads)
        layer = nn.TransformerEncoderLayer(
            d, cfg.heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True
        )
        self.trunk = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        flat = cfg.chunk * ACTION_DIM
        self.head = nn.Sequential(
            nn.Linear(d + flat + 1, 256),
            nn.GELU(),
            nn.Linear(256, 256),
            nn.GELU(),
            nn.Linear(256, flat),
        )

    def condition(
        self, visual: torch.Tensor, geometric: torch.Tensor | None, task: torch.Tensor
    ) -> torch.Tensor:
        """The conditioning vector (B, D) from tokens (B, 4, 7), (B, 4, 8) and task ids (B,)."""
        x = torch.cat([self.embed_visual(visual), self.task_embed(task)[:, None]], dim=1)
        x = x + self.pos_visual
        g = None
        if self.cfg.variant != "baseline":
            assert geometric is not None
            g = self.embed_geometric(geometric) + self.pos_geometric
        if self.cfg.variant == "early_fusion":
            x = self.fusion(x, g)
        x = self.trunk(x)
        if self.cfg.variant == "late_fusion":
            x = self.fusion(x, g)
        return x.mean(dim=1)

    def velocity(self, cond: torch.Tensor, noisy: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """v_theta(a^k, cond, k): (B, D), (B, H, 4), (B,) -> (B, H, 4)."""
        inp = torch.cat([cond, noisy.flatten(1), k[:, None]], dim=1)
        return self.head(inp).view_as(noisy)

    def loss(
        self,
        visual: torch.Tensor,
        geometric: torch.Tensor | None,
        task: torch.Tensor,
        actions: torch.Tensor,
        eps: torch.Tensor,
        k: torch.Tensor,
    ) -> torch.Tensor:
        """Flow matching (eq. 2): a^k = k a + (1 - k) eps; || v(a^k, k) - (eps - a) ||^2."""
        noisy = k[:, None, None] * actions + (1 - k[:, None, None]) * eps
        target = eps - actions
        v = self.velocity(self.condition(visual, geometric, task), noisy, k)
        return ((v - target) ** 2).mean()

    @torch.no_grad()
    def sample(
        self,
        visual: torch.Tensor,
        geometric: torch.Tensor | None,
        task: torch.Tensor,
        eps: torch.Tensor,
    ) -> torch.Tensor:
        """Integrate K Euler steps from the given noise eps (B, H, 4) at k = 0 to k = 1:
        d a^k / dk = a - eps = -v."""
        cond = self.condition(visual, geometric, task)
        a = eps
        steps = self.cfg.euler_steps
        for i in range(steps):
            k = torch.full((a.shape[0],), i / steps, dtype=a.dtype)
            a = a - self.velocity(cond, a, k) / steps
        return a
