"""``python -m urbanvla_jax.serve`` (``urbanvla-serve``): a policy behind a websocket for robots
that drive remotely; ``--help`` for the options, ``serving.server`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.serving import server

PROG = "python -m urbanvla_jax.serve"


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0 once the server stops; 2 for a bad argument; 1 for a policy (checkpoint,
    bundle) that cannot be loaded or an address that cannot be bound, one line naming it
    (``cli.run``)."""
    return cli.run(_serve, argv, prog=PROG)


def _serve(argv: Sequence[str] | None) -> int:
    server.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
