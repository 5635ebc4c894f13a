"""``python -m urbanvla_jax.train.evaluation WORKDIR [--no-progress]``: a finished run's final closed-loop
evaluation.

Reads the run's resolved ``config.json`` and runs its task's evaluation (``make_evaluation``) on
the run's newest checkpoint, writing ``<workdir>/evaluation.json``. The training loop starts it as a
child process after a multi-process run, so that the evaluation is a single-process JAX program,
run once.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    progress = "--no-progress" not in argv
    argv = [a for a in argv if a != "--no-progress"]
    if len(argv) != 1:
        print("usage: python -m urbanvla_jax.train.evaluation WORKDIR [--no-progress]", file=sys.stderr)
        return 2
    workdir = Path(argv[0]).expanduser().resolve()
    config_path = workdir / "config.json"
    if not config_path.is_file():
        print(f"workdir: no config.json in {workdir} (not a training run)", file=sys.stderr)
        return 2
    config = config_lib.from_json(config_path.read_text())
    evaluate = loop.task_module(config).make_evaluation(config, progress=progress)
    result = evaluate(workdir)
    (workdir / "evaluation.json").write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
