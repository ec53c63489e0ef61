"""``uavmon fence check FILE [FILE ...]``: validate geofence files and print what they hold.

In: GeoJSON FeatureCollections or QGroundControl ``.plan`` files. Out: one summary line
per fence on stdout (kind, name, shape, area, altitudes and their frame); exit 0 when
every file validates. A file that does not validate raises ``FenceError`` (the CLI prints
its one line — file, feature, problem — and exits 2).
"""

from __future__ import annotations

import argparse

from alerts.fences import describe, load_fences


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="GeoJSON FeatureCollection or QGroundControl .plan file")


def run(args: argparse.Namespace) -> int:
    for path in args.files:
        fences = load_fences(path)
        print(f"{path}: {describe(fences)}")
    return 0
