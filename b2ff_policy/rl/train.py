"""``b2ff train-residual``: a residual RL baseline (SAC, stable-baselines3) on ``B2FFLibero-<Suite>-Recover-v0``,
at a simulator budget given in sim steps (issue "Recovery as an RL problem").

    b2ff train-residual --suite Object                     # the budget of the shipped Object selector labels
    b2ff train-residual --suite Object --budget 20000 --out runs/residual_smoke

Training episodes start at recovery entries of ``train`` instances whose init states are not held out; every
``--eval-every`` env steps the deterministic actor runs on held-out ``train`` init states (draw 0), beside the
base policy's no-fix on the same entries: the learning curve. Writes ``<out>/<suite>/``:

    final/actor.safetensors + actor.json   the actor (numpy-loadable: ``residual,checkpoint=<out>/<suite>/final``)
    state/                                 the resumable state: weights, optimiser moments, replay buffer, counters
    curve.csv, curve.png                   held-out success against env steps and sim steps
    train.jsonl                            one line per training episode (its board row)
    summary.json                           budget, steps, hours, the final point

The budget counts each (instance, draw) prefix once (its sim steps up to the entry, whether run here or read
from the entry cache: what collecting it cost) and every sim step run from an entry; evaluation is counted
apart. A resumed run continues from the last state (its optimiser moments and replay buffer included; the
torch and env random streams restart, so it is not bit for bit an uninterrupted run).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from b2ff_gym.instances import load_instances
from b2ff_policy.leaderboard.config import ENTRY_CACHE
from b2ff_policy.policies import fingerprint
from b2ff_policy.rl import state as rl_state
from b2ff_policy.rl.recover import RecoverEnv
from b2ff_policy.rl.residual import DEFAULT_SCALE, actor_from_sb3

# what the shipped Object selector labels cost to collect: sim steps executed by their label run
# (benchmarks/data/labels/train_draws, Object: 70 instances, K = 2-4 draws; python benchmarks/rl_budget.py)
LABEL_BUDGET = {"Object": 161_643}


@dataclasses.dataclass(frozen=True)
class ResidualTrainConfig:
    """Train a residual on a frozen base policy's recovery entries (SAC)."""

    suite: str = "Object"  # the suite whose train instances the episodes start from
    base: str = "reference"  # the frozen base policy's spec
    # sim steps to spend (prefixes once per (instance, draw), plus every step from the entries); None: what the
    # suite's shipped selector labels cost to collect (LABEL_BUDGET)
    budget: int | None = None
    residual_scale: float = DEFAULT_SCALE  # action units per unit of residual (x, y, z, gripper)
    shaping: float = 0.0  # potential-based shaping coefficient (0: sparse success only)
    gamma: float = 0.99  # SAC's discount (and the shaping's)
    holdout: float = 0.2  # share of the train init states held out for the learning curve
    eval_every: int = 2000  # env steps (chunks) between learning-curve points
    eval_instances: int = 20  # held-out train instances per curve point (draw 0)
    draws: tuple[int, ...] = (0, 1)  # the noise draws training episodes start in
    net: tuple[int, ...] = (256, 256)  # actor and critic hidden layers
    lr: float = 3e-4  # Adam learning rate
    batch: int = 256  # SAC minibatch
    learning_starts: int = 500  # env steps of random residuals before updates start
    checkpoint_every: int = 2000  # env steps between saved states
    seed: int = 0  # seeds the split, SAC and the episodes' draws
    physics: str = "exact"  # the env's physics (entries are cached per physics)
    entry_cache: str = ENTRY_CACHE  # the recovery-entry cache shared with boards and label runs
    task_cache: int = 10  # task models the env keeps (resets switch tasks often)
    threads: int = 2  # torch CPU threads
    envs: int = 1  # training envs (> 1: stable-baselines3's SubprocVecEnv, a LIBERO env per process)
    out: Path = Path("runs/residual")  # <out>/<suite>/...

    def resolved_budget(self) -> int:
        if self.budget is not None:
            return int(self.budget)
        if self.suite not in LABEL_BUDGET:
            raise ValueError(f"no label budget recorded for {self.suite}: pass --budget SIM_STEPS")
        return LABEL_BUDGET[self.suite]


def split_by_init_state(insts: list[dict[str, Any]], holdout: float, seed: int) -> tuple[list[dict], list[dict]]:
    """(fit, held out): whole (task, init state) groups held out, ``holdout`` of them (seeded)."""
    groups = sorted({(i["task_id"], i["init_state_id"]) for i in insts})
    rng = np.random.default_rng(seed)
    k = int(round(holdout * len(groups)))
    held = {groups[j] for j in rng.permutation(len(groups))[:k]}
    fit = [i for i in insts if (i["task_id"], i["init_state_id"]) not in held]
    out = [i for i in insts if (i["task_id"], i["init_state_id"]) in held]
    return fit, out


def _env(cfg: ResidualTrainConfig, instances: list[dict[str, Any]], draws: tuple[int, ...]) -> Any:
    return RecoverEnv(
        cfg.suite,
        base_policy=cfg.base,
        split="train",
        residual_scale=cfg.residual_scale,
        shaping=cfg.shaping,
        gamma=cfg.gamma,
        physics=cfg.physics,
        entry_cache=cfg.entry_cache,
        draws=draws,
        task_cache=cfg.task_cache,
        instances=instances,
    )


@dataclasses.dataclass(frozen=True)
class _EnvFactory:
    """A picklable env maker for SubprocVecEnv."""

    cfg: ResidualTrainConfig
    instances: list[dict[str, Any]]

    def __call__(self) -> Any:
        return _env(self.cfg, self.instances, self.cfg.draws)


def evaluate(env: Any, act: Any, instances: list[dict[str, Any]]) -> dict[str, Any]:
    """Success of ``act(obs) -> residual`` from each instance's entry (draw 0): rate, rows, sim steps run."""
    rows, steps = [], 0
    for inst in instances:
        try:
            obs, _ = env.reset(seed=0, options={"instance": inst["id"], "draw": 0})
        except ValueError:  # not injected under the base policy: not a recovery to evaluate
            continue
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(act(obs))
            steps += int(info.get("budget_sim_steps", 0))
            done = term or trunc
        rows.append(info["row"])
    rate = float(np.mean([r["success"] for r in rows])) if rows else float("nan")
    return {"success": rate, "n": len(rows), "rows": rows, "sim_steps": steps}


def train_residual(cfg: ResidualTrainConfig) -> Path:
    """Train (or resume) and export the actor; returns ``<out>/<suite>/final``."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(cfg.threads)
    budget = cfg.resolved_budget()
    root = cfg.out / cfg.suite
    root.mkdir(parents=True, exist_ok=True)
    insts = [i for i in load_instances(cfg.suite, "train") if i.get("recoverable", True)]
    fit, held = split_by_init_state(insts, cfg.holdout, cfg.seed)
    held = held[: cfg.eval_instances]
    eval_env = _env(cfg, held, (0,))
    if cfg.envs > 1:  # each process draws from all fit instances, with its own seed (SB3 seeds env k with seed + k)
        vec = SubprocVecEnv([_EnvFactory(cfg, fit) for _ in range(cfg.envs)], start_method="spawn")
    else:
        vec = DummyVecEnv([lambda: _env(cfg, fit, cfg.draws)])
    model = SAC(
        "MlpPolicy",
        vec,
        learning_rate=cfg.lr,
        buffer_size=max(1000, budget // 5),
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch,
        gamma=cfg.gamma,
        seed=cfg.seed,
        policy_kwargs={"net_arch": list(cfg.net)},
        device="cpu",
        verbose=0,
    )
    meta = {"config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)), "budget": budget}
    counters = {"sim_steps": 0, "episodes": 0, "eval_sim_steps": 0, "wall_s": 0.0}
    curve: list[dict[str, Any]] = []
    if rl_state.exists(root / "state"):
        counters, curve = rl_state.load(model, root / "state", meta)
        print(f"resumed at {model.num_timesteps} env steps, {counters['sim_steps']} sim steps")
    if not curve:  # the base policy's no-fix on the held-out entries, then the untrained actor
        zero = evaluate(eval_env, lambda o: np.zeros(4, np.float32), held)
        counters["eval_sim_steps"] += zero["sim_steps"]
        curve.append(_point(model, counters, evaluate(eval_env, _actor_fn(model), held), zero["success"]))
        _write_curve(root, curve)
    base_rate = curve[0]["base_no_fix"]
    t0 = time.perf_counter() - counters["wall_s"]
    bar = tqdm(total=budget, initial=counters["sim_steps"], desc="residual SAC", unit="sim step")

    class Budget(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                n = int(info.get("budget_sim_steps", 0))
                counters["sim_steps"] += n
                bar.update(n)
                if "row" in info:
                    counters["episodes"] += 1
                    with open(root / "train.jsonl", "a") as f:
                        f.write(json.dumps({**info["row"], "env_steps": self.num_timesteps}, default=str) + "\n")
            counters["wall_s"] = time.perf_counter() - t0
            if self.num_timesteps % cfg.eval_every == 0:
                ev = evaluate(eval_env, _actor_fn(self.model), held)
                counters["eval_sim_steps"] += ev["sim_steps"]
                curve.append(_point(self.model, counters, ev, base_rate))
                bar.set_postfix(heldout=f"{ev['success']:.2f}", base=f"{base_rate:.2f}")
                _write_curve(root, curve)
            if self.num_timesteps % cfg.checkpoint_every == 0:
                rl_state.save(self.model, root / "state", meta, counters, curve)
            return counters["sim_steps"] < budget

    if counters["sim_steps"] < budget:
        model.learn(total_timesteps=10**9, callback=Budget(), reset_num_timesteps=False, progress_bar=False)
    bar.close()
    if curve[-1]["env_steps"] != model.num_timesteps:
        ev = evaluate(eval_env, _actor_fn(model), held)
        counters["eval_sim_steps"] += ev["sim_steps"]
        curve.append(_point(model, counters, ev, base_rate))
    rl_state.save(model, root / "state", meta, counters, curve)
    _write_curve(root, curve)
    base = eval_env.policy
    actor = actor_from_sb3(
        model,
        {
            "base": cfg.base,
            "base_sha": fingerprint(base)["sha"],
            "suite": cfg.suite,
            "scale": cfg.residual_scale,
            "obs_dim": int(eval_env.observation_space.shape[0]),
            "algorithm": "SAC (stable-baselines3)",
            "train": meta["config"],
            "env_steps": int(model.num_timesteps),
            "sim_steps": counters["sim_steps"],
        },
    )
    final = actor.save(root / "final")
    summary = {
        "budget_sim_steps": budget,
        "sim_steps": counters["sim_steps"],
        "eval_sim_steps": counters["eval_sim_steps"],
        "env_steps": int(model.num_timesteps),
        "episodes": counters["episodes"],
        "hours": round(counters["wall_s"] / 3600, 3),
        "train_instances": len(fit),
        "heldout_instances": len(held),
        "final": curve[-1],
        "actor_sha": actor.sha(),
    }
    (root / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return final


def _actor_fn(model: Any) -> Any:
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _point(model: Any, counters: dict[str, Any], ev: dict[str, Any], base: float) -> dict[str, Any]:
    return {
        "env_steps": int(model.num_timesteps),
        "sim_steps": int(counters["sim_steps"]),
        "episodes": int(counters["episodes"]),
        "heldout_success": ev["success"],
        "heldout_n": ev["n"],
        "base_no_fix": base,
        "wall_s": round(float(counters["wall_s"]), 1),
    }


def _write_curve(root: Path, curve: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(root / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(curve[0]))
        w.writeheader()
        w.writerows(curve)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([c["env_steps"] for c in curve], [100 * c["heldout_success"] for c in curve], "o-", label="residual (SAC)")
    ax.axhline(100 * curve[0]["base_no_fix"], color="k", ls="--", label="base no-fix")
    ax.set_xlabel("env steps (chunks)")
    ax.set_ylabel(f"held-out train success (%, n={curve[-1]['heldout_n']})")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(root / "curve.png", dpi=150)
    plt.close(fig)
