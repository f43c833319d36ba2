"""Display of familiar-future banks: filmstrip PNGs like the paper's qualitative figures.

    b2ff show-bank --suite Object --task 0 --init-state 0          # runs/show/Object_t0_i0_bank.png

A milestone shows its own ``images`` when the policy made some (an image-foresight VLA); otherwise the
policy renders it with ``render_milestone(env, milestone, like_obs)`` (the reference policy writes its
predicted poses into the env's sim). Row 1 is the imagined bank v_1..v_M; row 2, if given, is what the
nominal policy actually reached at the same chunk indices. Display only: nothing here feeds a decision.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from b2ff_gym.suites import get_suite
from b2ff_policy.bank import BankConfig, FamiliarFutureBank
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import ForesightPolicy, Milestone, NominalPolicy, Observation, RendersMilestones
from b2ff_policy.rollout import EpisodeHooks, run_episode, start_episode

CAMERA = "agentview_image"


def milestone_image(
    policy: ForesightPolicy, env: Any, milestone: Milestone, like: Observation, camera: str = CAMERA
) -> NDArray[np.uint8]:
    """One camera image of a milestone (its own images first, else ``policy.render_milestone``)."""
    if milestone.images and camera in milestone.images:
        return np.asarray(milestone.images[camera], np.uint8)
    if not isinstance(policy, RendersMilestones):
        raise TypeError(
            f"{type(policy).__name__} milestones carry no {camera!r} image and the policy has no "
            "render_milestone(env, milestone, like_obs): nothing to display"
        )
    return np.asarray(policy.render_milestone(env, milestone, like)[camera], np.uint8)


def save_filmstrip(
    rows: list[list[NDArray[np.uint8]]],
    path: str | Path,
    *,
    col_labels: list[str],
    row_labels: list[str],
    title: str = "",
    boxes: dict[tuple[int, int], str] | None = None,
) -> Path:
    """Grid of images with labels -> PNG; ``boxes[(row, col)] = color`` frames a cell (thick for red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(1.3 * n_cols, 1.45 * n_rows + 0.4), squeeze=False)
    for r, row in enumerate(rows):
        for c in range(n_cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c < len(row):
                ax.imshow(row[c])
                color = (boxes or {}).get((r, c))
                if color:
                    for sp in ax.spines.values():
                        sp.set_edgecolor(color)
                        sp.set_linewidth(3.0 if color == "red" else 1.8)
            else:
                ax.axis("off")
            if r == 0 and c < len(col_labels):
                ax.set_title(col_labels[c], fontsize=7)
            if c == 0:
                ax.set_ylabel(row_labels[r], fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def bank_filmstrip(
    policy: ForesightPolicy,
    env: Any,
    bank: FamiliarFutureBank,
    obs0: Observation,
    path: str | Path,
    *,
    real: list[NDArray[np.uint8]] | None = None,
    title: str = "",
    camera: str = CAMERA,
    candidates: list[int] | None = None,
    chosen: int | None = None,
    good: list[int] | None = None,
) -> Path:
    """PNG of o_0 and the imagined v_1..v_M (and, if ``real`` is given, the frames actually reached
    after 0..M chunks, ``real[0]`` being o_0). Bank indices in ``candidates`` (C_f) are framed blue
    (green if in ``good``), the ``chosen`` one red."""
    first = np.asarray(obs0[camera], np.uint8) if camera in obs0 else milestone_image(policy, env, bank.origin, obs0)
    imagined = [first] + [milestone_image(policy, env, bank[m], obs0, camera) for m in range(1, len(bank) + 1)]
    rows, labels = [imagined], ["imagined"]
    if real is not None:
        rows.append(list(real))
        labels.append("executed")
    cols = ["o_0"] + [f"v_{m}" for m in range(1, len(bank) + 1)]
    boxes = {(0, m): ("tab:green" if m in (good or []) else "tab:blue") for m in candidates or []}
    if chosen is not None:
        boxes[(0, chosen)] = "red"
        cols[chosen] += " (v*)"
    return save_filmstrip(rows, path, col_labels=cols, row_labels=labels, title=title, boxes=boxes)


@dataclasses.dataclass(frozen=True)
class ShowBankConfig:
    """Imagine a familiar-future bank from an init state and save it as a filmstrip PNG."""

    suite: str = "Object"  # Object, Spatial, Goal or Long
    task: int = 0  # task id in the suite
    init_state: int = 0  # standard LIBERO init state id
    policy: str = "reference"  # policy spec (b2ff_policy.policies), e.g. reference,checkpoint=runs/policy/{suite}
    bank: BankConfig = BankConfig()  # M: milestones shown (--bank.size); the offsets are not used here
    executed: bool = True  # add a second row: the nominal policy's real frames at the same chunk indices
    camera_size: int = 128  # side of the rendered frames (px)
    out: Path | None = None  # PNG (default: runs/show/<suite>_t<task>_i<init>_bank.png)


class _Frames(EpisodeHooks):
    """The agent-view frame at each of the first ``size`` decision points after o_0."""

    def __init__(self, size: int, obs0: Observation) -> None:
        self.size, self.real = size, [np.asarray(obs0[CAMERA])]

    def pause(self, obs: Observation, info: dict[str, Any]) -> bool:
        return len(self.real) > self.size

    def on_decision(self, obs: Observation, info: dict[str, Any]) -> None:
        self.real.append(np.asarray(obs[CAMERA]))


def show_bank(cfg: ShowBankConfig) -> Path:

    os.environ.setdefault("MUJOCO_GL", "egl")
    from b2ff_gym.env import B2FFLiberoEnv

    name = get_suite(cfg.suite).name
    policy = make_policy(cfg.policy, name)
    env = B2FFLiberoEnv(
        name,
        obs_mode="rgb+state",
        task_id=cfg.task,
        action_chunk=policy.chunk_length,
        camera_height=cfg.camera_size,
        camera_width=cfg.camera_size,
    )
    try:
        obs0, info = start_episode(env, policy, {"init_state_id": cfg.init_state}, seed=0)
        bank = FamiliarFutureBank.build(policy, obs0, cfg.bank.size)
        real = None
        if cfg.executed:
            snap = env.snapshot()
            frames = _Frames(cfg.bank.size, obs0)
            run_episode(env, NominalPolicy(policy), obs0, info, hooks=frames)
            real = frames.real
            env.restore(snap)
        out = cfg.out or Path("runs/show") / f"{name}_t{cfg.task}_i{cfg.init_state}_bank.png"
        title = f"{name} task {cfg.task}, init {cfg.init_state}: {info['instruction']}"
        path = bank_filmstrip(policy, env, bank, obs0, out, real=real, title=title)
    finally:
        env.close()
    print(f"wrote {path}")
    return path
