"""The leaderboard (paper Sec. 4.2): the same as ``b2ff leaderboard`` (see ``b2ff_policy/leaderboard/``).

python benchmarks/leaderboard.py                       # quick: 12 Object test instances
python benchmarks/leaderboard.py --n 0 --out runs/leaderboard_full
"""

from __future__ import annotations

import tyro

from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard

if __name__ == "__main__":
    run_leaderboard(tyro.cli(LeaderboardConfig))
