"""Closed-loop evaluation in the simulator: one policy over seeded episodes (``closed_loop``),
and a finished run's grid of them (``grid``)."""
