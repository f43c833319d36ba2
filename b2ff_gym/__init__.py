"""b2ff_gym: real LIBERO tasks as Gymnasium envs, with one injected recoverable failure per episode.

    import gymnasium as gym, b2ff_gym
    env = gym.make("B2FFLibero-Goal-Inject-v0", obs_mode="state", action_chunk=10)

Never imports torch or b2ff_policy. Paper Sec. 4.1, App. E.
"""

from __future__ import annotations

import logging
import os

# Headless rendering unless the user chose a backend; set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

from b2ff_gym._llvm import load_triton_first  # noqa: E402

load_triton_first()  # before mujoco loads Mesa's LLVM (see _llvm.py)


def _quiet_robosuite_macros() -> None:
    """Drop robosuite's three "No private macro file" warnings, printed on every import of robosuite
    (its defaults are what LIBERO runs with); its other log records pass."""

    def keep(record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        return not ("private macro file" in msg or "scripts/setup_macros.py" in msg)

    logging.getLogger("robosuite_logs").addFilter(keep)


_quiet_robosuite_macros()

from gymnasium.envs.registration import register, registry  # noqa: E402

from b2ff_gym.failures import FAILURE_BINS, FAILURE_TYPES  # noqa: E402
from b2ff_gym.instances import load_instances  # noqa: E402
from b2ff_gym.suites import SUITES  # noqa: E402

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "FAILURE_BINS", "FAILURE_TYPES", "RECOVER_IDS", "SUITES", "env_id", "load_instances"]


def env_id(suite: str, inject: bool) -> str:
    return f"B2FFLibero-{suite}{'-Inject' if inject else ''}-v0"


def recover_id(suite: str) -> str:
    return f"B2FFLibero-{suite}-Recover-v0"


# The one registration place: every suite, with and without injection. The episode limit is the
# env's own `horizon` (sim steps, chunk-aware), so the spec carries no call-counting TimeLimit.
# Gymnasium's passive env checker is off: after a reset that raises (a bad option) it keeps no data and
# a later step dies with a TypeError of its own; the env validates its own inputs, and the tests run
# Gymnasium's full checker (`check_env`) on it.
ENV_IDS: list[str] = []
for _suite in SUITES.values():
    for _inject in (False, True):
        _id = env_id(_suite.name, _inject)
        ENV_IDS.append(_id)
        if _id not in registry:
            register(
                id=_id,
                entry_point="b2ff_gym.env:B2FFLiberoEnv",
                kwargs={"suite": _suite.name, "inject": _inject, "horizon": _suite.max_episode_steps},
                disable_env_checker=True,
            )

# The RL recovery envs: episodes start at a failure's recovery entry under a frozen base policy (the method
# side owns the policy and the entry cache, so the entry point is b2ff_policy's, named as text: importing
# b2ff_gym still imports no b2ff_policy and no torch; gym.make of these ids does).
RECOVER_IDS: list[str] = []
for _suite in SUITES.values():
    _id = recover_id(_suite.name)
    RECOVER_IDS.append(_id)
    if _id not in registry:
        register(
            id=_id,
            entry_point="b2ff_policy.rl.recover:RecoverEnv",
            kwargs={"suite": _suite.name},
            disable_env_checker=True,
        )
