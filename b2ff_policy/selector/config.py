"""The selector's architecture config (paper App. C), importable without torch (the CLI builds from it)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

import tyro


@dataclasses.dataclass(frozen=True)
class SelectorConfig:
    """Selector architecture (paper App. C defaults)."""

    # (suite, D of its policy's encode); train-selector fills it from the label groups' features
    input_dims: Annotated[tuple[tuple[str, int], ...], tyro.conf.Suppress] = (("Object", 64),)
    step_hidden: int = 512  # g_step's hidden width
    width: int = 256  # every hidden state
    latents: int = 16  # context latent slots
    heads: int = 8  # attention heads
    dropout: float = 0.1  # in every block
    mlp_ratio: float = 4.0  # a block's MLP width over its model width
    context_blocks: int = 2  # latent self-attention blocks after the cross-attention
    candidate_blocks: int = 2  # (self-attention, cross-attention to the latents) pairs
    # a learned embedding of each candidate's offset delta, added to its pair token (the paper does not
    # say whether candidates know their offset; off = the paper's architecture as written). On: it won
    # on the train split's validation groups (benchmarks/results/selector_variants.md), and it is shipped
    offset_embedding: bool = True
    offsets: tuple[int, ...] = (-1, 0, 1, 2, 4)  # Delta, for the offset embedding's index
    # b2ff-abstain: a learned no-fix token as a sixth candidate slot (C_f + {no-fix}); masked
    # (left out of the batch) the model scores C_f alone, as the paper's b2ff rule
    abstain_token: bool = False

    def dims(self) -> dict[str, int]:
        return dict(self.input_dims)


def config_dict(cfg: SelectorConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["input_dims"] = [list(x) for x in cfg.input_dims]
    return d
