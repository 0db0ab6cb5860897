"""The networks: token embeddings, the gated cross-attention fusion, a transformer trunk and a
flow-matching action head (the study's eqs. 2-7, at small scale); and an image variant, a small
CNN on one camera with the same flow-matching head."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import torch
from torch import nn

from evalharness.policies.learned.tokens import GEOMETRIC_DIM, N_POINTS, VISUAL_DIM

VARIANTS = ("baseline", "early_fusion", "late_fusion", "image_flow")
IMAGE_VARIANTS = ("image_flow",)
ACTION_DIM = 4
PROPRIO_DIM = 4  # the image policy's state: hand position (obs[0:3]) and gripper opening (obs[3])


@dataclass(frozen=True)
class ModelConfig:
    variant: str
    tasks: tuple[str, ...]
    d_model: int = 64
    heads: int = 4
    layers: int = 2
    chunk: int = 4  # H: actions predicted per call
    euler_steps: int = 8  # K: integration steps at inference
    camera: str = ""  # image variants: the camera they read (`<camera>_image`)
    image_size: int = 0  # ... and its side in pixels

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


def flow_head(d_model: int, chunk: int) -> nn.Sequential:
    """The action head: v_theta(a^k, cond, k) as an MLP over (cond, flattened a^k, k)."""
    flat = chunk * ACTION_DIM
    return nn.Sequential(
        nn.Linear(d_model + flat + 1, 256),
        nn.GELU(),
        nn.Linear(256, 256),
        nn.GELU(),
        nn.Linear(256, flat),
    )


class FlowMatching(nn.Module):
    """Flow matching over action chunks given a conditioning vector (B, D): subclasses build
    ``self.head = flow_head(...)`` and compute the vector from their inputs (``condition``)."""

    cfg: ModelConfig
    head: nn.Sequential
    condition: Callable[..., torch.Tensor]  # the subclass's inputs -> (B, D)

    def loss(
        self,
        inputs: Sequence[torch.Tensor | None],
        actions: torch.Tensor,
        eps: torch.Tensor,
        k: torch.Tensor,
    ) -> torch.Tensor:
        """Flow matching (eq. 2) conditioned on `inputs` (the subclass's `condition`)."""
        return self.flow_loss(self.condition(*inputs), actions, eps, k)

    def sample(self, inputs: Sequence[torch.Tensor | None], eps: torch.Tensor) -> torch.Tensor:
        """An action chunk (B, H, 4) integrated from the noise eps, conditioned on `inputs`."""
        with torch.no_grad():
            return self.integrate(self.condition(*inputs), eps)

    def velocity(self, cond: torch.Tensor, noisy: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """v_theta(a^k, cond, k): (B, D), (B, H, 4), (B,) -> (B, H, 4)."""
        inp = torch.cat([cond, noisy.flatten(1), k[:, None]], dim=1)
        return self.head(inp).view_as(noisy)

    def flow_loss(
        self, cond: torch.Tensor, actions: torch.Tensor, eps: torch.Tensor, k: torch.Tensor
    ) -> torch.Tensor:
        """Flow matching (eq. 2): a^k = k a + (1 - k) eps; || v(a^k, k) - (eps - a) ||^2."""
        noisy = k[:, None, None] * actions + (1 - k[:, None, None]) * eps
        target = eps - actions
        v = self.velocity(cond, noisy, k)
        return ((v - target) ** 2).mean()

    def integrate(self, cond: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Integrate K Euler steps from the given noise eps (B, H, 4) at k = 0 to k = 1:
        d a^k / dk = a - eps = -v."""
        a = eps
        steps = self.cfg.euler_steps
        for i in range(steps):
            k = torch.full((a.shape[0],), i / steps, dtype=a.dtype)
            a = a - self.velocity(cond, a, k) / steps
        return a


class FlowPolicyNet(FlowMatching):
    """Visual tokens (+ geometric tokens) + task -> velocity field over action chunks."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.variant not in VARIANTS or cfg.variant in IMAGE_VARIANTS:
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
        self.head = flow_head(d, cfg.chunk)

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


class SpatialSoftmax(nn.Module):
    """Feature maps (B, C, H, W) -> the expected image position of each channel's activation
    (B, 2C) in [-1, 1]: where things are, which is what a manipulation policy needs from a
    camera (Levine et al. 2016; robomimic's image encoders use it too)."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, c, h, w = features.shape
        weights = torch.softmax(features.flatten(2), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, dtype=features.dtype)
        xs = torch.linspace(-1.0, 1.0, w, dtype=features.dtype)
        x = (weights.sum(dim=2) * xs).sum(dim=-1)
        y = (weights.sum(dim=3) * ys).sum(dim=-1)
        return torch.cat([x, y], dim=1)


class ImageFlowNet(FlowMatching):
    """One camera image (B, 3, S, S) in [0, 1], the hand's position and gripper opening (B, 4)
    and the task -> velocity field over action chunks. The encoder is three convolutions and a
    spatial softmax (32 keypoints); nothing of the objects' or the goal's position comes from
    the state vector: the policy must see them."""

    KEYPOINTS = 32

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.variant not in IMAGE_VARIANTS:
            raise ValueError(f"unknown image variant {cfg.variant!r}")
        if not cfg.camera or cfg.image_size < 16:
            raise ValueError(f"an image model needs a camera and an image size, got {cfg}")
        self.cfg = cfg
        d = cfg.d_model
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(32, self.KEYPOINTS, 3, stride=1, padding=1),
            SpatialSoftmax(),
        )
        self.embed = nn.Linear(2 * self.KEYPOINTS + PROPRIO_DIM, d)
        self.task_embed = nn.Embedding(len(cfg.tasks), d)
        self.trunk = nn.Sequential(nn.GELU(), nn.Linear(d, d), nn.GELU())
        self.head = flow_head(d, cfg.chunk)

    def condition(
        self, image: torch.Tensor, proprio: torch.Tensor, task: torch.Tensor
    ) -> torch.Tensor:
        """(B, D) from images (B, 3, S, S), proprioception (B, 4) and task ids (B,)."""
        x = torch.cat([self.encoder(image), proprio], dim=1)
        return self.trunk(self.embed(x) + self.task_embed(task))


def build_net(cfg: ModelConfig) -> FlowPolicyNet | ImageFlowNet:
    """The network of a model config: the image model or the token model."""
    return ImageFlowNet(cfg) if cfg.variant in IMAGE_VARIANTS else FlowPolicyNet(cfg)


def image_input(images: torch.Tensor) -> torch.Tensor:
    """Camera frames (B, S, S, 3) uint8, upright, as the network's input (B, 3, S, S) in [0, 1]."""
    return images.permute(0, 3, 1, 2).to(torch.float32) / 255.0
