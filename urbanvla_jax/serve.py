"""``python -m urbanvla_jax.serve`` (``urbanvla-serve``): a policy behind a websocket for robots
that drive remotely; ``--help`` for the options, ``serving.server`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax.serving import server


def main(argv: Sequence[str] | None = None) -> int:
    server.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
