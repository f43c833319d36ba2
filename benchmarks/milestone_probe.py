"""The milestone-following probe (issue 39, "Probe first"): after a failure, does holding a familiar milestone
bring the *task* relation back (the eef relative to the target object, the object relative to its goal), and
how far from reachable is the bank itself?

    python benchmarks/milestone_probe.py [--policy reference] [--suites Object Goal] [--per-type 4] \
        [--out runs/probe/reference] [--publish]

Per train instance (the first ``--per-type`` recoverable ones of each failure type, per suite), from its
recovery entry (the controlled trigger's decision point, as the harness reaches it):

* each candidate of C_f is held for W chunks (``ChosenCandidate``: Algorithm 1's action-only mode), and
  ``no-fix`` runs the same W chunks; then a **wrong** milestone is held: the bank milestone farthest, in
  encode space, from the Δ=0 candidate (another phase of the task).
* At the end of the W chunks, in metres, against the held milestone's own (predicted) relation:
  ``eef``: |eef − eef(m)|;  ``eef→obj``: |(obj − eef) − (obj − eef)(m)| for the target object (the first
  argument of the task's goal predicate when it is a movable object);  ``obj→goal``: |(obj − goal) −
  (obj − goal)(m)| when the goal's region belongs to a movable object (else the goal is a fixture: the
  object's absolute position against the milestone's).
  Reported: each distance after holding, and holding minus no-fix (no-fix measured against the same
  milestone), per failure type, with 95 % bootstrap intervals over instances. Negative: holding brings
  the relation closer than the policy's own continuation does.
* The wrong milestone: how far the eef ends from where holding Δ=0 left it (the path changes), and its
  distances to the wrong milestone.
* **Bank accuracy**: the same instance run without the injection (nominal, ``inject=False``, same init
  state and seed): for each bank milestone v_m (m chunks after o_0), the distance of its eef, eef→obj and
  obj→goal to the state the nominal run reaches after m chunks.

Writes ``<out>/probe.jsonl`` (one line per instance) and ``<out>/probe.md``; ``--publish`` appends to
``benchmarks/results/milestone_probe.md``. A diagnostic: the deployable gain (``deployable_gain.py``) decides.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from _publish import show

from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.instances import load_instances
from b2ff_gym.suites import task_meta
from b2ff_policy import stats
from b2ff_policy.harness import EvalConfig, _Draw, _prefix, rule_seed
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import Milestone, env_kwargs
from b2ff_policy.recovery import RecoveryWrapper
from b2ff_policy.reference.features import ROBOT_DIM, SLOT_DIM
from b2ff_policy.rollout import EpisodeHooks, run_episode, start_episode
from b2ff_policy.rules import ChosenCandidate, NoFix
from b2ff_policy.selection import Selection

TYPES = ("gripper_xy", "object_xy", "object_laydown")
MEASURES = ("eef", "eef_obj", "obj_goal")


class _Stop(EpisodeHooks):
    """Pause before decision point ``n`` (after ``n`` chunks of this call)."""

    def __init__(self, n: int) -> None:
        self.n, self.seen = n, 0

    def pause(self, obs: Any, info: dict[str, Any]) -> bool:
        self.seen += 1
        return self.seen > self.n


class _Hold:
    """Hold one given milestone for the window (the wrong-milestone control)."""

    name, uses_bank, holds_selection = "hold-wrong", True, True

    def __init__(self, milestone: Milestone) -> None:
        self.milestone = milestone

    def select(self, ctx: Any) -> Selection:
        return Selection(self.milestone)

    def chunk_milestone(self, sel: Selection, k: int, obs: Any, ctx: Any) -> Milestone:
        return self.milestone


class Relations:
    """Task relations of one task in the reference policy's feature layout (metres)."""

    def __init__(self, env: B2FFLiberoEnv, suite: str, task_id: int) -> None:
        objects = list(env.object_names)
        goal = task_meta(suite, task_id)["goal_state"][0]
        self.target = objects.index(goal[1]) if len(goal) > 1 and goal[1] in objects else None
        self.goal = None  # slot of the goal region's movable object, if any
        if len(goal) > 2:
            owner = [k for k, name in enumerate(objects) if goal[2].startswith(name)]
            self.goal = owner[0] if owner else None

    def _slot(self, x: np.ndarray, k: int) -> np.ndarray:
        return np.asarray(x[ROBOT_DIM + SLOT_DIM * k : ROBOT_DIM + SLOT_DIM * k + 6], np.float64)

    def of(self, x: np.ndarray) -> dict[str, np.ndarray]:
        out = {"eef": np.asarray(x[0:3], np.float64)}
        if self.target is not None:
            t = self._slot(x, self.target)
            out["eef_obj"] = t[3:6]
            out["obj_goal"] = t[0:3] - (self._slot(x, self.goal)[0:3] if self.goal is not None else 0.0)
        return out

    def dist(self, x: np.ndarray, m: np.ndarray) -> dict[str, float]:
        a, b = self.of(x), self.of(m)
        return {k: float(np.linalg.norm(a[k] - b[k])) if k in a else math.nan for k in MEASURES}


def _branch(env: Any, pre: Any, rule: Any, window: int) -> tuple[np.ndarray, Any]:
    """Restore the recovery entry, run ``rule``'s wrapper for ``window`` chunks; (features at the end, wrapper)."""
    env.restore(pre.snap)
    w = pre.w0.fork(rule)
    ep = run_episode(env, w, copy.deepcopy(pre.ep.obs), copy.deepcopy(pre.ep.info), hooks=_Stop(window))
    return w.policy.features(ep.obs), w


def probe_instance(env: B2FFLiberoEnv, nominal: B2FFLiberoEnv, policy: Any, inst: dict, cfg: EvalConfig) -> dict | None:
    d = _Draw(0, None, None)
    pre = _prefix(env, policy, inst, cfg, {"policy": policy, "suite": inst["suite"]}, d)
    if pre.snap is None:
        return None
    rel = Relations(env, inst["suite"], inst["task_id"])
    window = cfg.recovery.window
    x_nf, _ = _branch(env, pre, NoFix(), window)
    out: dict[str, Any] = {"instance": inst["id"], "suite": inst["suite"], "type": inst["failure"]["type"]}
    out["has_target"] = rel.target is not None
    cands = []
    x_zero = m_zero = None
    x0, w0 = _branch(env, pre, ChosenCandidate(0), window)
    assert w0.ctx is not None
    for i, c in enumerate(w0.ctx.candidates):
        x = x0 if i == 0 else _branch(env, pre, ChosenCandidate(i), window)[0]
        m = np.asarray(c.milestone.payload)
        entry = {"offset": int(c.offset), "hold": rel.dist(x, m), "no_fix": rel.dist(x_nf, m)}
        entry["entry"] = rel.dist(policy.features(pre.ep.obs), m)
        cands.append(entry)
        if c.offset == 0:
            x_zero, m_zero = x, m
    out["candidates"] = cands
    bank = pre.w0.record.bank
    if m_zero is not None:  # the wrong milestone: farthest from the Δ=0 candidate in encode space
        z0 = policy.encode(Milestone(payload=m_zero))
        far = max(range(len(bank)), key=lambda j: float(np.linalg.norm(policy.encode(bank[j + 1]) - z0)))
        mw = bank[far + 1]
        x_w, _ = _branch(env, pre, _Hold(mw), window)
        out["wrong"] = {
            "index": far + 1,
            "path_change_eef": float(np.linalg.norm(x_w[0:3] - x_zero[0:3])),
            "hold": rel.dist(x_w, np.asarray(mw.payload)),
            "zero_held": rel.dist(x_zero, np.asarray(mw.payload)),
            "no_fix": rel.dist(x_nf, np.asarray(mw.payload)),
        }
    out["bank"] = _bank_accuracy(nominal, policy, inst, cfg, bank, rel)
    return out


def _bank_accuracy(nominal: B2FFLiberoEnv, policy: Any, inst: dict, cfg: EvalConfig, bank: Any, rel: Relations) -> list:
    """Per bank milestone v_m: its distances to the nominal run's state after m chunks (no injection)."""
    w = RecoveryWrapper(policy, NoFix(), cfg.make_trigger({"policy": policy, "suite": inst["suite"]}), cfg.recovery)
    options = {"task_id": inst["task_id"], "init_state_id": inst["init_state_id"]}
    obs, info = start_episode(nominal, w, options, seed=cfg.seed, rule_seed=rule_seed(cfg.seed, inst["id"]))
    xs = [policy.features(obs)]

    class _Record(EpisodeHooks):
        def on_decision(self, o: Any, i: dict[str, Any]) -> None:
            xs.append(policy.features(o))

    run_episode(nominal, w, obs, info, hooks=_Record())
    out = []
    for m in range(1, len(bank) + 1):
        if m < len(xs):
            out.append({"m": m, **rel.dist(xs[m], np.asarray(bank[m].payload))})
    return out


def _ci(v: list[float]) -> str:
    v = [x for x in v if not math.isnan(x)]
    if not v:
        return "-"
    lo, hi = stats.bootstrap_ci(v, resamples=5000)
    return f"{100 * np.mean(v):.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _cells(rows: list[dict]) -> list[tuple[str, str, list[dict]]]:
    """(suite, failure type, its rows) for every cell with rows, in suite then TYPES order."""
    out = []
    for suite in sorted({r["suite"] for r in rows}):
        for t in TYPES:
            rs = [r for r in rows if r["suite"] == suite and r["type"] == t]
            if rs:
                out.append((suite, t, rs))
    return out


def report(rows: list[dict], window: int) -> str:
    lines = [
        f"Distances in cm at the end of W = {window} chunks, mean [95 % bootstrap over instances]; 'hold − no-fix' "
        "< 0: holding brings that relation closer to the held milestone's than the policy's own continuation.",
        "",
        "| suite | failure type | instances | Δ | measure | at entry | after holding | after no-fix | hold − no-fix |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for suite, t, rs in _cells(rows):
        for off in (-1, 0, 1, 2, 4):
            cs = [c for r in rs for c in r["candidates"] if c["offset"] == off]
            for k in MEASURES:
                h = [c["hold"][k] for c in cs]
                if all(math.isnan(x) for x in h):
                    continue
                lines.append(
                    f"| {suite} | {t} | {len(cs)} | {off:+d} | {k} | {_ci([c['entry'][k] for c in cs])} | "
                    f"{_ci(h)} | {_ci([c['no_fix'][k] for c in cs])} | "
                    f"{_ci([c['hold'][k] - c['no_fix'][k] for c in cs])} |"
                )
    lines += [
        "",
        "The wrong milestone (the bank's farthest from Δ=0 in encode space), cm:",
        "",
        "| suite | failure type | instances | eef end: wrong vs Δ=0 held | measure | wrong held | Δ=0 held | no-fix |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for suite, t, rs in _cells(rows):
        ws = [r["wrong"] for r in rs if "wrong" in r]
        for k in MEASURES if ws else ():
            lines.append(
                f"| {suite} | {t} | {len(ws)} | {_ci([w['path_change_eef'] for w in ws])} | {k} | "
                f"{_ci([w['hold'][k] for w in ws])} | {_ci([w['zero_held'][k] for w in ws])} | "
                f"{_ci([w['no_fix'][k] for w in ws])} |"
            )
    lines += [
        "",
        "Bank accuracy: each imagined milestone v_m against the nominal run's state after m chunks (same init "
        "state, no injection), cm:",
        "",
        "| suite | m | instances | eef | eef→obj | obj→goal |",
        "|---|---|---|---|---|---|",
    ]
    for suite in sorted({r["suite"] for r in rows}):
        rs = [r for r in rows if r["suite"] == suite]
        for m in (1, 2, 4, 8, 12):
            b = [e for r in rs for e in r["bank"] if e["m"] == m]
            if b:
                lines.append(
                    f"| {suite} | {m} | {len(b)} | " + " | ".join(_ci([e[k] for e in b]) for k in MEASURES) + " |"
                )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="reference")
    p.add_argument("--suites", nargs="+", default=["Object", "Goal"])
    p.add_argument("--per-type", type=int, default=4, help="train instances per failure type and suite")
    p.add_argument("--physics", default="exact", choices=("exact", "split"))
    p.add_argument("--out", type=Path, default=Path("runs/probe/reference"))
    p.add_argument("--publish", action="store_true")
    p.add_argument("--done", action="store_true", help="re-report <out>/probe.jsonl of a finished run, run nothing")
    args = p.parse_args()
    cfg = EvalConfig(physics=args.physics)
    if args.done:
        rows = [json.loads(x) for x in (args.out / "probe.jsonl").read_text().splitlines()]
        head = (args.out / "probe.md").read_text().split("\n\n", 1)[0] + " (re-reported from probe.jsonl)\n\n"
        show("milestone_probe", head + report(rows, cfg.recovery.window), args.publish)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for suite in args.suites:
        policy = make_policy(args.policy, suite)
        kw = env_kwargs(policy)
        env = B2FFLiberoEnv(suite, inject=True, physics=args.physics, **kw)
        nominal = B2FFLiberoEnv(suite, inject=False, physics=args.physics, **kw)
        insts = [i for i in load_instances(suite, "train") if i.get("recoverable", True)]
        for t in TYPES:
            picked = [i for i in insts if i["failure"]["type"] == t][: args.per_type]
            for inst in picked:
                r = probe_instance(env, nominal, policy, inst, cfg)
                if r is not None:
                    rows.append(r)
                    print(f"{inst['id']} ({t}): {len(r['candidates'])} candidates, {time.perf_counter() - t0:.0f} s")
                else:
                    print(f"{inst['id']} ({t}): the trigger never fired (not injected); listed, not probed")
        env.close()
        nominal.close()
    (args.out / "probe.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    head = (
        f"Policy `{args.policy}`, physics {args.physics}, {len(rows)} train instances ({args.per_type} per failure "
        f"type and suite), {time.perf_counter() - t0:.0f} s.\n\n"
    )
    text = head + report(rows, cfg.recovery.window)
    (args.out / "probe.md").write_text(text)
    show("milestone_probe", text, args.publish)


if __name__ == "__main__":
    main()
