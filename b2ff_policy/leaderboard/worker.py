"""The leaderboard's worker: one job = one policy on a run of instances of one suite, in a process of its own
(``b2ff_gym.jobs``); its rows, and the rows of an instance whose remote policy could not be reached."""

from __future__ import annotations

import dataclasses
from typing import Any

from b2ff_gym.instances import failure_of
from b2ff_gym.jobs import worker_env
from b2ff_policy.draws import SEED_DRAWS, noise_label
from b2ff_policy.harness import EvalConfig, branching_mode, run_instance
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
from b2ff_policy.protocol import TransportError, capabilities, env_kwargs
from b2ff_policy.runs import machine, one_torch_thread
from b2ff_policy.triggers import CONTROLLED, parse_rule_label, rule_label

# task models a worker's env keeps (B2FFLiberoEnv task_cache): its jobs come in task order, so a job
# that starts on the task the last one ended on builds nothing
TASK_CACHE = 2


@dataclasses.dataclass(frozen=True)
class Job:
    suite: str
    policy: str  # the spec
    items: list[
        tuple[dict, tuple[str, ...], tuple[int, ...]]
    ]  # (instance, rules, draws): run these rules in these draws
    config: EvalConfig
    want_context: bool


def worker(job: Job) -> list[dict]:
    """One policy per job; the env is the worker's, kept across its jobs with its last task models
    (``jobs.worker_env``, ``TASK_CACHE``); instances of one task in a row."""
    from b2ff_gym.env import B2FFLiberoEnv

    one_torch_thread()
    where = machine()
    spec = PolicySpec.parse(job.policy)
    label = spec.label(job.suite)
    policy = make_policy(spec, job.suite)
    fp = fingerprint(policy)
    caps = capabilities(policy)
    noise = noise_label(job.config.draw_sigma, job.config.draw_from) if caps.deterministic else SEED_DRAWS
    kw = {"inject": True, "physics": job.config.env_physics(), "task_cache": TASK_CACHE, **env_kwargs(policy)}
    env = worker_env(("leaderboard", job.suite, tuple(sorted(kw.items()))), lambda: B2FFLiberoEnv(job.suite, **kw))
    _, how = branching_mode(policy, env, job.config.branching)
    rows: list[dict] = []
    for inst, labels, draws in job.items:
        got = []
        for trig, rules in by_trigger(labels).items():  # one shared prefix per trigger
            cfg = dataclasses.replace(job.config, rules=rules, trigger=trig)
            try:
                part = run_instance(
                    env, policy, inst, cfg, want_context=job.want_context and trig == CONTROLLED, draws=draws
                )
            except TransportError as err:  # not a result: marked, left out of the board, rerun on resume
                part = transport_rows(inst, rules, draws, cfg.seed, str(err))
            got += [r | {"rule": rule_label(r["rule"], trig)} for r in part]
        for r in got:
            extra = {"draw_noise": noise} if r["draw"] > 0 else {}  # draw 0 has none
            if job.config.physics_from != "start":
                extra["physics_from"] = job.config.physics_from
            rows.append(
                {"policy": label, **r, "policy_sha": fp["sha"], "policy_fingerprint": fp, "branching": how}
                | extra
                | {"machine": where}
            )
    return rows


def by_trigger(labels: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """Rule labels (``b2ff``, ``b2ff@online``) grouped as {trigger: plain rule names}."""
    out: dict[str, list[str]] = {}
    for label in labels:
        rule, trig = parse_rule_label(label)
        out.setdefault(trig, []).append(rule)
    return {t: tuple(r) for t, r in out.items()}


def transport_rows(
    inst: dict[str, Any], rules: tuple[str, ...], draws: tuple[int, ...], seed: int, why: str
) -> list[dict[str, Any]]:
    """The rows of an instance whose remote policy could not be reached or timed out: marked with
    ``transport_error`` (the reason), so the board leaves them out and a resume reruns them."""
    ftype, fbin = failure_of(inst)
    base = {k: inst[k] for k in ("suite", "task_id")} | {"type": ftype, "bin": fbin}
    return [
        {"instance": inst["id"], **base, "rule": r, "seed": seed, "draw": j, "success": False, "error": why}
        | {"transport_error": why}
        for j in draws
        for r in rules
    ]
