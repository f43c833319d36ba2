"""``b2ff leaderboard``: every selection rule on the same held-out failure instances (paper Sec. 4.2, App. E-F).

    b2ff leaderboard                                 # quick: 12 test instances over the shipped suites
    b2ff leaderboard --n 0 --suites Object Spatial   # whole test splits (150 instances per suite)
    b2ff leaderboard --rules no-fix fixed-current oracle --backend ray
    b2ff leaderboard --policy "reference,checkpoint=runs/policy/{suite}" --suites Goal Long
    b2ff leaderboard --policy my_pkg.policies:make_vla --suites Goal      # any foresight policy

The package: ``config`` (the command line and its presets, the instances a run takes), ``context`` (one
run's suites, instances, rules, selectors and finished rows, worked out once), ``worker`` (the jobs'
process side), ``resume`` (the refusals that keep one ``--out`` to one experiment, and provenance), ``run``
(planning, running, storing the label samples with ``oracle_data.SampleStore``, writing the board with
``board.report`` and ``board_render``).

``--policy`` takes a policy spec (``b2ff_policy.policies``): one spec, a policy per suite. The env is
made with the policy's ``obs_mode`` and chunk length; a policy not declared ``deterministic`` runs every
rule from reset (unbranched), and the report says so. Instances whose failure was not injected under
the policy (the episode ended first, or no valid perturbation) are listed apart and left out of the
rates and the McNemar pairs.

Rows are the registered rules (``rules.RULES``) plus the two oracles (``b2ff_policy.board``); columns
per suite All / Grip. / Obj. / Lay. and the average over suites, like the paper's per-suite
selection-rule table. Cells: success with a Wilson 95% interval; each rule is tested against
``no-fix`` with an exact McNemar test on the paired instances (every rule meets the same failure).
With ``--draws K`` every instance also runs K - 1 noise draws (``b2ff_policy.draws``) and the board adds
success over draws, a paired sign-flip test against ``no-fix`` and, with ``--oracle-draws`` (the
candidate oracle in every draw; ``collect-labels`` does it), the learnable ceiling.

Writes into ``--out`` (default ``runs/leaderboard``):

    episodes.jsonl                 one line per (instance, rule, draw): resumable, a killed run loses nothing
    trace.jsonl                    with --trace: one line per decision point of every row (b2ff trace-summary)
    provenance.json                each session that wrote rows: versions, machine, policy, instances, command
    leaderboard.md / .csv / .json  the table (json: also config, timings, shared-prefix savings)
    success_by_type.png            success by failure type per rule, oracle dashed
    oracle_<suite>_<split>.hdf5    the oracle's per-candidate labels + contexts (selector supervision)
    qualitative/                   a few episodes: bank filmstrip (chosen milestone boxed) + MP4s
"""

from b2ff_policy.leaderboard.config import (
    ENTRY_CACHE,
    LEADERBOARD_PRESETS,
    QUICK_TOTAL,
    LeaderboardConfig,
    balanced,
    default_suites,
    per_suite_n,
)
from b2ff_policy.leaderboard.context import RunContext, open_run
from b2ff_policy.leaderboard.resume import finished
from b2ff_policy.leaderboard.run import run_leaderboard
from b2ff_policy.leaderboard.worker import TASK_CACHE, transport_rows

__all__ = [
    "ENTRY_CACHE",
    "LEADERBOARD_PRESETS",
    "QUICK_TOTAL",
    "TASK_CACHE",
    "LeaderboardConfig",
    "RunContext",
    "balanced",
    "default_suites",
    "finished",
    "open_run",
    "per_suite_n",
    "run_leaderboard",
    "transport_rows",
]
