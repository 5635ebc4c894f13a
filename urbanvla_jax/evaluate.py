"""``python -m urbanvla_jax.evaluate`` (``urbanvla-evaluate``): closed-loop evaluation of a
policy in the simulator; ``--help`` for the options, ``evaluation.closed_loop`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax.evaluation import closed_loop


def main(argv: Sequence[str] | None = None) -> int:
    closed_loop.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
