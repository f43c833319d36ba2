"""The recoverability-aware selector F_phi (paper Sec. 3.3, App. C), in torch.

Inputs are the frozen policy's ``encode`` features (D = ``feature_dim``, in place of the paper's
2900-d proxy-VQ): o_f (B, D), H_f (B, H, D) with a validity mask, C_f (B, C, D) with a validity mask.

    step projector    h_x = g_step(z(x)):  LN(D) -> Linear(D, 512) -> GELU -> Linear(512, 256) -> GELU
    pair projector    p_x = g_pair([h_o; h_x]):  LN(512) -> Linear(512, 512) -> GELU -> Linear(512, 256) -> GELU
    context encoder   16 learnable latents cross-attend to the history pair tokens, then 2 latent
                      self-attention blocks (8 heads, dropout 0.1, MLP ratio 4)
    candidate encoder 2 x (candidate self-attention, then candidates -> latents cross-attention)
    score head        s_i = Linear(LN(r_i)); padded slots get -1e9 (App. C.3); two critic heads Q_1, Q_2
                      of the same form for the one-step actor-critic stage (App. D.5)

One selector serves several suites: the first layer of the step projector (its LN and Linear(D, 512))
is per suite (``input_dims``: feature dims differ between suites' policies), the rest is shared.
"""

from __future__ import annotations

import torch
from torch import nn

from b2ff_policy.selector.config import SelectorConfig

MAX_SLOTS = 5  # |C_f| <= |Delta|; a sixth slot is b2ff-abstain's no-fix
NEG = -1e9  # the logit of an invalid / padded candidate slot (App. C.3)
__all__ = ["NEG", "Selector", "SelectorConfig", "count_parameters"]


class _Block(nn.Module):
    """Pre-norm attention block: x + Attn(LN(x), LN(kv)), then x + MLP(LN(x))."""

    def __init__(self, cfg: SelectorConfig, cross: bool) -> None:
        super().__init__()
        w = cfg.width
        self.cross = cross
        self.norm_q = nn.LayerNorm(w)
        self.norm_kv = nn.LayerNorm(w) if cross else None
        self.attn = nn.MultiheadAttention(w, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.norm_mlp = nn.LayerNorm(w)
        hidden = int(w * cfg.mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(w, hidden), nn.GELU(), nn.Dropout(cfg.dropout), nn.Linear(hidden, w), nn.Dropout(cfg.dropout)
        )
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None, kv_valid: torch.Tensor | None = None):
        q = self.norm_q(x)
        k = self.norm_kv(kv) if self.cross else q
        pad = None if kv_valid is None else ~kv_valid  # True = ignore
        a, _ = self.attn(q, k, k, key_padding_mask=pad, need_weights=False)
        x = x + self.drop(a)
        return x + self.mlp(self.norm_mlp(x))


def _head(width: int) -> nn.Sequential:
    return nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 1))


class Selector(nn.Module):
    """F_phi(c_i | o_f, H_f, C_f): a recoverability logit per candidate slot (App. C)."""

    def __init__(self, cfg: SelectorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w, sh = cfg.width, cfg.step_hidden
        # step projector: per-suite input layer, shared rest
        self.step_in = nn.ModuleDict({s: nn.Sequential(nn.LayerNorm(d), nn.Linear(d, sh)) for s, d in cfg.input_dims})
        self.step_out = nn.Sequential(nn.GELU(), nn.Linear(sh, w), nn.GELU())
        self.pair = nn.Sequential(
            nn.LayerNorm(2 * w), nn.Linear(2 * w, 2 * w), nn.GELU(), nn.Linear(2 * w, w), nn.GELU()
        )
        self.latents = nn.Parameter(torch.randn(cfg.latents, w) * 0.02)
        self.context_in = _Block(cfg, cross=True)
        self.context = nn.ModuleList([_Block(cfg, cross=False) for _ in range(cfg.context_blocks)])
        self.cand_self = nn.ModuleList([_Block(cfg, cross=False) for _ in range(cfg.candidate_blocks)])
        self.cand_cross = nn.ModuleList([_Block(cfg, cross=True) for _ in range(cfg.candidate_blocks)])
        self.score = _head(w)
        self.critics = nn.ModuleList([_head(w), _head(w)])
        # last, so the other weights are initialised alike with or without it; zero: starts as the paper's
        self.offset = nn.Embedding(len(cfg.offsets), w) if cfg.offset_embedding else None
        if self.offset is not None:
            nn.init.zeros_(self.offset.weight)
        # the no-fix option's step token h (in place of g_step of a candidate) and, with the offset
        # embedding, its own offset row; created last: the weights above are initialised as without it
        self.no_fix = nn.Parameter(torch.zeros(w)) if cfg.abstain_token else None
        if self.no_fix is not None and cfg.offset_embedding:
            self.offset = nn.Embedding(len(cfg.offsets) + 1, w)
            nn.init.zeros_(self.offset.weight)

    # -------------------------------------------------------------- projectors (stage 1 trains these)
    def step(self, suite: str, z: torch.Tensor) -> torch.Tensor:
        """h_x = g_step(z(x)): (..., D) -> (..., 256)."""
        if suite not in self.step_in:
            raise ValueError(f"this selector has no input layer for suite {suite!r}; it has {', '.join(self.step_in)}")
        return self.step_out(self.step_in[suite](z))

    def pair_tokens(self, h_o: torch.Tensor, h_x: torch.Tensor) -> torch.Tensor:
        """p_x = g_pair([h_o; h_x]): (B, 256), (B, N, 256) -> (B, N, 256)."""
        return self.pair(torch.cat([h_o[:, None].expand_as(h_x), h_x], dim=-1))

    # -------------------------------------------------------------- the selector
    def represent(
        self,
        suite: str,
        obs: torch.Tensor,
        history: torch.Tensor,
        history_valid: torch.Tensor,
        candidates: torch.Tensor,
        candidate_valid: torch.Tensor,
        offset_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """r_i: (B, C, 256) candidate representations under the recovery context. Padded slots (history
        or candidates) are zeroed first, so whatever they hold never reaches a valid slot."""
        history = history.masked_fill(~history_valid[..., None], 0.0)
        candidates = candidates.masked_fill(~candidate_valid[..., None], 0.0)
        h_o = self.step(suite, obs)
        p_h = self.pair_tokens(h_o, self.step(suite, history))
        h_c = self.step(suite, candidates)
        if candidates.shape[1] > MAX_SLOTS:  # the no-fix slot (collate(abstain=True)): the learned token
            if self.no_fix is None:
                raise ValueError("this selector has no no-fix token (abstain_token): it scores C_f only")
            h_c = torch.cat([h_c[:, :MAX_SLOTS], self.no_fix.expand(h_c.shape[0], 1, -1)], dim=1)
        q = self.pair_tokens(h_o, h_c)
        if self.offset is not None:
            if offset_index is None:
                raise ValueError("this selector embeds candidate offsets: pass offset_index")
            q = q + self.offset(offset_index.clamp(min=0))
        lat = self.context_in(self.latents.expand(obs.shape[0], -1, -1), p_h, history_valid)
        for blk in self.context:
            lat = blk(lat)
        for s_blk, c_blk in zip(self.cand_self, self.cand_cross, strict=True):
            q = _self_masked(s_blk, q, candidate_valid)
            q = c_blk(q, lat)
        return q

    def forward(self, suite: str, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Scores (B, C) with padded slots at -1e9, and the two critics' (B, C) values."""
        r = self.represent(
            suite,
            batch["obs"],
            batch["history"],
            batch["history_valid"],
            batch["candidates"],
            batch["candidate_valid"],
            batch.get("offset_index"),
        )
        valid = batch["candidate_valid"]
        scores = self.score(r).squeeze(-1).masked_fill(~valid, NEG)
        q = [c(r).squeeze(-1).masked_fill(~valid, 0.0) for c in self.critics]
        return {"scores": scores, "q1": q[0], "q2": q[1]}


def _self_masked(blk: _Block, q: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Candidate self-attention with padded slots masked as keys; padded queries are zeroed after."""
    return blk(q, None, valid).masked_fill(~valid[..., None], 0.0)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
