"""b2ff_policy: the B2FF method. Episodes talk to the env through the Gymnasium API (obs, info, reset
options); beside that the package imports b2ff_gym for what the benchmark owns:

    suites, instances   suite names and task metadata; the held-out failure instances
    env, snapshot       B2FFLiberoEnv for its own runs (harness, leaderboard workers, demos), and the
                        Snapshotable protocol for shared-prefix branching (snapshot / restore)
    jobs                the process pool, resumable JSONL rows and job chunking of every long command
    demos, expert       the demo file layout; the scripted expert as the interventionist of expert takeovers
    cli, flags          one CLI table (``b2ff``: the benchmark's commands plus the method's) and help helpers
    physics             the physics modes (PHYSICS)

b2ff_gym never imports b2ff_policy or torch. The modules here:

    protocol    ForesightPolicy (paper Eq. (1)), Milestone, Policy; checker: the conformance checker
    policies    policies by spec (registry, entry points, module:factory), fingerprints
    reference   the CPU reference foresight policy (state-based), ``b2ff train-policy``, expert takeovers
                (``takeovers``) and their rounds with retraining (``dagger``)
    bank        familiar-future bank and candidates (Sec. 3.1, App. A.1)
    rules       recovery-time selection rules and the candidate oracle (App. F); triggers (App. B)
    recovery    RecoveryWrapper (Algorithm 1)
    rollout     the one episode loop (every Policy, hooks, chunk validation)
    harness     paired, shared-prefix evaluation; the oracle's counterfactual labels (App. D.3), stored by
                ``oracle_data`` (the selector's HDF5 dataset)
    leaderboard ``b2ff leaderboard``: config, run context, worker, resume checks, run (a package)
    board       the board's statistics from rows; board_render writes them (md, csv, json, PNG)
    qualitative, display: videos and bank filmstrips

torch is imported inside the functions that need it (the reference policy, the selector): importing the
package, its CLI or ``b2ff serve`` needs neither torch nor a simulator beyond the policy's own.
"""

from __future__ import annotations

__version__ = "0.1.0"
