"""A small conditional transformer denoiser over 8 future poses (ReCogDrive-like, without a VLM).

Scene tokens (1 ego + ``num_agents`` agent + ``num_lanes`` lane tokens, width d) pass through
``scene_layers`` transformer encoder layers once per scene. The 8 trajectory tokens (a linear embedding
of the noisy normalised pose plus a learned position embedding) then go through ``num_layers`` blocks of
self-attention (over the 8 tokens), cross-attention (to the scene tokens) and an MLP, each modulated
adaLN-Zero style by the conditioning vector c = timestep embedding + command embedding + ego-status
embedding + pooled scene embedding. The head predicts eps (8, 3).

Sampling shares one scene encoding (and its cross-attention keys/values, see :class:`SceneContext`)
across the k samples of a (scene, intent) group, so the per-sample cost is only the 8-token blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fte_pipeline.planner.features import AGENT_DIM, EGO_DIM, FeatureConfig
from fte_pipeline.scene.datatypes import COMMANDS, NUM_FUTURE


@dataclass(frozen=True)
class ModelConfig:
    """Denoiser size (stored in checkpoints)."""

    d_model: int = 128
    num_heads: int = 4
    num_layers: int = 3
    scene_layers: int = 1
    ffn_mult: int = 2


@dataclass
class SceneContext:
    """Per-group scene encoding.

    Attributes:
        kv: per block, (keys, values) each (B, H, S, d / H).
        attn_mask: (B, 1, 1, S) bool, True where a scene token is real.
        cond: (B, d) command-independent part of the conditioning vector.
    """

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    attn_mask: torch.Tensor
    cond: torch.Tensor


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) diffusion steps -> (B, dim) sinusoidal embedding (sin | cos, base 10000)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.SiLU(), nn.Linear(d, d))


def _per_token(c: torch.Tensor) -> torch.Tensor:
    """(B, m) or (B, k, m) conditioning -> broadcastable over (B, k, 8, m)."""
    return c[:, None, None] if c.dim() == 2 else c[:, :, None]


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class DenoiserBlock(nn.Module):
    """Self-attention over the 8 tokens, cross-attention to the scene, MLP; adaLN-Zero modulated."""

    def __init__(self, d: int, heads: int, ffn_mult: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.self_out = nn.Linear(d, d)
        self.cross_q = nn.Linear(d, d)
        self.cross_kv = nn.Linear(d, 2 * d)
        self.cross_out = nn.Linear(d, d)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.GELU(approximate="tanh"), nn.Linear(ffn_mult * d, d))
        self.ada = nn.Linear(d, 9 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def scene_kv(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S, d) scene tokens -> keys and values (B, H, S, d / H)."""
        b, s, d = tokens.shape
        k, v = self.cross_kv(tokens).view(b, s, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, h: torch.Tensor, c: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], attn_mask: torch.Tensor) -> torch.Tensor:
        """h: (B, k, 8, d); c: (B, d) or per sample (B, k, d), SiLU-activated conditioning."""
        b, k, n, d = h.shape
        hd = d // self.heads
        mods = _per_token(self.ada(c)).chunk(9, dim=-1)
        x = _modulate(self.norm(h), mods[0], mods[1])
        q, kk, v = self.qkv(x).view(b * k, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, kk, v).transpose(1, 2).reshape(b, k, n, d)
        h = h + mods[2] * self.self_out(a)
        x = _modulate(self.norm(h), mods[3], mods[4])
        q = self.cross_q(x).view(b, k * n, self.heads, hd).transpose(1, 2)
        a = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=attn_mask).transpose(1, 2).reshape(b, k, n, d)
        h = h + mods[5] * self.cross_out(a)
        x = _modulate(self.norm(h), mods[6], mods[7])
        return h + mods[8] * self.ffn(x)


class TrajectoryDenoiser(nn.Module):
    """eps-prediction network: (x_t (B, k, 8, 3), t (B,) or (B, k), command (B,), SceneContext) -> (B, k, 8, 3)."""

    def __init__(self, model_cfg: ModelConfig, feature_cfg: FeatureConfig):
        super().__init__()
        d = model_cfg.d_model
        if d % model_cfg.num_heads:
            raise ValueError(f"d_model {d} is not divisible by num_heads {model_cfg.num_heads}")
        self.model_cfg, self.feature_cfg = model_cfg, feature_cfg
        self.ego_token = _mlp(EGO_DIM, d)
        self.agent_token = _mlp(AGENT_DIM, d)
        self.lane_token = _mlp(feature_cfg.lane_dim, d)
        self.kind_embed = nn.Parameter(torch.randn(3, d) * 0.02)
        self.scene_encoder = nn.ModuleList(
            nn.TransformerEncoderLayer(d, model_cfg.num_heads, model_cfg.ffn_mult * d, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(model_cfg.scene_layers)
        )
        self.ego_cond = _mlp(EGO_DIM, d)
        self.pool_cond = nn.Linear(d, d)
        self.time_cond = _mlp(d, d)
        self.command_embed = nn.Embedding(len(COMMANDS), d)
        self.pose_in = nn.Linear(3, d)
        self.pos_embed = nn.Parameter(torch.randn(NUM_FUTURE, d) * 0.02)
        self.blocks = nn.ModuleList(DenoiserBlock(d, model_cfg.num_heads, model_cfg.ffn_mult) for _ in range(model_cfg.num_layers))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Linear(d, 2 * d)
        self.head = nn.Linear(d, 3)
        for layer in (self.final_ada, self.head):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def encode_scene(
        self, ego: torch.Tensor, agents: torch.Tensor, agent_mask: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor
    ) -> SceneContext:
        """ego (B, EGO_DIM), agents (B, N, AGENT_DIM), lanes (B, M, lane_dim), masks bool -> SceneContext."""
        tokens = torch.cat(
            [
                self.ego_token(ego)[:, None] + self.kind_embed[0],
                self.agent_token(agents) + self.kind_embed[1],
                self.lane_token(lanes) + self.kind_embed[2],
            ],
            dim=1,
        )
        mask = torch.cat([torch.ones_like(agent_mask[:, :1]), agent_mask, lane_mask], dim=1)
        for layer in self.scene_encoder:
            tokens = layer(tokens, src_key_padding_mask=~mask)
        tokens = tokens * mask[..., None]
        pooled = tokens.sum(1) / mask.sum(1, keepdim=True)
        kv = [block.scene_kv(tokens) for block in self.blocks]
        return SceneContext(kv=kv, attn_mask=mask[:, None, None, :], cond=self.ego_cond(ego) + self.pool_cond(pooled))

    def condition(self, t: torch.Tensor, command: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
        """Steps t (B,) or per sample (B, k), command indices (B,) -> (B, d) or (B, k, d) SiLU-activated conditioning."""
        d = self.model_cfg.d_model
        base = ctx.cond + self.command_embed(command)
        temb = self.time_cond(timestep_embedding(t.reshape(-1), d)).view(*t.shape, d)
        return F.silu(base + temb if t.dim() == 1 else base[:, None] + temb)

    def forward(self, x: torch.Tensor, t: torch.Tensor, command: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
        c = self.condition(t, command, ctx)
        h = self.pose_in(x) + self.pos_embed
        for block, kv in zip(self.blocks, ctx.kv):
            h = block(h, c, kv, ctx.attn_mask)
        shift, scale = _per_token(self.final_ada(c)).chunk(2, dim=-1)
        return self.head(_modulate(self.final_norm(h), shift, scale))
