"""Bank filmstrips: milestone images (own or rendered by the policy), the PNG grid, clear errors."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest
from fake_policies import FakeForesightPolicy, fake_obs

from b2ff_policy.bank import FamiliarFutureBank
from b2ff_policy.display import bank_filmstrip, milestone_image
from b2ff_policy.protocol import Milestone


class PaintsMilestones(FakeForesightPolicy):
    """Renders a milestone as a flat image whose brightness encodes its first payload value."""

    def render_milestone(self, env, milestone, like):
        v = int(np.clip(100 + 100 * milestone.payload[0], 0, 255))
        return {"agentview_image": np.full((16, 16, 3), v, np.uint8)}


def test_milestone_image_prefers_the_milestones_own_images():
    own = np.full((8, 8, 3), 7, np.uint8)
    m = Milestone(payload=np.zeros(4, np.float32), images={"agentview_image": own})
    assert np.array_equal(milestone_image(FakeForesightPolicy(), None, m, fake_obs(0)), own)
    painted = milestone_image(PaintsMilestones(), None, Milestone(payload=np.ones(4, np.float32)), fake_obs(0))
    assert painted.shape == (16, 16, 3) and painted[0, 0, 0] == 200


def test_milestone_without_images_or_renderer_is_a_clear_error():
    with pytest.raises(TypeError, match="render_milestone"):
        milestone_image(FakeForesightPolicy(), None, Milestone(payload=np.zeros(4, np.float32)), fake_obs(0))


def test_bank_filmstrip_writes_a_png_with_both_rows(tmp_path):
    pol = PaintsMilestones(noise=0.0)
    pol.reset("x", seed=0)
    obs0 = {**fake_obs(0), "agentview_image": np.zeros((16, 16, 3), np.uint8)}
    bank = FamiliarFutureBank.build(pol, obs0, 5)
    one = bank_filmstrip(pol, None, bank, obs0, tmp_path / "one.png")
    two = bank_filmstrip(pol, None, bank, obs0, tmp_path / "two.png", real=[obs0["agentview_image"]] * 6)
    a, b = iio.imread(one), iio.imread(two)
    assert a.ndim == 3 and a.shape[1] == b.shape[1] and b.shape[0] > a.shape[0]  # second row added
