"""A short failure-injection demo with a simple built-in policy: MP4s and a JSON summary.

Each episode runs the chosen policy on an ``-Inject-`` env, one failure type per episode, and writes
``<out>/<suite>_ep<k>_<type>.mp4`` (agentview | wrist, one frame per decision chunk) and
``<out>/summary.json`` (what was requested, what was applied, outcome).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
from tqdm import tqdm

from b2ff_gym.failures import FAILURE_TYPES

DEMO_POLICIES = ("expert", "zero", "random")


@dataclass(frozen=True)
class DemoConfig:
    """A few injected episodes with a built-in policy: MP4s + summary.json."""

    suite: str = "Goal"  # Object, Spatial, Goal or Long
    task_id: int = 1  # a pick-and-place task, so both object failure types apply
    episodes: int = 3  # cycles through gripper_xy, object_xy, object_laydown
    policy: str = "expert"  # "expert" (the privileged scripted expert: it recovers), "zero" or "random"
    action_chunk: int = 10  # sim steps per decision (one rendered frame per chunk)
    horizon: int = 300  # sim steps per episode (the Goal suite's limit)
    failure_step: int = 10  # sim step of the injection (before the expert reaches the bowl)
    seed: int = 0  # seeds the injected failures' draws and the random policy
    out: Path = Path("runs/demo")  # where MP4s and summary.json are written


def _policy_chunk(name: str, rng: np.random.Generator, chunk: int) -> np.ndarray:
    if name == "zero":
        a = np.zeros((chunk, 7), np.float32)
        a[:, -1] = -1.0
        return a
    a = rng.normal(0.0, 0.3, (chunk, 7)).astype(np.float32)
    a[:, 3:6] = 0.0  # keep the top-down gripper orientation
    a[:, -1] = -1.0
    return np.clip(a, -1, 1)


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run the demo and return the summary (also written to ``cfg.out / "summary.json"``)."""
    if cfg.policy not in DEMO_POLICIES:
        raise ValueError(f"policy {cfg.policy!r} is not one of {', '.join(DEMO_POLICIES)}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    expert = cfg.policy == "expert"
    if expert:  # closed loop at every sim step; a frame only at decision points (rendering is slow)
        env = gym.make(
            f"B2FFLibero-{cfg.suite}-Inject-v0", horizon=cfg.horizon, obs_mode="state", render_mode="rgb_array"
        )
    else:
        env = gym.make(f"B2FFLibero-{cfg.suite}-Inject-v0", action_chunk=cfg.action_chunk, horizon=cfg.horizon)
    rng = np.random.default_rng(cfg.seed)
    episodes = []
    for k in tqdm(range(cfg.episodes), desc="demo episodes"):
        ftype = FAILURE_TYPES[k % len(FAILURE_TYPES)]
        t0 = time.perf_counter()
        obs, info = env.reset(
            seed=cfg.seed + k, options={"task_id": cfg.task_id, "failure": {"type": ftype, "step": cfg.failure_step}}
        )
        done = False
        if not expert:
            frames = [np.concatenate([obs["agentview_image"], obs["wrist_image"]], axis=1)]
        if expert:
            from b2ff_gym.expert import ScriptedExpert
            from b2ff_gym.render import render_camera

            policy = ScriptedExpert(env)
            raw = env.unwrapped
            cams = (raw.cameras["agentview_image"], raw.cameras["wrist_image"])
            frames = [np.concatenate([render_camera(raw, c) for c in cams], axis=1)]
            t = 0
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                t += 1
                done = terminated or truncated
                if t % cfg.action_chunk == 0 or done:
                    frames.append(np.concatenate([render_camera(raw, c) for c in cams], axis=1))
        while not done:
            obs, _, terminated, truncated, info = env.step(_policy_chunk(cfg.policy, rng, cfg.action_chunk))
            frames.append(np.concatenate([obs["agentview_image"], obs["wrist_image"]], axis=1))
            done = terminated or truncated
        video = cfg.out / f"{cfg.suite.lower()}_ep{k}_{ftype}.mp4"
        imageio.mimwrite(video, frames, fps=4, macro_block_size=1)
        episodes.append(
            {
                "episode": k,
                "suite": cfg.suite,
                "task_id": info["task_id"],
                "init_state_id": info["init_state_id"],
                "instruction": info["instruction"],
                "failure": info["failure"],
                "recovery_entry": info["recovery_entry"],
                "success": info["is_success"],
                "sim_steps": info["episode_sim_steps"],
                "wall_s": round(time.perf_counter() - t0, 2),
                "video": str(video),
            }
        )
    env.close()
    summary = {"config": {k: str(v) for k, v in cfg.__dict__.items()}, "episodes": episodes}
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    for ep in episodes:
        f = ep["failure"]
        applied = f.get("applied", {})
        value = applied.get("tilt_deg") if f["type"] == "object_laydown" else applied.get("magnitude_m")
        print(
            f"ep{ep['episode']} {f['type']:<15} bin {f['bin']} injected={f['injected']} applied={value} "
            f"object={f.get('object')} success={ep['success']} -> {ep['video']}"
        )
    print(f"summary: {cfg.out / 'summary.json'}")
    return summary
