"""``python -m urbanvla_jax.deploy`` (``urbanvla-deploy``): the robot's side of remote driving;
``--help`` for the options, ``serving.robot`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax.serving import robot


def main(argv: Sequence[str] | None = None) -> int:
    robot.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
