"""``b2ff dagger``: rounds of expert takeovers (``b2ff_policy.reference.takeovers``) and retraining
(``train-policy``), from the scripted demos to a checkpoint, resumable.

Round 0 trains on the demos alone (or starts from ``--start``); round k collects takeovers with round k-1's
policy and trains on the demos plus the takeovers of rounds 1..k. Training settings are ``train-policy``'s
own (``--train.*``, a nested ``TrainConfig``); the suite, the output dir and the takeover demos with their
batch share are set per round.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import h5py

from b2ff_gym.suites import get_suite
from b2ff_policy.reference.takeovers import TakeoverConfig, collect_takeovers
from b2ff_policy.reference.train import TrainConfig, train_policy


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Rounds of expert takeovers and retraining, from the scripted demos to a checkpoint (resumable).

    Round 0 is ``train-policy`` on ``--train.demos`` alone (or ``start``); round k collects takeovers with
    round k-1's policy and trains on the demos plus the takeovers of rounds 1..k. Per-round settings take
    one value per round (the last one repeats)."""

    suite: str = "Goal"  # suite to train
    start: Path | None = None  # round-0 checkpoint (None: trained from the demos alone)
    rounds: int = 2  # takeover + retrain rounds after round 0
    # task ids per round, comma-separated ("all" or "": every task), e.g. `--tasks 0,1,3 all`
    tasks: tuple[str, ...] = ("all",)
    rollouts: tuple[int, ...] = (12,)  # policy rollouts per task, per round
    takeovers: int = 3  # expert takeovers per failed rollout
    expert_extra_steps: int = 400  # sim steps the takeover expert may run past the usual horizon
    extra_share: tuple[float, ...] = (0.3,)  # batch share of all takeover demos, per round
    workers: int = 2  # takeover processes
    seed: int = 0  # seeds the takeover points (training: --train.seed)
    out: Path = Path("runs/dagger")  # <out>/<suite>/round_<k>/{policy,takeovers}/
    physics: str = "exact"  # the takeover rollouts' physics (collect-takeovers --physics)
    # every round's train-policy settings (--train.demos: `b2ff collect-demos --placements sampled`'s); the
    # suite (--suite), out, extra demos and extra share are set per round
    train: TrainConfig = TrainConfig()

    def validate(self) -> None:
        """Every round's settings, before hours of work start."""
        if self.rounds < 0:
            raise ValueError(f"rounds must be >= 0, not {self.rounds}")
        t = self.train
        if t.out is not None or t.extra_demos or t.extra_share is not None:
            raise ValueError("dagger sets --train.out, --train.extra-demos and --train.extra-share per round")
        if t.suite != TrainConfig().suite and get_suite(t.suite).name != get_suite(self.suite).name:
            raise ValueError(f"--train.suite {t.suite!r} is not --suite {self.suite!r}: set --suite only")
        for k in range(1, self.rounds + 1):
            self.round_tasks(k)
            _per_round(self.rollouts, k)
            _per_round(self.extra_share, k)

    def round_tasks(self, k: int) -> tuple[int, ...]:
        spec = _per_round(self.tasks, k).strip()
        if spec in ("", "all"):
            return ()
        try:
            return tuple(int(t) for t in spec.split(","))
        except ValueError:
            raise ValueError(f"tasks entry {spec!r} is not a comma-separated list of task ids or 'all'") from None


def _per_round(values: tuple[Any, ...], k: int) -> Any:
    """Round k's (1-based) value of a per-round setting: the k-th entry, the last one repeating."""
    if not values:
        raise ValueError("a per-round setting needs at least one value")
    return values[min(k, len(values)) - 1]


def _takeover_counts(path: Path) -> tuple[int, int]:
    """(takeover demos, failed policy rollouts) of a built takeover file."""
    with h5py.File(path, "r") as f:
        per_task = json.loads(f["data"].attrs["per_task"])
        return int(f["data"].attrs["n_demos"]), sum(v["policy_failed"] for v in per_task.values())


def run_dagger(cfg: DaggerConfig) -> Path:
    """Run (or resume) every round; returns the last round's checkpoint dir."""
    suite = get_suite(cfg.suite).name
    cfg.validate()
    root = cfg.out.absolute() / suite  # absolute: the takeover shards record the collecting checkpoint's path
    defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig()), default=str))

    def trained(out: Path, tcfg: TrainConfig) -> Path:
        meta = out / "config.json"
        want = json.loads(json.dumps(dataclasses.asdict(tcfg.resolved()), default=str))
        if meta.exists() and (out / "model.safetensors").exists():
            have = json.loads(meta.read_text()).get("train")
            if isinstance(have, dict):  # a setting added since that run had its default then
                have = {**{k: v for k, v in defaults.items() if k not in have}, **have}
            if have != want:
                raise ValueError(f"{out} was trained with other settings ({have} != {want}): use another --out")
            print(f"{out}: trained already")
            return out
        return train_policy(tcfg)

    base = dataclasses.replace(cfg.train, suite=suite)
    if cfg.start is not None:
        policy = cfg.start.absolute()
    else:
        policy = trained(root / "round_0" / "policy", dataclasses.replace(base, out=root / "round_0" / "policy"))
    extra: list[Path] = []
    for k in range(1, cfg.rounds + 1):
        print(f"DAgger round {k}/{cfg.rounds}: takeovers with {policy}")
        tk_dir = root / f"round_{k}" / "takeovers"
        collect_takeovers(
            TakeoverConfig(
                suite=suite,
                checkpoint=policy,
                tasks=cfg.round_tasks(k),
                rollouts=_per_round(cfg.rollouts, k),
                takeovers=cfg.takeovers,
                expert_extra_steps=cfg.expert_extra_steps,
                workers=cfg.workers,
                seed=cfg.seed,
                out=tk_dir,
                physics=cfg.physics,
            )
        )
        made, failed = _takeover_counts(tk_dir / f"{suite}.hdf5")
        if not made:
            if not failed:  # nothing left to correct on these placements
                print(f"DAgger round {k}: the policy solved every rollout; stopping with {policy}")
                return policy
            raise RuntimeError(
                f"DAgger round {k}: the expert finished none of its takeovers from {failed} failed rollouts "
                f"(see {tk_dir / 'shards'}); raise --rollouts or --takeovers"
            )
        extra.append(tk_dir)
        out = root / f"round_{k}" / "policy"
        tcfg = dataclasses.replace(base, extra_demos=tuple(extra), extra_share=_per_round(cfg.extra_share, k), out=out)
        policy = trained(out, tcfg)
    print(f"DAgger {suite}: final checkpoint {policy}")
    return policy
