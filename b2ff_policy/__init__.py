"""b2ff_policy: the B2FF method. Talks to b2ff_gym only through the Gymnasium API (obs, info, options).

    protocol    ForesightPolicy (paper Eq. (1)), Milestone; checker: the conformance checker
    reference   the CPU reference foresight policy (state-based) and ``b2ff train-policy``
    bank        familiar-future bank and candidates (Sec. 3.1, App. A.1)
    rules       recovery-time selection rules (App. F), triggers (App. B)
    recovery    RecoveryWrapper (Algorithm 1)
    harness     paired, shared-prefix evaluation + the candidate oracle; runner: resumable workers
    leaderboard rules x suites report (``b2ff leaderboard``); display: bank filmstrips

torch is imported only by the reference policy, lazily.
"""

from __future__ import annotations

__version__ = "0.1.0"
