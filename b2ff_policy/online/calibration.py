"""Online-trigger calibration (paper App. B.2, "Calibration and Runtime Protocol").

Thresholds and fitted models come from the policy's own successful rollouts on sampled placements
(``collect.py``), never from the 50 standard init states (they measure false triggers) and never from
``test`` instances. Each metric is cross-fitted: fitted on one half of the trajectories and scored on
the other, so a nearest-neighbour distance is not scored against itself; its threshold is the
``quantile`` of those out-of-fold per-trajectory maxima (1.0: no calibration trajectory would have
fired), times ``margin``. The stored models are then fitted on all trajectories. Frozen before
evaluation, bound to the policy like the selector (its fingerprint per suite).

Stored as ``config.json`` (``b2ff-trigger/1``: per suite the enabled metrics, thresholds, lineage) +
``model.safetensors`` (every metric's arrays as ``<suite>/<metric>/<name>``); never pickle.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file

from b2ff_policy.online.metrics import METRICS, Params, Trajectory, enabled_metrics, make_metric
from b2ff_policy.reference.policy import checkpoint_fingerprint

FORMAT = "b2ff-trigger/1"
# the shipped calibration of the reference policy (the four suites)
SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "triggers" / "reference"


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """How thresholds are set from the successful calibration trajectories."""

    quantile: float = 1.0  # of the out-of-fold per-trajectory maxima (1.0: their max)
    margin: float = 1.0  # threshold = quantile * margin
    folds: int = 2  # cross-fitting folds (by trajectory)
    metrics: tuple[str, ...] = tuple(METRICS)  # fitted (every one, so any enabled set can run)

    def validate(self) -> None:
        if not 0.0 < self.quantile <= 1.0:
            raise ValueError(f"quantile must be in (0, 1], got {self.quantile}")
        if not self.margin > 0:
            raise ValueError(f"margin must be > 0, got {self.margin}")
        if self.folds < 2:
            raise ValueError(f"folds must be >= 2, got {self.folds}")
        for m in self.metrics:
            make_metric(m)


@dataclasses.dataclass
class SuiteCalibration:
    """One suite's calibrated trigger: per metric its fitted arrays and threshold."""

    suite: str
    enabled: tuple[str, ...]
    thresholds: dict[str, float]
    params: dict[str, Params]
    meta: dict[str, Any]  # policy_sha, trajectories, out-of-fold maxima, ...


def fold_ids(trajs: list[Trajectory], folds: int) -> list[int]:
    """Each trajectory's fold: round robin within its task, so every fold holds every task."""
    seen: dict[int, int] = {}
    out = []
    for tr in trajs:
        out.append(seen.get(tr.task, 0) % folds)
        seen[tr.task] = seen.get(tr.task, 0) + 1
    return out


def out_of_fold_maxima(name: str, trajs: list[Trajectory], folds: int) -> list[float]:
    """Per trajectory, the max score of metric ``name`` fitted on the other folds' trajectories."""
    metric = make_metric(name)
    fold = fold_ids(trajs, folds)
    out = [0.0] * len(trajs)
    for f in range(folds):
        params = metric.fit([tr for tr, g in zip(trajs, fold, strict=True) if g != f])
        for i in (i for i, g in enumerate(fold) if g == f):
            s = metric.scores(params, trajs[i])
            out[i] = float(s.max()) if len(s) else 0.0
    return out


def calibrate_suite(
    suite: str, trajs: list[Trajectory], config: CalibrationConfig, meta: dict[str, Any] | None = None
) -> SuiteCalibration:
    """Cross-fitted thresholds and all-data models for one suite's successful trajectories."""
    config.validate()
    tasks = sorted({tr.task for tr in trajs})
    short = [t for t in tasks if sum(tr.task == t for tr in trajs) < config.folds]
    if not trajs or short:
        raise ValueError(
            f"{suite}: every task needs at least {config.folds} successful calibration trajectories "
            f"(tasks short of that: {short or 'all'}): collect more rollouts (--rollouts)"
        )
    thresholds, params, maxima = {}, {}, {}
    for name in config.metrics:
        mx = out_of_fold_maxima(name, trajs, config.folds)
        maxima[name] = [round(x, 6) for x in mx]
        thresholds[name] = float(np.quantile(mx, config.quantile)) * config.margin
        params[name] = make_metric(name).fit(trajs)
    info = dict(meta or {})
    versions = {name: make_metric(name).version for name in config.metrics}
    info |= {"trajectories": len(trajs), "tasks": tasks, "out_of_fold_max": maxima, "metric_versions": versions}
    return SuiteCalibration(suite, enabled_metrics(suite), thresholds, params, info)


def save(cals: list[SuiteCalibration], out: str | Path, config: CalibrationConfig, extra: dict | None = None) -> Path:
    """Write (or update: other suites already there are kept) a calibration dir."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {"format": FORMAT, "suites": {}}
    tensors: dict[str, np.ndarray] = {}
    if (out / "config.json").exists():
        meta = json.loads((out / "config.json").read_text())
        keep = {s for s in meta["suites"] if s not in {c.suite for c in cals}}
        meta["suites"] = {s: meta["suites"][s] for s in keep}
        tensors = {k: v for k, v in load_file(str(out / "model.safetensors")).items() if k.split("/")[0] in keep}
    for c in cals:
        meta["suites"][c.suite] = {
            "enabled": list(c.enabled),
            "thresholds": c.thresholds,
            "config": dataclasses.asdict(config),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            **c.meta,
            **(extra or {}),
        }
        for m, arrays in c.params.items():
            for k, v in arrays.items():
                tensors[f"{c.suite}/{m}/{k}"] = np.ascontiguousarray(v)
    save_file(tensors, str(out / "model.safetensors"))
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


def thresholds_from_maxima(maxima: dict[str, Any], quantile: float, margin: float) -> dict[str, float]:
    """Per metric, the ``quantile`` of its per-trajectory maxima times ``margin`` (how ``calibrate_suite``
    sets thresholds; with the stored out-of-fold maxima, a new setting needs no new rollouts)."""
    CalibrationConfig(quantile=quantile, margin=margin).validate()
    return {m: float(np.quantile(np.asarray(v, np.float64), quantile)) * margin for m, v in maxima.items()}


def heldout_false_share(
    maxima: dict[str, Any], enabled: tuple[str, ...], quantile: float, margin: float, folds: int = 2
) -> float:
    """Share of calibration trajectories on which the OR of ``enabled`` would fire at thresholds set without
    them: the trajectories are split in ``folds`` (by index), each fold's thresholds come from the others'
    out-of-fold maxima. A nominal false-trigger estimate on held-out calibration placements (the metric
    models are already out of fold; this holds the threshold out too), never on standard inits or test."""
    mx = {m: np.asarray(maxima[m], np.float64) for m in enabled}
    n = len(next(iter(mx.values()))) if mx else 0
    if n < folds:
        raise ValueError(f"{n} calibration trajectories: need at least {folds}")
    fold = np.arange(n) % folds
    fired = 0
    for f in range(folds):
        th = thresholds_from_maxima({m: v[fold != f] for m, v in mx.items()}, quantile, margin)
        hit = np.zeros(n, bool)
        for m, v in mx.items():
            hit |= v > th[m]  # the OR fires on a trajectory iff some metric's max crosses (trigger: score > tau)
        fired += int(hit[fold == f].sum())
    return fired / n


def rethreshold(src: str | Path, out: str | Path, settings: dict[str, tuple[float, float]], why: str) -> Path:
    """A copy of calibration ``src`` at ``out`` whose suites in ``settings`` (suite -> (quantile, margin))
    get thresholds from their stored out-of-fold maxima; the models are unchanged. ``why`` (how the
    setting was chosen) goes into the lineage."""
    src, out = Path(src), Path(out)
    meta = json.loads((src / "config.json").read_text())
    for suite, (q, m) in settings.items():
        if suite not in meta["suites"]:
            raise ValueError(f"the trigger calibration at {src} has no {suite}")
        s = meta["suites"][suite]
        s["thresholds"] = thresholds_from_maxima(s["out_of_fold_max"], q, m)
        s["config"] = {**s["config"], "quantile": q, "margin": m}
        s["rethresholded"] = {"from": calibration_sha(src), "why": why}
    out.mkdir(parents=True, exist_ok=True)
    if src.resolve() != out.resolve():
        shutil.copy(src / "model.safetensors", out / "model.safetensors")
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


def calibration_sha(path: str | Path) -> str:
    """16 hex digits over a calibration dir's config.json and weights (the checkpoints' own fingerprint)."""
    return checkpoint_fingerprint(path)


def load(path: str | Path, suite: str) -> SuiteCalibration:
    """One suite's calibration from a dir written by ``save``; a clear error if it has none."""
    path = Path(path)
    if not (path / "config.json").exists():
        raise ValueError(
            f"no trigger calibration at {path} (config.json + model.safetensors): run b2ff calibrate-trigger"
        )
    meta = json.loads((path / "config.json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a trigger calibration ({FORMAT}); its format is {meta.get('format')!r}")
    if suite not in meta["suites"]:
        raise ValueError(f"the trigger calibration at {path} has no {suite} (it has {', '.join(meta['suites'])})")
    s = meta["suites"][suite]
    have = s.get("metric_versions", {})  # none stored: made before metrics had versions (all 1)
    stale = [m for m in s["thresholds"] if m in METRICS and int(have.get(m, 1)) != METRICS[m].version]
    if stale:
        raise ValueError(
            f"the trigger calibration at {path} ({suite}) was made with another version of "
            + ", ".join(f"{m} (v{int(have.get(m, 1))}, now v{METRICS[m].version})" for m in stale)
            + ": recalibrate with b2ff calibrate-trigger (its --runs file, where kept, needs no new episodes)"
        )
    params: dict[str, Params] = {}
    for k, v in load_file(str(path / "model.safetensors")).items():
        su, m, name = k.split("/", 2)
        if su == suite:
            params.setdefault(m, {})[name] = v
    for m in s["thresholds"]:
        params.setdefault(m, {})
    return SuiteCalibration(suite, tuple(s["enabled"]), {k: float(v) for k, v in s["thresholds"].items()}, params, s)
