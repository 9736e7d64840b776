"""`scalablemap render --map MAP [--truth town.geojson] [--changes CHANGES.geojson] --out town.png`: the whole
map, north up in the map frame (x east, y north, metres), over the truth, with the drives' tracks and changes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scalablemap.maps.frames import MapInputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Draw a whole map (map frame: x east, y north, metres; north up) to PNG: the built map over the "
        "truth, the drives' tracks, and with --changes the changes highlighted."
    )
    parser.add_argument("--map", type=Path, required=True, help="a map from `scalablemap map build` (or a town)")
    parser.add_argument("--truth", type=Path, help="the town truth (town.geojson) drawn underneath")
    parser.add_argument("--changes", type=Path, help="changes from `scalablemap map diff` (or changes.geojson)")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.png")


def main(args: argparse.Namespace) -> int:
    from scalablemap.maps.draw import draw_map
    from scalablemap.maps.mapfile import read_changes, read_map, read_town, same_origin

    try:
        if not args.out.parent.exists():
            raise MapInputError("--out", f"the folder {args.out.parent} does not exist")
        built = read_map(args.map)
        truth = read_town(args.truth) if args.truth else None
        changes = read_changes(args.changes) if args.changes else None
        for other in (truth, changes):
            if other is not None and not same_origin(other.origin, built.origin):
                raise MapInputError(other.path, f"its origin {other.origin} is not the map's {built.origin}")
    except MapInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    img = draw_map(built, truth, changes)
    img.save(args.out)
    print(f"wrote {args.out} ({img.width}x{img.height}, map frame, north up)")
    return 0
