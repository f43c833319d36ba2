"""The selector (paper App. C) and its losses (App. D) on tiny hand-checked examples: shapes and masking
(a padded slot is never chosen, whatever it holds), each loss against its formula."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from b2ff_policy.selector.losses import (  # noqa: E402
    actor_loss,
    bce_loss,
    critic_loss,
    group_kind,
    group_loss,
    group_weights,
    warm_start_loss,
)
from b2ff_policy.selector.model import NEG, Selector, SelectorConfig, count_parameters  # noqa: E402

D = 12


def _batch(b=3, h=4, c=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    hv = torch.ones(b, h, dtype=torch.bool)
    hv[0, :2] = False  # an early recovery context: two history frames only
    cv = torch.ones(b, c, dtype=torch.bool)
    cv[1, 3:] = False  # a short C_f near the start of the bank
    return {
        "obs": torch.randn(b, D, generator=g),
        "history": torch.randn(b, h, D, generator=g),
        "history_valid": hv,
        "candidates": torch.randn(b, c, D, generator=g),
        "candidate_valid": cv,
    }


def _model(**kw):
    torch.manual_seed(0)
    return Selector(SelectorConfig(input_dims=(("Object", D), ("Goal", 7)), **kw)).eval()


def test_shapes_and_a_padded_slot_is_never_chosen_whatever_it_holds():
    m, batch = _model(), _batch()
    with torch.no_grad():
        out = m("Object", batch)
    assert out["scores"].shape == out["q1"].shape == out["q2"].shape == (3, 5)
    assert bool((out["scores"][1, 3:] == NEG).all()) and bool(torch.isfinite(out["scores"][1, :3]).all())
    for junk in (1e6, float("inf"), float("nan")):
        b2 = {**batch, "candidates": batch["candidates"].clone(), "history": batch["history"].clone()}
        b2["candidates"][1, 3:] = junk
        b2["history"][0, :2] = junk
        with torch.no_grad():
            s = m("Object", b2)["scores"]
        assert torch.equal(s, out["scores"])  # padded slots reach no valid slot
        assert int(s[1].argmax()) < 3
    with pytest.raises(ValueError, match="no input layer for suite 'Long'"):
        m("Long", batch)


def test_the_paper_size_is_about_six_million_parameters():
    n = count_parameters(Selector(SelectorConfig(input_dims=(("Object", 95),))))
    assert 5.5e6 < n < 6.5e6


def test_an_offset_embedding_needs_the_offsets():
    m, batch = _model(offset_embedding=True), _batch()
    with pytest.raises(ValueError, match="offset_index"):
        m("Object", batch)
    out = m("Object", {**batch, "offset_index": torch.arange(5).expand(3, 5)})
    assert torch.allclose(out["scores"], _model()("Object", batch)["scores"])  # zero-initialised


S = torch.tensor([[1.0, 2.0, 0.5, 9.0], [0.3, -0.2, 0.0, 0.0]])
Y = torch.tensor([[1, 0, 1, 1], [0, 0, 0, 0]])
V = torch.tensor([[True, True, True, False], [True, True, False, False]])


def test_bce_averages_over_each_groups_valid_slots():
    def b(s, y):
        p = 1 / (1 + math.exp(-s))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    g0 = (b(1.0, 1) + b(2.0, 0) + b(0.5, 1)) / 3
    g1 = (b(0.3, 0) + b(-0.2, 0)) / 2
    assert float(bce_loss(S, Y, V)) == pytest.approx((g0 + g1) / 2, rel=1e-6)


def test_the_grouped_loss_equals_its_formula_and_skips_all_fail_groups():
    want = -(1.0 + 0.5) / 2 + math.log(math.exp(1.0) + math.exp(2.0) + math.exp(0.5))  # group 0 only
    assert float(group_loss(S, Y, V)) == pytest.approx(want, rel=1e-6)
    assert float(group_loss(S[1:], Y[1:], V[1:])) == 0.0  # an all-fail batch: no grouped term
    assert float(warm_start_loss(S, Y, V)) == pytest.approx(float(bce_loss(S, Y, V)) + want, rel=1e-6)


def test_group_weights_mark_hard_mixed_groups():
    off = torch.tensor([[-1, 0, 1, 2, 4]] * 4)
    v = torch.ones(4, 5, dtype=torch.bool)
    y = torch.tensor([[0, 0, 0, 1, 0], [1, 0, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]])
    assert group_kind(y, v, off) == ["hard-mixed", "mixed", "all-success", "all-fail"]
    assert group_weights(y, v, off).tolist() == [1.5, 1.0, 0.5, 0.5]
    v2 = v.clone()
    v2[0, 3] = False  # the only success is a padded slot: the group is all-fail
    assert group_kind(y, v2, off)[0] == "all-fail"


def test_critic_and_actor_losses_against_hand_computation():
    q1 = torch.tensor([[0.2, 0.9, 1.8, 0.0]])
    q2 = torch.tensor([[0.1, 1.0, 0.5, 0.0]])
    y, v, w = Y[:1], V[:1], torch.tensor([1.5])

    def hub(d):
        return 0.5 * d * d if abs(d) <= 1 else abs(d) - 0.5

    per = sum(hub(a - t) + hub(b - t) for a, b, t in ((0.2, 0.1, 1), (0.9, 1.0, 0), (1.8, 0.5, 1)))
    assert float(critic_loss(q1, q2, y, v, w)) == pytest.approx(1.5 * per / 3, rel=1e-6)
    s = S[:1]
    z = [math.exp(x) for x in (1.0, 2.0, 0.5)]
    pi = [x / sum(z) for x in z]
    qmin = (0.1, 0.9, 0.5)
    want = 1.5 * sum(p * (0.05 * math.log(p) - q) for p, q in zip(pi, qmin, strict=True))
    assert float(actor_loss(s, q1, q2, v, w, 0.05)) == pytest.approx(want, rel=1e-6)
