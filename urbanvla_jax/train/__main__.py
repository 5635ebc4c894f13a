"""``python -m urbanvla_jax.train``: train (or resume) a run, or describe it with ``--dry-run``.

    python -m urbanvla_jax.train --config configs/sft.py[:tiny|small|navfom7b] \
        [--workdir DIR] [--config.key=value ...] [--dry-run [--devices N]]

The workdir defaults to ``runs/<config.name>``. A workdir holding checkpoints resumes; one whose
checkpoints were all moved aside as damaged trains again from step 0 only with ``--restart-after-damage``.
``config.task`` picks the job (``loop.TASK_MODULES``): ``sft`` (``urbanvla_jax.train.sft``),
``rft`` (``urbanvla_jax.train.rft``) or ``perception`` (``urbanvla_jax.train.perception``).
Every config value is checked (``config.validate``) before anything is written.

Exit status: 0 when the run finished its steps; 2 for a bad argument or config value; 1 for a run
that failed (e.g. ``max_consecutive_skipped`` non-finite steps in a row); 128 + the signal's number
(130 for SIGINT, 143 for SIGTERM) when a signal stopped it after its checkpoint was saved, so that
a script can tell a finished run from an interrupted one.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from pathlib import Path

import jax

from urbanvla_jax import cli
from urbanvla_jax.parallel.distributed import maybe_initialize
from urbanvla_jax.runs.checkpointer import RESTART_FLAG
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop

COMPILATION_CACHE = "~/.cache/urbanvla_jax/jax_compilation"
PROG = "python -m urbanvla_jax.train"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Train UrbanVLA (SFT / RFT) from an ml_collections config.",
        epilog="Override any config field with --config.<dotted.key>=<value>.",
    )
    parser.add_argument("--config", required=True, help="path/to/config.py[:arg]; a bare name resolves in configs/")
    parser.add_argument("--workdir", default=None, help="run directory (default runs/<config.name>)")
    parser.add_argument("--dry-run", action="store_true", help="abstract build only: sizes and per-device memory")
    parser.add_argument("--devices", type=cli.positive_int, default=None,
                        help="device count assumed by --dry-run (default: available)")
    parser.add_argument("--accelerator", default=None, help="with --dry-run: estimate the step on --devices chips of "
                        "this kind (v4, v5e, v5p, v6e, a100, h100, h200)")
    parser.add_argument("--mfu", type=cli.positive_fraction, default=0.4,
                        help="with --accelerator: model FLOP utilisation assumed, in (0, 1]")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bars (training, dataset collection, evaluation)")
    parser.add_argument(RESTART_FLAG, action="store_true",
                        help="train from step 0 a workdir whose checkpoints were all moved to checkpoints_damaged/ "
                        "(refused without it, on every invocation; they stay there)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """The exit status of the module's docstring; a workdir, dataset or pretrained weights that
    cannot be used, or a run that failed, is one line naming it (``cli.run``)."""
    return cli.run(_train, argv, prog=PROG, errors=(loop.SkippedStepsError,))


def _train(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _parser()
    try:
        overrides, rest = config_lib.split_override_args(argv)
    except ValueError as e:
        parser.error(str(e))
    args = parser.parse_args(rest)
    try:
        config = config_lib.load_config(args.config)
        config_lib.apply_overrides(config, overrides)
        config_lib.validate(config)
    except ValueError as e:
        parser.error(str(e))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    maybe_initialize()
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        # Compiling the step dominates short runs; later runs of the same shapes reuse it.
        jax.config.update("jax_compilation_cache_dir", str(Path(COMPILATION_CACHE).expanduser()))

    try:
        module = loop.task_module(config)
        task = module.make_task(config, progress=not args.no_progress)
        if not args.dry_run:
            loop.check_batch(config, task, jax.device_count(), jax.process_count())
    except ValueError as e:
        parser.error(str(e))
    if args.dry_run:
        try:
            report = loop.describe(task, config, args.devices or jax.device_count())
            print(loop.format_description(report, accelerator=args.accelerator, mfu=args.mfu))
        except ValueError as e:
            parser.error(str(e))
        return 0
    workdir = Path(args.workdir or Path("runs") / config.name)
    result = loop.train(
        config, workdir, task,
        evaluate=module.make_evaluation(config, progress=not args.no_progress),
        progress=not args.no_progress, restart_after_damage=args.restart_after_damage,
    )
    print(json.dumps({"workdir": str(workdir), **result}, indent=2))
    if result["stopped_by"] is not None:
        return 128 + signal.Signals[result["stopped_by"]].value
    return 0


if __name__ == "__main__":
    sys.exit(main())
