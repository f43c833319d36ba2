"""The simulator's physics modes, run by the fast step (``b2ff_gym.fast_step``): ``exact`` is bitwise LIBERO's
step; ``split`` runs one forward per substep (the same physics and control law, not the same bits).

Its own module: light code (configs, the harness) validates a mode without loading the simulator."""

PHYSICS = ("exact", "split")
