"""``python -m urbanvla_jax.dataset`` (``urbanvla-dataset``): episode datasets to and from LeRobot.

    python -m urbanvla_jax.dataset export DATASET OUT [--format lerobot] [--video-codec av1|h264|lossless]
    python -m urbanvla_jax.dataset import LEROBOT OUT [--format lerobot] [--map FIELD=FEATURE[,...]]
        [--map-file FILE.json] [--source sim|web|teleop] [--split NAME] [--decision-dt-s S]
        [--num-waypoints N] [--image-size H,W] [--image-codec png|jpeg|raw] [--hfov-deg DEG]

``export`` writes a collected dataset or a drive recording (``deploy --record``) as a
LeRobotDataset v3.0 (``data.lerobot``: one video stream per camera, the true and GNSS poses, the nav
and reference routes, the roadbook, the trajectory label as ``action``, the next-turn instruction
as the task, stops and takeovers per frame). ``import`` reads a LeRobotDataset into an episode
dataset that ``python -m urbanvla_jax.data.episodes OUT`` validates and SFT trains from: an
export of ``export`` as it is, another one through ``--map``, e.g.
``--map image.front=observation.images.cam_high,pose=observation.state[:3],route=observation.route``
(fields: ``image.<camera>``, ``pose``, ``route`` and optionally ``gnss_pose``, ``reference_route``,
``trajectory``, ``executed_trajectory``, ``time_s``, ``done``, ``completion``, ``collision``,
``deviation``, ``scene``, ``stop``, ``takeover``). OUT must be new or empty; it is filled once the
dataset is complete. Both need the ``lerobot`` extra (``pip install 'urbanvla_jax[lerobot]'``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from urbanvla_jax import cli
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import lerobot

PROG = "python -m urbanvla_jax.dataset"
FORMATS = ("lerobot",)


def _image_size(text: str) -> tuple[int, int]:
    """``H,W`` pixels, each >= 1."""
    parts = text.replace("x", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected H,W (pixels), got {text!r}")
    return cli.positive_int(parts[0].strip()), cli.positive_int(parts[1].strip())


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="an episode dataset as a LeRobotDataset v3.0")
    export.add_argument("dataset", help="episode dataset directory (a collection or a drive recording)")
    export.add_argument("out", help="LeRobot dataset directory to create (new or empty)")
    export.add_argument("--format", default="lerobot", choices=FORMATS)
    export.add_argument("--video-codec", default="av1", choices=tuple(lerobot.VIDEO_CODECS),
                        help="av1 (LeRobot's default), h264, or lossless (x264 RGB: the frames decode exactly)")
    imported = commands.add_parser("import", help="a LeRobotDataset v3.0 as an episode dataset")
    imported.add_argument("dataset", help="LeRobot dataset directory (meta/info.json, data/, videos/)")
    imported.add_argument("out", help="episode dataset directory to create (new or empty)")
    imported.add_argument("--format", default="lerobot", choices=FORMATS)
    imported.add_argument("--map", action="append", default=[], metavar="FIELD=FEATURE[,...]",
                          help="which feature holds what: image.<camera>, pose, route, ... (repeatable; "
                               "FEATURE[start:stop] selects values)")
    imported.add_argument("--map-file", help="a JSON object {field: feature} (read before --map)")
    imported.add_argument("--source", choices=E.SOURCES, help="default: the export's own, else teleop")
    imported.add_argument("--split", help="default: the export's own, else train")
    imported.add_argument("--decision-dt-s", type=cli.positive_float,
                          help="seconds between steps, a whole number of frames (default: the export's own, "
                               "else one frame); labels then come from the poses ahead")
    imported.add_argument("--num-waypoints", type=cli.positive_int,
                          help="N of the trajectory labels made from the poses ahead (default: the export's own, "
                               "else 8)")
    imported.add_argument("--image-size", type=_image_size, help="H,W every camera is resized to")
    imported.add_argument("--image-codec", choices=E.IMAGE_CODECS, help="default: the export's own, else png")
    imported.add_argument("--hfov-deg", type=cli.positive_float, default=90.0,
                          help="horizontal field of view of the cameras the dataset does not describe, degrees")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0; 2 for a bad argument; 1, one line naming it, for a dataset, mapping or
    output folder that does not do, or a missing extra (``cli.run``)."""
    return cli.run(_run, argv, prog=PROG, errors=(lerobot.MissingExtraError,))


def _run(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    lerobot.require_extra()
    if args.command == "export":
        os.environ.setdefault("SVT_LOG", "1")    # SVT-AV1 writes its info lines to stderr otherwise
        summary = lerobot.export_dataset(args.dataset, args.out, video_codec=args.video_codec)
    else:
        mapping = lerobot.read_mapping_file(args.map_file) if args.map_file else {}
        mapping.update(lerobot.parse_mapping(args.map))
        manifest = lerobot.import_dataset(
            args.dataset, args.out, mapping=mapping or None, source=args.source, split=args.split,
            decision_dt_s=args.decision_dt_s, num_waypoints=args.num_waypoints, image_size=args.image_size,
            image_codec=args.image_codec, hfov_deg=args.hfov_deg)
        summary = {"out": str(args.out), "episodes": manifest["num_episodes"], "steps": manifest["num_steps"],
                   "cameras": [c["name"] for c in manifest["cameras"]], "source": manifest["source"]}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
