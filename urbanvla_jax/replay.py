"""``python -m urbanvla_jax.replay`` (``urbanvla-replay``): a recorded drive as a video, or played
back through a policy; ``--help`` for the options, ``serving.replay`` for the code."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from urbanvla_jax.serving import replay


def main(argv: Sequence[str] | None = None) -> int:
    replay.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
