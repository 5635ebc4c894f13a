"""``python -m urbanvla_jax.evaluate`` (``urbanvla-evaluate``): closed-loop evaluation of a
policy in the simulator; ``--help`` for the options, ``evaluation.closed_loop`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.evaluation import closed_loop

PROG = "python -m urbanvla_jax.evaluate"


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument; 1 for a policy (checkpoint, bundle, server) that cannot
    be loaded or an output that cannot be written, one line naming it (``cli.run``)."""
    return cli.run(_evaluate, argv, prog=PROG)


def _evaluate(argv: Sequence[str] | None) -> int:
    closed_loop.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
