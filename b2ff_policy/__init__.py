"""b2ff_policy: the B2FF method. Talks to b2ff_gym only through the Gymnasium API (obs, info, options).

    protocol    ForesightPolicy (paper Eq. (1)), Milestone, Policy; checker: the conformance checker
    policies    policies by spec (registry, entry points, module:factory), fingerprints
    reference   the CPU reference foresight policy (state-based) and ``b2ff train-policy``
    bank        familiar-future bank and candidates (Sec. 3.1, App. A.1)
    rules       recovery-time selection rules and the candidate oracle (App. F); triggers (App. B)
    recovery    RecoveryWrapper (Algorithm 1)
    rollout     the one episode loop (every Policy, hooks, chunk validation)
    harness     paired, shared-prefix evaluation; the oracle's counterfactual labels (App. D.3)
    leaderboard rules x suites report (``b2ff leaderboard``); qualitative, display: videos, filmstrips

torch is imported only by the reference policy, lazily.
"""

from __future__ import annotations

__version__ = "0.1.0"
