"""b2ff_policy: the B2FF method (foresight-policy protocol, familiar-future bank, RecoveryWrapper,
selection rules, selector). Talks to b2ff_gym only through the Gymnasium API (obs, info, options).

Built in the issues that follow the benchmark; nothing here yet but the package itself.
"""

from __future__ import annotations

__version__ = "0.1.0"
