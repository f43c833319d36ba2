"""Recovery as an RL problem: the ``-Recover-`` environments that start every episode at a failure's recovery
entry (``recover``), and the residual policy an RL agent trains there (``residual``; ``b2ff train-residual``)."""
