"""``python -m efold_lib marker`` (a printable ArUco marker) and ``aruco-angle`` (markers in a photo).

The CLI of :mod:`efold_lib.sensors.markers`; :mod:`efold_lib.cli` registers it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from efold_lib.cli import CliError, emit_json, finite_float, int_at_least
from efold_lib.common import STDOUT
from efold_lib.sensors.markers import SHARED_PHOTOS_DIR, photo_markers, write_marker

__all__ = ["SHARED_PHOTOS_DIR", "add_cli_commands", "photo_markers", "write_marker"]


# ---------------------------------------------------------------------------- subcommands
def _cmd_marker(args: argparse.Namespace) -> int:
    from efold_lib.sensors.base import SensorError

    try:
        info = write_marker(args.out, args.id, args.size_mm, args.dictionary, args.dpi, args.margin_mm)
    except (ValueError, SensorError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {str(args.out)!r}: {exc.strerror or exc}") from None
    extra = f", {info['pixels']} px at {info['dpi']:g} dpi" if "dpi" in info else ""
    print(
        f"wrote {info['path']}: {info['dictionary']} id {info['id']}, black square {info['size_mm']:g} mm, "
        f"white margin {info['margin_mm']:g} mm{extra}. Print at 100 % scale (no 'fit to page')."
    )
    return 0


def _cmd_aruco_angle(args: argparse.Namespace) -> int:
    from efold_lib.sensors.base import SensorError

    try:
        result = photo_markers(args.image, args.dictionary)
    except (ValueError, SensorError) as exc:
        raise CliError(str(exc)) from None
    text = json.dumps(result, indent=2)
    if args.json is not None and args.json != STDOUT:  # "-": the JSON printed below is the output
        emit_json(result, args.json)
    if args.annotate is not None:
        import cv2
        import numpy as np

        from efold_lib.sensors.aruco import MarkerDetection, draw_detections

        img = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
        dets = [
            MarkerDetection(m["id"], np.array(m["corners"]), math.radians(m["angle_deg"])) for m in result["markers"]
        ]
        if not cv2.imwrite(str(args.annotate), draw_detections(img, dets)):
            raise CliError(f"cannot write {str(args.annotate)!r} (unknown image extension or unwritable folder)")
    print(text)
    if not result["markers"]:
        print(f"no {args.dictionary} markers found in {args.image}", file=sys.stderr)
    return 0


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``marker`` and ``aruco-angle`` to ``python -m efold_lib``."""
    p = sub.add_parser("marker", help="write a printable ArUco marker (PNG or true-size PDF) for the operator's block")
    p.add_argument("--id", type=int_at_least(0), default=0, help="marker id (default 0)")
    p.add_argument("--size-mm", type=finite_float, default=40.0, help="side of the black square in mm (default 40)")
    p.add_argument("--out", type=Path, required=True, help="output file, .png or .pdf")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--dpi", type=finite_float, default=300.0, help="PNG resolution (default 300)")
    p.add_argument("--margin-mm", type=finite_float, default=None, help="white margin (default size/8, >= 3 mm)")
    p.set_defaults(func=_cmd_marker)

    p = sub.add_parser("aruco-angle", help="detect ArUco markers in a photo and print their in-plane angles as JSON")
    p.add_argument("image", type=Path, help="image file (PNG, JPEG, ...)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the JSON to OUT ('-': stdout only)")
    p.add_argument("--annotate", type=Path, default=None, metavar="PNG", help="write the photo with markers drawn")
    p.set_defaults(func=_cmd_aruco_angle)
