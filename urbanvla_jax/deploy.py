"""``python -m urbanvla_jax.deploy`` (``urbanvla-deploy``): the robot's side of remote driving;
``--help`` for the options, ``serving.robot`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.serving import robot

PROG = "python -m urbanvla_jax.deploy"


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument; 1 for a route, camera, GNSS log, token or recording
    folder that cannot be used, one line naming it (``cli.run``); 130 / 143 after SIGINT / SIGTERM."""
    return cli.run(_deploy, argv, prog=PROG)


def _deploy(argv: Sequence[str] | None) -> int:
    robot.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
