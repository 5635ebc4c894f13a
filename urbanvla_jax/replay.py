"""``python -m urbanvla_jax.replay`` (``urbanvla-replay``): a recorded drive as a video, or played
back through a policy; ``--help`` for the options, ``serving.replay`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.serving import replay

PROG = "python -m urbanvla_jax.replay"


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument (a folder that is no recording included); 1 for a
    recording, policy or output that cannot be used, one line naming it (``cli.run``)."""
    return cli.run(_replay, argv, prog=PROG)


def _replay(argv: Sequence[str] | None) -> int:
    replay.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
