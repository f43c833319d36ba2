"""The selector's training objectives (paper App. D), on batches of recovery groups.

Shapes: ``scores``, ``labels``, ``valid`` are (B, C): one row per recovery group, padded candidate slots
``valid = False`` (they never count). ``labels`` are the counterfactual success labels y_c in {0, 1}, or
(issue 26, soft labels) each option's success rate over noise draws in [0, 1]: the losses keep their
form, BCE on rates and the grouped objective on the rates normalised over the group.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

HARD_OFFSETS = (-1, 0, 1)  # the baseline local offsets of a "hard mixed" group (App. D.5)
GROUP_WEIGHTS = {"all-fail": 0.5, "all-success": 0.5, "hard-mixed": 1.5, "mixed": 1.0}  # w_f (App. D.5)


def bce_loss(scores: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L_BCE (App. D.4): candidate-wise BCE, averaged over each group's |C_f| valid slots, then groups."""
    v = valid.float()
    per = F.binary_cross_entropy_with_logits(scores.masked_fill(~valid, 0.0), labels.float(), reduction="none")
    return ((per * v).sum(1) / v.sum(1).clamp(min=1)).mean()


def group_loss(scores: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L_group = -(1/Y_f) sum_c y_c s_c + log sum_c exp(s_c) (App. D.4), over groups with Y_f > 0 only
    (all-fail groups are omitted); 0 when the batch has none. Equal to L_BC of App. D.5."""
    y = labels.float() * valid.float()
    n_pos = y.sum(1)
    has = n_pos > 0
    if not bool(has.any()):
        return scores.sum() * 0.0
    masked = scores.masked_fill(~valid, float("-inf"))
    # Y_f = sum of the (soft) labels: no clamp to 1, which would shrink a group whose rates sum below 1
    per = -(y * scores.masked_fill(~valid, 0.0)).sum(1) / n_pos.clamp(min=1e-12) + torch.logsumexp(masked, dim=1)
    return per[has].mean()


def warm_start_loss(
    scores: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, lam_bce: float = 1.0, lam_group: float = 1.0
) -> torch.Tensor:
    """L_sup = lambda_BCE L_BCE + lambda_group L_group (App. D.4, both 1.0)."""
    return lam_bce * bce_loss(scores, labels, valid) + lam_group * group_loss(scores, labels, valid)


def group_kind(labels: torch.Tensor, valid: torch.Tensor, offsets: torch.Tensor) -> list[str]:
    """Per group: all-fail, all-success, hard-mixed (a success exists, none among offsets -1, 0, +1) or mixed.

    On success rates over draws (issue 26), a draw-0 label being the K = 1 case: all-fail when every rate
    is 0, all-success when every rate is 1, hard-mixed when some option succeeds sometimes but offsets
    -1, 0, +1 never do."""
    out = []
    hard = torch.tensor(HARD_OFFSETS, device=offsets.device)
    for y, v, o in zip(labels.float(), valid, offsets, strict=True):
        y, o = y[v], o[v]
        if not bool((y > 0).any()):
            out.append("all-fail")
        elif bool((y >= 1).all()):
            out.append("all-success")
        elif not bool((y[torch.isin(o, hard)] > 0).any()):
            out.append("hard-mixed")
        else:
            out.append("mixed")
    return out


def group_weights(labels: torch.Tensor, valid: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """w_f per group (B,) (App. D.5)."""
    return torch.tensor([GROUP_WEIGHTS[k] for k in group_kind(labels, valid, offsets)], dtype=torch.float32)


def critic_loss(
    q1: torch.Tensor, q2: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, w: torch.Tensor
) -> torch.Tensor:
    """L_Q = E[w_f / |C_f| sum_c sum_k Huber_1.0(Q_k(c) - y_c)] (App. D.5)."""
    v, y = valid.float(), labels.float()
    hub = sum(F.huber_loss(q, y, delta=1.0, reduction="none") for q in (q1, q2))
    return (w * (hub * v).sum(1) / v.sum(1).clamp(min=1)).mean()


def actor_loss(
    scores: torch.Tensor, q1: torch.Tensor, q2: torch.Tensor, valid: torch.Tensor, w: torch.Tensor, alpha: float
) -> torch.Tensor:
    """L_actor = E[w_f sum_c pi(c) (alpha log pi(c) - min_k Q_k(c))] (App. D.5, Eq. app:lactor), pi =
    softmax over the valid slots. The critics are targets here (detached): the actor moves the scores."""
    logp = torch.log_softmax(scores.masked_fill(~valid, float("-inf")), dim=1)
    pi = logp.exp()
    q = torch.minimum(q1, q2).detach()
    inner = pi * (alpha * logp.masked_fill(~valid, 0.0) - q)
    return (w * inner.masked_fill(~valid, 0.0).sum(1)).mean()


def fine_tune_loss(
    out: dict[str, torch.Tensor],
    labels: torch.Tensor,
    valid: torch.Tensor,
    w: torch.Tensor,
    alpha: float = 0.05,
    lam_bc: float = 0.5,
) -> dict[str, torch.Tensor]:
    """L_ft = L_Q + L_actor + lambda_BC L_BC (App. D.5); the parts too, for logging."""
    lq = critic_loss(out["q1"], out["q2"], labels, valid, w)
    la = actor_loss(out["scores"], out["q1"], out["q2"], valid, w, alpha)
    lbc = group_loss(out["scores"], labels, valid)
    return {"loss": lq + la + lam_bc * lbc, "critic": lq, "actor": la, "bc": lbc}
