"""``python -m urbanvla_jax.export`` (``urbanvla-export``): a training run's policy as a self-describing bundle.

    python -m urbanvla_jax.export --workdir RUN --out DIR [--batch B] [--dtype float32|bfloat16] \\
        [--platforms cpu,cuda,tpu]
    python -m urbanvla_jax.export (--workdir RUN | --config configs/sft.py[:SIZE]) --dry-run [...]

The bundle (``urbanvla_jax.policy.bundle``) holds the act ``jax.export``-ed for every platform
(lowering needs no device of that platform), the params, the tokenizer, the input spec and an
example; ``urbanvla_jax.policy.load_bundle(DIR)`` or ``--policy bundle:DIR`` runs it. Only the
run's policy params are read, never its optimizer state. ``--dry-run`` lowers the act from
shapes alone (no weights read or made) and reports what the bundle would hold: with
``--config``, a model that was never trained, e.g. ``navfom7b`` on a laptop.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.policy import checkpoint, export
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import recipe

PROG = "python -m urbanvla_jax.export"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--workdir", help="training run whose newest checkpoint is exported")
    source.add_argument("--config", help="with --dry-run: a training config (path[:arg]) instead of a run")
    parser.add_argument("--out", help="bundle directory to create (must not exist, or be empty)")
    parser.add_argument("--batch", type=cli.positive_int, default=1, help="decisions per call of the exported act")
    parser.add_argument("--dtype", default="float32", choices=export.DTYPES, help="compute and params dtype")
    parser.add_argument("--platforms", default="cpu", help=f"comma-separated, of {export.PLATFORMS}")
    parser.add_argument("--dry-run", action="store_true", help="lower from shapes only; write nothing")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument; 1 for a run (or its checkpoint) that cannot be exported,
    one line naming it (``cli.run``)."""
    return cli.run(_export, argv, prog=PROG)


def _export(argv: Sequence[str] | None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    try:
        export.check_options(args.batch, args.dtype, platforms)
    except ValueError as e:
        parser.error(str(e))
    if args.config and not args.dry_run:
        parser.error("--config: only with --dry-run (a bundle is exported from a trained --workdir)")
    if not args.dry_run and not args.out:
        parser.error("--out: required to write a bundle")
    if args.out and not args.dry_run:
        try:
            export.check_bundle_path(args.out, field="--out")
        except ValueError as e:
            parser.error(str(e))
    if args.dry_run:
        if args.config:
            try:
                config = config_lib.load_config(args.config)
                record = recipe.run_record(config)
            except ValueError as e:
                parser.error(str(e))
        else:
            record, _ = checkpoint.read_record(args.workdir)
        report = export.dry_run(record, batch=args.batch, dtype=args.dtype, platforms=platforms)
        print(json.dumps(report, indent=1))
        return 0
    record, params, step = checkpoint.restore(args.workdir)
    out = export.export_bundle(args.out, record, params, batch=args.batch, dtype=args.dtype,
                               platforms=platforms, source={"workdir": str(args.workdir), "step": step})
    result = {"bundle": str(out), "step": step, "platforms": list(platforms), "batch": args.batch,
              "dtype": args.dtype}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
