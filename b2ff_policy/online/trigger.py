"""The online trigger (paper App. B.2): recovery entry estimated from proprioceptive history.

It keeps the episode's ``obs["state"]`` at each decision point and the chunks executed between them
(``observe``, called by the ``RecoveryWrapper``), scores every calibrated metric after each executed
chunk and ORs the suite's enabled ones: the earliest threshold crossing gives f, the index of the chunk just
executed (as the delayed trigger's). It reads ``info["task_id"]`` (which task's calibrated banks
apply) and nothing else of ``info``: never the failure or the recovery entry. Nothing is updated
online; the wrapper enters recovery once (no re-trigger), so a crossing before an injection spends
the window, as it would on a deployed robot.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_policy.online.calibration import SHIPPED, SuiteCalibration, calibration_sha, load
from b2ff_policy.online.metrics import METRICS, Trajectory, make_metric
from b2ff_policy.policies import fingerprint
from b2ff_policy.protocol import capabilities


class OnlineTrigger:
    """``--trigger online``: the OR of the suite's enabled metrics against calibrated thresholds.

    ``calibration``: a ``b2ff calibrate-trigger`` dir (default: the shipped one, if calibrated for this
    policy); ``metrics``: enable these instead of the suite's set (the detector's per-metric rows)."""

    name = "online"

    def __init__(self, calibration: str | Path | None = None, metrics: tuple[str, ...] | None = None) -> None:
        for m in metrics or ():
            make_metric(m)
        self.path, self.only = calibration, tuple(metrics) if metrics else None
        self.cal: SuiteCalibration | None = None
        self.calibration_sha: str | None = None  # rows carry it: a resumed board never mixes calibrations
        self.reset()

    def bind(self, *, policy: Any, suite: str | None) -> None:

        if suite is None:
            raise ValueError("the online trigger needs the suite its calibration serves")
        mode = capabilities(policy).obs_mode
        if "state" not in mode.split("+"):
            raise ValueError(
                f"the online trigger reads obs['state'] (proprioception); {type(policy).__name__} runs with "
                f"obs_mode {mode!r}, which has none: use the controlled trigger, or a policy that reads state"
            )
        where = Path(self.path) if self.path is not None else SHIPPED
        cal = load(where, suite)
        sha = fingerprint(policy)["sha"]
        if cal.meta.get("policy_sha") != sha:
            raise ValueError(
                f"the trigger calibration at {where} ({suite}) was fitted on rollouts of policy version "
                f"{cal.meta.get('policy_sha')}, not this one ({sha}): run b2ff calibrate-trigger --policy <spec> "
                "and pass its dir (--trigger-calibration)"
            )
        enabled = self.only or cal.enabled
        missing = [m for m in enabled if m not in cal.thresholds]
        if missing:
            raise ValueError(f"the trigger calibration at {where} ({suite}) has no {', '.join(missing)}")
        self.cal, self.enabled = cal, tuple(enabled)
        self.calibration_sha = calibration_sha(where)
        self.metrics = {m: METRICS[m]() for m in cal.thresholds}

    # ------------------------------------------------------------------ Trigger
    def reset(self) -> None:
        self.states: list[np.ndarray] = []
        self.chunks: list[np.ndarray] = []
        self.task: int | None = None
        self.log: dict[int, dict[str, float]] = {}

    def observe(self, t: int, chunk: np.ndarray | None, obs: Any, info: dict[str, Any]) -> None:
        if "state" not in obs:
            raise ValueError(
                "the online trigger needs obs['state'] (make the env with obs_mode 'state' or 'rgb+state')"
            )
        if t != (len(self.chunks) + 1 if self.states else 0) or (t == 0) != (chunk is None):
            raise ValueError(
                f"observe(t={t}) after {len(self.chunks)} observed chunks: the first observation comes as t = 0 "
                "(no chunk), then each executed chunk in order"
            )
        self.task = int(info["task_id"]) if info.get("task_id") is not None else self.task
        self.states.append(np.asarray(obs["state"], np.float64).copy())
        if chunk is None:
            return
        self.chunks.append(np.asarray(chunk, np.float64).copy())
        if self.cal is not None:  # every chunk's scores, also after the trigger fired (the detector's sweep)
            self.log[t] = self._scores()

    def index(self, t: int, obs: Any, info: dict[str, Any]) -> int | None:
        if self.cal is None:
            raise RuntimeError(
                "the online trigger is not bound: create it with make_trigger('online', policy=, suite=)"
            )
        k = len(self.chunks)
        if k == 0:
            return None
        if t != k + 1:
            raise ValueError(
                f"index(t={t}) with {k} observed chunks: the wrapper must show the trigger every executed chunk "
                "(RecoveryWrapper does; a custom loop calls trigger.observe)"
            )
        scores = self.log[k]
        crossed = any(scores[m] > self.cal.thresholds[m] for m in self.enabled)
        return k if crossed else None

    def _scores(self) -> dict[str, float]:
        """Every calibrated metric's score after the last observed chunk."""
        assert self.cal is not None and self.task is not None
        traj = Trajectory(self.task, np.stack(self.states), np.stack(self.chunks))
        return {
            m: float(met.scores(self.cal.params[m], traj, start=traj.n_chunks - 1)[0])
            for m, met in self.metrics.items()
        }

    def fork(self) -> OnlineTrigger:
        t = copy.copy(self)
        t.states, t.chunks, t.log = list(self.states), list(self.chunks), dict(self.log)
        return t

    def values(self) -> list[dict[str, Any]]:
        """Per scored chunk k: every metric's value (enabled or not), for offline threshold sweeps."""
        return [{"k": k, **{m: round(v, 6) for m, v in s.items()}} for k, s in sorted(self.log.items())]
