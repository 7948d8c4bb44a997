"""The trunk shared by the flow DiTs: timestep embedder, AdaLN-single, blocks, head, init, checkpointing.

Parameter names follow the official release (``t_embedder.mlp.{0,2}``, ``adaLN_modulation.1``,
``input_layer``, ``blocks.<i>.{modulation,norm2,self_attn,cross_attn,mlp}``, ``out_layer``), so official
state dicts load as they are.

Gradient checkpointing: in a training forward with gradients enabled, the first ``k`` blocks run under
``torch.utils.checkpoint`` (non-reentrant), where ``k`` is

- chosen per batch by ``memory_controller`` (a
  :class:`~trellis2.models.dit.elastic.LinearMemoryController`) from the batch's token count, when one
  is attached, or
- the fixed ``checkpoint_blocks`` (0 = none, ``num_blocks`` = all).

The choice of the last forward is exposed as ``last_checkpoint_blocks``, ``last_memory_ratio`` and
``last_num_tokens`` so a training system can log it and report the measured peak to the controller.
Checkpointing changes memory only: outputs and gradients are identical.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from trellis2.models.attention import get_attention_backend
from trellis2.models.dit.blocks import DiTBlock, TokenBatch
from trellis2.models.dit.elastic import LinearMemoryController, ratio_of_checkpoint_blocks
from trellis2.models.dit.embed import TimestepEmbedder

__all__ = ["INITIALIZATIONS", "FlowDiT"]

INITIALIZATIONS = ("scaled", "vanilla")


class FlowDiT(nn.Module):
    """Flow-matching DiT trunk on packed tokens (subclasses add the input layout)."""

    fsdp_units = (DiTBlock,)  # the FSDP units / activation-checkpointed blocks under trainer=fsdp

    def __init__(self, *, in_channels: int, out_channels: int, model_channels: int, cond_channels: int,
                 num_blocks: int, num_heads: int, mlp_ratio: float, qk_rms_norm: bool = True,
                 qk_rms_norm_cross: bool = True, attn_backend: str = "sdpa", initialization: str = "scaled",
                 checkpoint_blocks: int = 0):
        super().__init__()
        for key, value in (("in_channels", in_channels), ("out_channels", out_channels),
                           ("model_channels", model_channels), ("cond_channels", cond_channels),
                           ("num_blocks", num_blocks), ("num_heads", num_heads)):
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"{type(self).__name__}: {key} must be a positive int, got {value!r}")
        if model_channels % num_heads or (model_channels // num_heads) % 2:
            raise ValueError(f"{type(self).__name__}: model_channels {model_channels} must split into "
                             f"{num_heads} heads of an even width")
        if mlp_ratio <= 0:
            raise ValueError(f"{type(self).__name__}: mlp_ratio must be > 0, got {mlp_ratio}")
        if initialization not in INITIALIZATIONS:
            raise ValueError(f"{type(self).__name__}: initialization {initialization!r} unknown; "
                             f"known: {', '.join(INITIALIZATIONS)}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.model_channels = model_channels
        self.cond_channels = cond_channels
        self.num_blocks = num_blocks
        self.num_heads = num_heads
        self.head_dim = model_channels // num_heads
        self.attn_backend = attn_backend
        backend = get_attention_backend(attn_backend)
        self.checkpoint_blocks = checkpoint_blocks
        self.memory_controller: Optional[LinearMemoryController] = None
        self.last_checkpoint_blocks = 0
        self.last_memory_ratio = 1.0
        self.last_num_tokens = 0

        C = model_channels
        self.t_embedder = TimestepEmbedder(C)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))
        self.input_layer = nn.Linear(in_channels, C)
        self.blocks = nn.ModuleList(
            DiTBlock(C, cond_channels, num_heads, mlp_ratio, qk_rms_norm, qk_rms_norm_cross, backend)
            for _ in range(num_blocks))
        self.out_layer = nn.Linear(C, out_channels)
        self.initialize_weights(initialization)

    # --- checkpointing --------------------------------------------------------------------------------
    @property
    def checkpoint_blocks(self) -> int:
        return self._checkpoint_blocks

    @checkpoint_blocks.setter
    def checkpoint_blocks(self, k: int) -> None:
        if not isinstance(k, int) or not 0 <= k <= self.num_blocks:
            raise ValueError(f"checkpoint_blocks must be an int in [0, {self.num_blocks}], got {k!r}")
        self._checkpoint_blocks = k

    def set_grad_checkpointing(self, enabled: bool) -> None:
        """All blocks (True) or none (False) checkpointed; the spine's model contract."""
        self.checkpoint_blocks = self.num_blocks if enabled else 0

    def _choose_checkpoint_blocks(self, num_tokens: int) -> int:
        if not (self.training and torch.is_grad_enabled()):
            return 0
        if self.memory_controller is not None:
            return self.memory_controller.checkpoint_blocks(num_tokens, self.num_blocks)
        return self.checkpoint_blocks

    # --- init -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def initialize_weights(self, initialization: str = "scaled") -> None:
        """``scaled`` (official TRELLIS.2) or ``vanilla`` (xavier, TRELLIS v1); both zero the global
        modulation and the output layer, so a fresh model outputs exactly 0."""
        C, L = self.model_channels, self.num_blocks
        for m in self.modules():
            if isinstance(m, nn.Linear):
                if initialization == "scaled":
                    nn.init.normal_(m.weight, std=(2.0 / (5.0 * C)) ** 0.5)
                else:
                    nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        if initialization == "scaled":
            for blk in self.blocks:
                for lin in (blk.self_attn.to_out, blk.cross_attn.to_out, blk.mlp.mlp[2]):
                    nn.init.normal_(lin.weight, std=1.0 / (5.0 * L * C) ** 0.5)
            nn.init.normal_(self.input_layer.weight, std=1.0 / self.in_channels ** 0.5)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        nn.init.zeros_(self.adaLN_modulation[1].weight)
        nn.init.zeros_(self.adaLN_modulation[1].bias)
        nn.init.zeros_(self.out_layer.weight)
        nn.init.zeros_(self.out_layer.bias)

    # --- trunk ----------------------------------------------------------------------------------------
    def _check_cond(self, cond: torch.Tensor, batch_size: int) -> None:
        if cond.dim() != 3 or cond.shape[0] != batch_size or cond.shape[2] != self.cond_channels:
            raise ValueError(f"cond must be [B={batch_size}, L, {self.cond_channels}], got {tuple(cond.shape)}")

    def _check_t(self, t: torch.Tensor, batch_size: int) -> torch.Tensor:
        if not isinstance(t, torch.Tensor):
            t = torch.as_tensor(t, dtype=torch.float32)
        if t.dim() == 0:
            t = t.expand(batch_size)
        if t.shape != (batch_size,):
            raise ValueError(f"t must be [B={batch_size}] (1000·t), got shape {tuple(t.shape)}")
        return t

    def run_trunk(self, h: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, phases: Optional[torch.Tensor],
                  tokens: TokenBatch) -> torch.Tensor:
        """``h`` [N, C] embedded tokens -> [N, out] (blocks, parameter-free LayerNorm, out_layer)."""
        mod = self.adaLN_modulation(self.t_embedder(t))
        k = self._choose_checkpoint_blocks(h.shape[0])
        self.last_checkpoint_blocks = k
        self.last_memory_ratio = ratio_of_checkpoint_blocks(k, self.num_blocks)
        self.last_num_tokens = h.shape[0]
        for i, block in enumerate(self.blocks):
            if i < k:
                h = checkpoint(block, h, mod, cond, phases, tokens, use_reentrant=False)
            else:
                h = block(h, mod, cond, phases, tokens)
        h = F.layer_norm(h.float(), h.shape[-1:]).to(h.dtype)
        return self.out_layer(h)
