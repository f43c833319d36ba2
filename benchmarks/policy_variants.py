"""Which reference policy to wrap (issue "Raise the ceiling where it is low"): per variant and suite, nominal
success, no-fix and each fixed offset over noise draws, and the learnable ceiling over C_f ∪ {no-fix},
then the decision rule.

    python benchmarks/policy_variants.py --suite Long \
        --variants shipped=reference "gn05=reference,checkpoint=runs/variants/gn05/{suite}" [--publish]

Per variant (resumable; each step is an existing command):

    b2ff collect-labels --suites S --policy SPEC --n 40 --draws 4                 no-fix, offsets, ceiling (train)
    python benchmarks/policy_success.py --suites S --policy SPEC --n-init 50     nominal, 50 standard inits per task

The decision (per suite): a variant passes when its nominal success and its no-fix over draws are each at
least the shipped policy's minus 2 points; of those, the one with the largest ceiling above no-fix ships.
Variants are trained only from demos and imitation augmentations (``b2ff train-policy``, ``--init`` to
fine-tune): choosing among them by recovery rollouts selects a policy, it trains none. Writes
``--out/<name>/`` per variant. ``--no-run`` reads the label dirs as they are: with ``--common`` (the default)
every variant is scored on the instances all of them have labels for, so runs in progress compare paired.
``--publish`` appends the table to ``benchmarks/results/policy_variants.md``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py

HERE = Path(__file__).resolve().parent
FLOOR = 0.02  # nominal and no-fix may be at most 2 points below the shipped policy's


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Long"
    # NAME=SPEC per variant; the first is the reference the floors compare with (the shipped policy)
    variants: tuple[str, ...] = ("shipped=reference",)
    n: int = 40  # train instances (labels)
    draws: int = 4  # K
    n_init: int = 50  # standard init states per task (nominal)
    workers: int = 2
    out: Path = Path("runs/variants")
    # a label dir to reuse for a variant (NAME=DIR), e.g. the unpacked shard for the shipped policy
    labels_from: tuple[str, ...] = ()
    # a nominal success already measured for a variant (NAME=FRACTION, e.g. the shipped policy's from
    # benchmarks/results/policy_success.md): used instead of running it, and the table says so
    nominal_known: tuple[str, ...] = ()
    nominal: bool = True  # --no-nominal: the labels only (the table then says the floors are unknown)
    run: bool = True  # --no-run: read the variants' label dirs (and nominal files) as they are
    # every variant's ceiling over the instances all of them have labels for (paired; --no-common: each
    # over all of its own)
    common: bool = True
    paired_with: str | None = None  # the variant the paired differences compare with (default: the first)
    publish: bool = False  # append to benchmarks/results/policy_variants.md


def _pairs(items: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for it in items:
        name, eq, value = it.partition("=")
        if not eq or not name:
            raise ValueError(f"{it!r} is not NAME=VALUE")
        out[name] = value
    return out


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def collect(args: Args, name: str, spec: str, labels: Path | None, known: float | None) -> None:
    """Run (or finish: both commands resume) a variant's labels and, unless given, its nominal success."""
    d = args.out / name
    _run(
        [sys.executable, "-m", "b2ff_policy.cli", "collect-labels", "--suites", args.suite, "--policy", spec]
        + ["--n", str(args.n), "--draws", str(args.draws), "--workers", str(args.workers)]
        + ["--out", str(labels or d / "labels")]
    )
    if known is None and args.nominal:
        _run(
            [sys.executable, str(HERE / "policy_success.py"), "--suites", args.suite, "--policy", spec]
            + ["--n-init", str(args.n_init), "--workers", str(args.workers), "--out", str(d / "nominal.jsonl")]
            + ["--table", str(d / "nominal.md")]
        )


def measure(args: Args, name: str, spec: str, samples: list[dict], known: float | None) -> dict:
    """A variant's row from its label samples and nominal file."""
    from b2ff_policy.selector.ceiling import context_tables, suite_ceilings

    tables = context_tables(samples)
    found = suite_ceilings(tables)
    if args.suite not in found:
        raise SystemExit(f"{name}: no {args.suite} label contexts with >= 2 draws yet (run it, or wait for it)")
    ceil = found[args.suite]
    union = ceil["C_f+no-fix"]
    episodes: int | None = None  # given, or not run
    nominal = args.out / name / "nominal.jsonl"
    if known is None and nominal.exists():
        rows = [json.loads(x) for x in nominal.read_text().splitlines() if x.strip()]
        known = sum(bool(r["success"]) for r in rows) / max(1, len(rows))
        episodes = len(rows)
    return {
        "variant": name,
        "policy": spec,
        "nominal": known,
        "episodes": episodes,
        "contexts": ceil["contexts"],
        "draws": ceil["draws"],
        "no_fix": ceil["no_fix"],
        "offsets": ceil["offsets"],
        "ceiling": union["ceiling_lodo"],
        "ceiling_cf": ceil["C_f"]["ceiling_lodo"],
        "headroom": union["ceiling_lodo"] - ceil["no_fix"],
        "per_context": per_context(tables),
    }


def per_context(tables: list[dict]) -> dict[str, dict[str, float]]:
    """Per context (instance) of ``context_tables``: its leave-one-draw-out ceilings and no-fix over draws,
    for paired comparisons between variants."""
    from b2ff_policy import stats

    out = {}
    for t in tables:
        if t["no_fix"] is None or len(t["cand"]) < 2:
            continue
        out[t["instance"]] = {
            "ceiling_cf": stats.lodo_value(t["cand"]),
            "ceiling": stats.lodo_value(stats.with_column(t["cand"], t["no_fix"])),
            "no_fix": float(np.mean(t["no_fix"])),
        }
    return out


def paired(ref: dict, other: dict, key: str) -> tuple[float, tuple[float, float], int]:
    """Mean per-context difference other - ref of ``key`` (``headroom``: ceiling - no-fix) over the contexts
    both have, its 95 % paired bootstrap interval and the number of contexts."""
    from b2ff_policy.stats import bootstrap_ci

    def val(c: dict) -> float:
        return c["ceiling"] - c["no_fix"] if key == "headroom" else c[key]

    both = sorted(set(ref) & set(other))
    d = [val(other[i]) - val(ref[i]) for i in both]
    return (float(np.mean(d)) if d else float("nan")), bootstrap_ci(d), len(both)


def label_samples(lab: Path, suite: str, n: int) -> list[dict]:
    """The label samples of ``suite`` among the board's first ``n`` train instances (a reused label dir
    may hold more, with fewer draws); none if the run has written none yet."""
    from b2ff_gym.instances import load_instances
    from b2ff_policy.leaderboard import balanced
    from b2ff_policy.oracle_data import load_oracle_dataset

    path = lab / f"oracle_{suite}_train.hdf5"
    if not path.exists():
        return []
    ids = {i["id"] for i in balanced(load_instances(suite, "train"), n)}
    return [x for x in load_oracle_dataset(path) if _instance(x) in ids]


def _instance(sample: dict) -> str:
    return str(sample["attrs"].get("source_instance", sample["attrs"].get("instance")))


def decide(results: list[dict]) -> tuple[list[dict], str | None]:
    """Mark each variant's floors; the name of the variant to ship (the reference if none beats it)."""
    ref = results[0]
    for r in results:
        nominal_ok = None if r["nominal"] is None or ref["nominal"] is None else r["nominal"] >= ref["nominal"] - FLOOR
        r["passes"] = None if nominal_ok is None else nominal_ok and r["no_fix"] >= ref["no_fix"] - FLOOR
    if any(r["passes"] is None for r in results):
        return results, None  # a floor is unknown: no decision
    ok = [r for r in results if r["passes"]]
    best = max(ok, key=lambda r: r["headroom"]) if ok else None
    return results, None if best is None else best["variant"]


def _markdown(args: Args, results: list[dict], best: str | None, only: set[str] | None) -> str:
    p = lambda x: f"{100 * x:.1f}"  # noqa: E731
    over = f"the {len(only)} of them labelled by every variant" if only is not None else "each variant's own"
    lines = [
        f"- suite {args.suite}; nominal on {args.n_init} standard inits per task; no-fix, offsets and the "
        f"leave-one-draw-out ceiling on {args.n} train instances ({over}) over K = {args.draws} draws; "
        "contexts: instances where the failure was injected",
        "",
        "| variant | policy | nominal | contexts | no-fix | Δ=−1 / 0 / +1 / +2 / +4 | ceiling C_f "
        "| ceiling C_f ∪ nf | above no-fix | floors |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        offs = " / ".join(p(v) for v in r["offsets"].values())
        lines.append(
            f"| {r['variant']} | `{r['policy']}` | "
            f"{'not run' if r['nominal'] is None else p(r['nominal']) + ('' if r['episodes'] else ' (given)')} | "
            f"{r['contexts']} | {p(r['no_fix'])} | {offs} | "
            f"{p(r['ceiling_cf'])} | {p(r['ceiling'])} | {100 * r['headroom']:+.1f} | "
            f"{'unknown' if r['passes'] is None else 'pass' if r['passes'] else 'fail'} |"
        )
    ref = next((r for r in results if r["variant"] == args.paired_with), results[0])
    lines += ["", f"Paired against `{ref['variant']}` (per context, 95 % bootstrap interval over contexts):", ""]
    for r in (r for r in results if r is not ref):
        cells = []
        for key, what in (("no_fix", "no-fix"), ("ceiling_cf", "ceiling C_f"), ("headroom", "above no-fix")):
            m, (lo, hi), k = paired(ref["per_context"], r["per_context"], key)
            cells.append(f"{what} {100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]")
        lines.append(f"- {r['variant']} − {ref['variant']} over {k} contexts: " + "; ".join(cells))
    if any(r["passes"] is None for r in results):
        lines += ["", "No decision: a nominal floor was not measured."]
    else:
        lines += ["", f"Decision: ship **{best}**" if best else "Decision: none passes the floors"]
    return "\n".join(lines)


def main(args: Args) -> None:
    variants = _pairs(args.variants)
    if args.paired_with is not None and args.paired_with not in variants:
        raise SystemExit(f"--paired-with {args.paired_with}: not one of the variants ({', '.join(variants)})")
    reuse = {k: Path(v) for k, v in _pairs(args.labels_from).items()}
    known = {k: float(v) for k, v in _pairs(args.nominal_known).items()}
    if args.run:
        for name, spec in variants.items():
            collect(args, name, spec, reuse.get(name), known.get(name))
    labs = {name: reuse.get(name) or args.out / name / "labels" for name in variants}
    samples = {name: label_samples(lab, args.suite, args.n) for name, lab in labs.items()}
    only = None
    if args.common:  # the instances every variant has labels for (a run in progress compares paired)
        only = set.intersection(*({_instance(x) for x in v} for v in samples.values()))
        print(f"instances labelled by every variant: {len(only)}")
        samples = {k: [x for x in v if _instance(x) in only] for k, v in samples.items()}
    results = [measure(args, name, spec, samples[name], known.get(name)) for name, spec in variants.items()]
    results, best = decide(results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"variants_{args.suite}.json").write_text(json.dumps(results, indent=1) + "\n")
    show("policy_variants", _markdown(args, results, best, only), args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
