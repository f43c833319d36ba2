"""``run_leaderboard``: plan the jobs a run still needs, run them (resumably), store the label samples, and
write the board."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from b2ff_gym.jobs import chunk_jobs, run_jobs
from b2ff_policy import board_render, provenance
from b2ff_policy.board import report
from b2ff_policy.draws import noise_label
from b2ff_policy.leaderboard.config import LeaderboardConfig
from b2ff_policy.leaderboard.context import RunContext, open_run
from b2ff_policy.leaderboard.resume import check_resume, finished, open_provenance, row_fingerprints
from b2ff_policy.leaderboard.worker import Job, worker
from b2ff_policy.oracle_data import SampleStore
from b2ff_policy.qualitative import write_qualitative
from b2ff_policy.runs import row_key
from b2ff_policy.trace import TRACE_FILE, write_trace
from b2ff_policy.triggers import CONTROLLED, parse_rule_label

JOB_CAP = 6  # instances per job at most (``jobs.chunk_jobs``)


def run_leaderboard(cfg: LeaderboardConfig) -> dict[str, Any]:
    """Run (resumably) and write the report; returns the JSON summary."""
    ctx = open_run(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    check_resume(ctx)
    samples = SampleStore(
        out=cfg.out,
        split=cfg.split,
        oracle_draws=tuple(ctx.oracle_draws),
        per_draw_contexts=ctx.per_draw_contexts,
        draw_noise=noise_label(cfg.eval.draw_sigma, cfg.eval.draw_from),
        init_states={i["id"]: i["init_state_id"] for s in ctx.suites for i in ctx.insts[s]},
        done=ctx.done,
    )
    jobs = plan_jobs(ctx, samples)
    total = len({(j.suite, inst["id"]) for j in jobs for inst, _, _ in j.items})
    prov = open_provenance(ctx, will_write=bool(jobs))
    notes = list(ctx.notes)
    if prov["mixed"]:
        notes.append(f"rows from sessions that differ in {', '.join(prov['mixed'])} (provenance.json)")

    def store(rows: list[dict]) -> list[dict]:
        if cfg.eval.trace:
            write_trace(cfg.out / TRACE_FILE, rows)
        return samples.store(rows)

    done = ctx.done  # run_jobs adds this session's rows to it
    t0 = time.perf_counter()
    before = len(done)
    try:
        run_jobs(
            ctx.rows_path,
            worker,
            jobs,
            total,
            workers=cfg.workers,
            desc="leaderboard instances",
            key=row_key,
            done=done,
            backend=cfg.backend,
            on_rows=store,
            progress=lambda rows: len({r["instance"] for r in rows}),
            unit="inst",
        )
    finally:  # a killed run still says how many rows this session wrote
        if prov["opened"]:
            provenance.finish(
                cfg.out, prov["doc"], rows=len(done) - before, policies=row_fingerprints(done, ctx.labels, ctx.insts)
            )
    wall = time.perf_counter() - t0
    lost = sorted({r["instance"] for r in done.values() if r.get("transport_error")})
    if lost:
        why = next(r["transport_error"] for r in done.values() if r.get("transport_error"))
        notes.append(
            f"{len(lost)} instance(s) met a transport failure and are left out of this board (not counted as "
            f"failures): {', '.join(lost[:5])}{' ...' if len(lost) > 5 else ''} ({why}); rerun the same command "
            "to finish them"
        )
        print(f"warning: {notes[-1]}")
    done = finished(done)
    summary = report(
        ctx.suites,
        ctx.labels,
        ctx.insts,
        ctx.rules,
        done,
        seed=cfg.eval.seed,
        draws=cfg.eval.draws,
        draw_noise={"sigma": cfg.eval.draw_sigma, "from": cfg.eval.draw_from},
        config=config_record(cfg),
        title=f"`{cfg.split}` split, seed {cfg.eval.seed}",
        wall_seconds=wall,
        ran_instances=total,
        notes=notes,
    )
    board_render.write(cfg.out, summary)
    if cfg.qualitative > 0:  # the board is on disk first: the videos take minutes
        shown = tuple(r for r in ctx.rules if parse_rule_label(r)[1] == CONTROLLED)  # filmstrips: controlled rows
        summary["qualitative"] = write_qualitative(
            cfg.out, cfg.policy, cfg.eval, cfg.qualitative, ctx.suites, ctx.labels, ctx.insts, shown, done, summary
        )
        board_render.write(cfg.out, summary)
    print((cfg.out / "leaderboard.md").read_text())
    return summary


def plan_jobs(ctx: RunContext, samples: SampleStore) -> list[Job]:
    """The jobs that finish the board: per instance, the (rule, draw) pairs without a row, and an oracle draw
    again where its label sample is missing or lacks draws; instances in task order, ``JOB_CAP`` a job."""
    seed, done = ctx.cfg.eval.seed, ctx.done
    jobs = []
    for s in ctx.suites:
        items = []
        for inst in sorted(ctx.insts[s], key=lambda i: (i["task_id"], i["id"])):
            todo = {(r, j) for r in ctx.rules for j in ctx.draws_of(r) if ctx.key(s, inst["id"], r, j) not in done}
            for r in ctx.offline:  # a dataset sample missing or lacking draws: rerun one draw (it gives the context)
                have = [j for j in ctx.draws_of(r) if (done.get(ctx.key(s, inst["id"], r, j)) or {}).get("labels")]
                need = samples.lacking(s, inst["id"], seed, have)
                if need and (ctx.per_draw_contexts or not any(x == r for x, _ in todo)):
                    todo.update((r, j) for j in need)
            if todo:  # (rules, draws) groups: the draws that need the same rules run in one call
                by_draw = {j: tuple(r for r in ctx.rules if (r, j) in todo) for j in sorted({j for _, j in todo})}
                groups = dict.fromkeys(by_draw.values())
                items.append([(inst, g, tuple(j for j, h in by_draw.items() if h == g)) for g in groups])
        jobs += [
            Job(s, ctx.cfg.policy, [x for inst in part for x in inst], ctx.eval, bool(ctx.offline))
            for part in chunk_jobs(items, ctx.cfg.workers, JOB_CAP)
        ]
    return jobs


def config_record(cfg: LeaderboardConfig) -> dict[str, Any]:
    """The run's settings as the summary records them (paths as strings)."""
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()}
