"""The online trigger (paper App. B.2): a metric pool over proprioceptive history, its calibration on
the policy's successful rollouts, and the ``online`` trigger that ORs each suite's enabled metrics."""
