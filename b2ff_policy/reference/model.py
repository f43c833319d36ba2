"""The reference policy's networks (torch): a foresight head and a subgoal-conditioned action head.

    foresight   x_t, task          -> x_{t+L}            (residual: predicts the normalised change)
    action      x_t, v - x_t, task -> a_{t:t+L}  (L, 7)  (v: the subgoal, a milestone payload;
                                                     ``action_features`` masks what it reads)

With ``members > 1`` the checkpoint holds an ensemble (``EnsembleNet``): the foresight is the members'
mean, and the action chunk the mean of the members' chunks for that subgoal.

Inputs are normalised with statistics stored in the checkpoint; the instruction enters as a learned
per-task embedding (the suites' instructions are a closed set of 10; a sentence encoder would need
hub weights, which nothing here may load).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from b2ff_policy.reference.features import action_feature_mask


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of the reference policy's networks."""

    feature_dim: int = 0  # filled from the suite's FeatureSpec
    n_tasks: int = 10  # tasks of the suite (one embedding each)
    chunk_length: int = 10  # L: env steps per decision chunk
    hidden: int = 512  # MLP width
    depth: int = 3  # hidden layers per head
    task_dim: int = 32  # task embedding size
    dropout: float = 0.0  # on hidden layers
    n_slots: int = 0  # object slots of the feature layout (for the action-feature mask)
    action_features: str = "both"  # features.ACTION_FEATURES: what the action head reads of (x, v - x)
    members: int = 1  # ensemble size: nets trained alike from seeds seed..seed+members-1, outputs averaged


def mlp(inp: int, out: int, hidden: int, depth: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = inp
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.GELU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = hidden
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


class ForesightNet(nn.Module):
    """Both heads plus the normalisation buffers (saved with the weights)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        f, L = cfg.feature_dim, cfg.chunk_length
        self.task = nn.Embedding(cfg.n_tasks, cfg.task_dim)
        self.foresight = mlp(f + cfg.task_dim, f, cfg.hidden, cfg.depth, cfg.dropout)
        self.action = mlp(2 * f + cfg.task_dim, L * 7, cfg.hidden, cfg.depth, cfg.dropout)
        # normalisation: features x -> (x - mu) / sd; foresight change -> / dsd
        self.register_buffer("mu", torch.zeros(f))
        self.register_buffer("sd", torch.ones(f))
        self.register_buffer("dsd", torch.ones(f))
        # derived from the config, so not stored with the weights
        mask = torch.from_numpy(action_feature_mask(f, cfg.n_slots, cfg.action_features))
        self.register_buffer("amask", mask, persistent=False)

    def norm(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mu) / self.sd

    def future(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """(B, F) raw features -> (B, F) raw features one chunk ahead."""
        h = torch.cat([self.norm(x), self.task(task)], -1)
        return x + self.foresight(h) * self.dsd

    def actions(self, x: torch.Tensor, v: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """(B, F) features, (B, F) subgoal features -> (B, L, 7) actions (linear: the policy clips them
        to [-1, 1]; the expert's labels sit on those bounds often, which a tanh could never reach)."""
        h = torch.cat([self.norm(x) * self.amask, (v - x) / self.sd * self.amask, self.task(task)], -1)
        return self.action(h).view(-1, self.cfg.chunk_length, 7)


class EnsembleNet(nn.Module):
    """``members`` ForesightNets of one config (same data and normalisation, different seeds): mean
    foresight and mean action chunk. Training seeds alone moved Long's nominal success by 10 points;
    the mean of several fits is the usual remedy for that variance."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.members = nn.ModuleList(ForesightNet(cfg) for _ in range(cfg.members))

    @property
    def mu(self) -> torch.Tensor:
        return self.members[0].mu

    @property
    def sd(self) -> torch.Tensor:
        return self.members[0].sd

    def future(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.future(x, task) for m in self.members]).mean(0)

    def actions(self, x: torch.Tensor, v: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.actions(x, v, task) for m in self.members]).mean(0)


def build_net(cfg: ModelConfig) -> ForesightNet | EnsembleNet:
    """The network a checkpoint of ``cfg`` holds: one ForesightNet, or an ensemble of ``cfg.members``."""
    if cfg.members < 1:
        raise ValueError(f"members must be >= 1, not {cfg.members}")
    return ForesightNet(cfg) if cfg.members == 1 else EnsembleNet(cfg)
