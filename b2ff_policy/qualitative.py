"""Qualitative leaderboard output (paper Sec. 4.3, App. H.3): for a few instances, the familiar-future bank as a
filmstrip with C_f framed and the chosen milestone boxed, and each shown rule's rollout as an MP4.

The episodes are replayed one env step at a time with a renderer (the leaderboard itself runs without
one); the replay must reproduce the leaderboard's row (success, sim steps), which the report states.
A coloured bar on top of each frame shows the mode: green = joint (nominal), orange = action-only
(recovery window), red once the failure has been injected and before recovery starts.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.instances import failure_of
from b2ff_policy.bank import FamiliarFutureBank
from b2ff_policy.display import bank_filmstrip
from b2ff_policy.harness import EvalConfig, instance_options, reset_episode
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import Observation, env_kwargs
from b2ff_policy.recovery import RecoveryWrapper
from b2ff_policy.rollout import EpisodeHooks, check_chunk_length, run_episode, start_episode
from b2ff_policy.rules import is_deployable, make_rule, rule_options
from b2ff_policy.runs import single_torch_thread
from b2ff_policy.selector.rule import selector_path
from b2ff_policy.triggers import CONTROLLED, make_trigger

BAR = {"joint": (40, 170, 60), "action-only": (240, 140, 20)}


def _pick_instances(insts: list[dict], rows: dict[str, dict], k: int) -> list[dict]:
    """Instances whose oracle labels are mixed first (where the choice matters), then the rest."""
    mixed = [
        i
        for i in insts
        if 0 < sum((rows.get(i["id"]) or {}).get("labels") or []) < len((rows.get(i["id"]) or {}).get("labels") or [])
    ]
    rest = [i for i in insts if i not in mixed]
    return (mixed + rest)[:k]


def _labelling_rule(rules: tuple[str, ...]) -> str | None:
    """The first rule run offline from the snapshot (the candidate oracle): its rows carry per-candidate labels."""
    return next((r for r in rules if not is_deployable(r)), None)


def _best_rule(summary: dict[str, Any], suite: str, rules: tuple[str, ...]) -> str | None:
    cands = [r for r in rules if r != "no-fix" and is_deployable(r)]
    if not cands:
        return None
    return max(cands, key=lambda r: summary["cells"][r][f"{suite}/all"]["rate"])


class _Frames(EpisodeHooks):
    """Every env step's frame with the mode bar, and the frame at each decision point."""

    def __init__(self, env: Any, wrapper: Any) -> None:
        self.env, self.wrapper = env, wrapper
        self.frames: list[np.ndarray] = []
        self.decisions = [env.render()]

    def on_step(self, obs: Observation, info: dict[str, Any]) -> None:
        img = np.array(self.env.render())
        rec = self.wrapper.record
        color = BAR[rec.modes[-1]]
        if rec.modes[-1] == "joint" and (info.get("failure") or {}).get("injected") and not rec.recoveries:
            color = (220, 40, 40)
        img[: max(2, img.shape[0] // 32)] = color
        self.frames.append(img)

    def on_decision(self, obs: Observation, info: dict[str, Any]) -> None:
        self.decisions.append(np.array(self.env.render()))


def record_episode(env: Any, wrapper: Any, instance: dict[str, Any], seed: int) -> dict[str, Any]:
    """Replay one wrapped episode action by action (``env`` made with ``action_chunk=None`` and
    ``render_mode="rgb_array"``); frames with the mode bar, decision-point frames, outcome."""
    check_chunk_length(env, wrapper, per_action=True)
    obs, info = reset_episode(env, wrapper, instance, seed)  # as the harness does: same seeds, same rows
    hooks = _Frames(env, wrapper)
    ep = run_episode(env, wrapper, obs, info, hooks=hooks, per_action=True)
    return {
        "frames": hooks.frames,
        "decisions": hooks.decisions,
        "success": ep.success,
        "sim_steps": ep.sim_steps,
        "record": wrapper.record,
    }


def _filmstrip(env, policy, inst, ecfg, done, label, summary, rules, ep, shown_rule, png) -> None:
    """The bank imagined from o_0 (rebuilt: it depends on o_0 only), C_f framed (green: the oracle's
    successful candidates, blue: failing ones), the best bank rule's choice boxed red; below, the frames
    the video's rule reached at each decision point."""
    obs0, _ = start_episode(env, policy, instance_options(inst), seed=ecfg.seed)
    bank = FamiliarFutureBank.build(policy, obs0, ecfg.recovery.bank.size)
    row = lambda r: done.get((label, inst["id"], r, ecfg.seed, 0))  # noqa: E731
    anyrow = next((row(r) for r in rules if row(r) and row(r).get("candidate_indices")), None)
    cands = list(anyrow["candidate_indices"]) if anyrow else []
    if cands:
        bank.extend_to(max(cands))
    oracle = _labelling_rule(rules)
    labels = ((row(oracle) if oracle else None) or {}).get("labels") or []
    bank_rules = [
        r for r in rules if r != "no-fix" and is_deployable(r) and row(r) and row(r).get("chosen_index") is not None
    ]
    suite = inst["suite"]
    best = max(bank_rules, key=lambda r: summary["cells"][r][f"{suite}/all"]["rate"]) if bank_rules else None
    chosen = row(best)["chosen_index"] if best else None
    f = anyrow["f"] if anyrow else None
    title = f"{inst['id']} ({inst['failure']['type']}): f={f}, C_f={cands}"
    if best:
        title += f"; red: {best}'s v*"
    if labels:
        title += f"; green: oracle successes ({sum(labels)}/{len(labels)})"
    title += f"; executed: {shown_rule}"
    bank_filmstrip(
        policy,
        env,
        bank,
        {**obs0, "agentview_image": ep["decisions"][0]},
        png,
        real=ep["decisions"][: len(bank) + 1],
        title=title,
        candidates=cands,
        chosen=chosen,
        good=[c for c, ok in zip(cands, labels, strict=False) if ok],
    )


@single_torch_thread()  # as in the workers: the replays must reproduce their rows
def write_qualitative(
    out_dir: Path,
    policy_spec: str,
    ecfg: EvalConfig,
    per_suite: int,
    suites: list[str],
    labels: dict[str, str],
    insts: dict[str, list[dict]],
    rules: tuple[str, ...],
    done: dict,
    summary: dict,
) -> list[dict[str, Any]]:
    """Filmstrip + MP4s for ``per_suite`` instances per suite of the board in ``out_dir`` (its policy spec, eval
    config, rows and summary), into ``out_dir/qualitative``; returns their index for the report."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio

    from b2ff_gym.env import B2FFLiberoEnv

    qdir = out_dir / "qualitative"
    qdir.mkdir(parents=True, exist_ok=True)
    out: list[dict[str, Any]] = []
    for s in suites:
        policy = make_policy(policy_spec, s)
        oracle = _labelling_rule(rules)
        oracle_rows = {i["id"]: done.get((labels[s], i["id"], oracle, ecfg.seed, 0)) for i in insts[s]}
        best = _best_rule(summary, s, rules)
        shown = [r for r in ("no-fix", best) if r is not None and r in rules]
        if not shown:
            continue
        kw = env_kwargs(policy)  # obs mode and camera size; this env steps per action (decision_chunk)
        kw = {k: v for k, v in kw.items() if k != "action_chunk"}
        env = B2FFLiberoEnv(
            s,
            inject=True,
            decision_chunk=policy.chunk_length,
            render_mode="rgb_array",
            physics=ecfg.env_physics(),  # from reset: physics_from=trigger episodes show exact's
            **kw,
        )
        try:
            for inst in _pick_instances(insts[s], oracle_rows, per_suite):
                entry: dict[str, Any] = {
                    "suite": s,
                    "instance": inst["id"],
                    "type": failure_of(inst)[0],
                    "videos": [],
                }
                strip_ep = None
                for r in shown:
                    bound = {"policy": policy, "suite": s}
                    trigger = make_trigger(CONTROLLED, **bound)  # the controlled rows' episodes
                    rule = make_rule(r, **bound, **rule_options(r, selector=selector_path(ecfg.selector, r)))
                    w = RecoveryWrapper(policy, rule, trigger, ecfg.recovery)
                    ep = record_episode(env, w, inst, ecfg.seed)
                    mp4 = qdir / f"{inst['id']}_{r}.mp4"
                    imageio.mimsave(mp4, ep["frames"], fps=20, macro_block_size=1)
                    row = done.get((labels[s], inst["id"], r, ecfg.seed, 0))
                    same = row is not None and row["success"] == ep["success"] and row["sim_steps"] == ep["sim_steps"]
                    entry["videos"].append(
                        {
                            "rule": r,
                            "mp4": str(mp4.relative_to(out_dir)),
                            "success": ep["success"],
                            "matches_leaderboard": same,
                        }
                    )
                    if r == shown[-1]:
                        strip_ep = ep
                assert strip_ep is not None
                png = qdir / f"{inst['id']}_bank.png"
                _filmstrip(env, policy, inst, ecfg, done, labels[s], summary, rules, strip_ep, shown[-1], png)
                entry["filmstrip"] = str(png.relative_to(out_dir))
                out.append(entry)
        finally:
            env.close()
    return out
