"""`scalablemap render --map MAP [--truth town.geojson] [--changes CHANGES.geojson] [--crop seen|all] --out
town.png`: the whole map, north up in the map frame (x east, y north, metres), over the truth, with the drives'
tracks and changes. The options are declared with the rest of render's (`scalablemap.client.render_cli`, one
parser); `scalablemap.cli` runs this module's `main` when `--map` is given."""

from __future__ import annotations

import argparse
from pathlib import Path

from scalablemap.console import usage_error
from scalablemap.maps.frames import MapInputError

PREDICTION_ONLY = {  # dest -> flag: options of the other picture (`render --prediction`)
    "sample": "--sample",
    "sample_id": "--sample-id",
    "ground_truth": "--ground-truth",
    "no_cameras": "--no-cameras",
    "score_threshold": "--score-threshold",
}


def _read(option: str, path: Path, reader):
    """`reader(path)`, its refusal naming the option that read the file (`--truth town-map.geojson: ...`); a file
    without a profile (a prediction or label file, ego frame) is pointed to --prediction."""
    try:
        return reader(path)
    except MapInputError as e:
        ego = "profile None" in e.message or "-ego/" in e.message or "-wgs84/" in e.message
        hint = "; a prediction or label file is drawn with --prediction" if ego else ""
        raise MapInputError(f"{option} {path}", e.message + hint) from None


def _check_args(args: argparse.Namespace) -> None:
    for dest, flag in PREDICTION_ONLY.items():
        if getattr(args, dest, None) not in (None, False):
            raise MapInputError(flag, "this option goes with --prediction, not --map")
    if args.size is not None and not 64 <= args.size <= 8192:
        raise MapInputError("--size", f"the picture's longer side in pixels, 64 to 8192, got {args.size}")
    if not args.out.parent.exists():
        raise MapInputError("--out", f"the folder {args.out.parent} does not exist")
    if args.out.is_dir():
        raise MapInputError("--out", f"{args.out} is a folder; give the PNG file to write")


def main(args: argparse.Namespace) -> int:
    from scalablemap.maps.draw import draw_map
    from scalablemap.maps.mapfile import read_changes, read_map, read_town, same_origin

    try:
        _check_args(args)
        built = _read("--map", args.map, read_map)
        truth = _read("--truth", args.truth, read_town) if args.truth else None
        changes = _read("--changes", args.changes, read_changes) if args.changes else None
        for flag, other in (("--truth", truth), ("--changes", changes)):
            if other is not None and not same_origin(other.origin, built.origin):
                raise MapInputError(f"{flag} {other.path}", "its map origin is not the one of --map")
    except MapInputError as e:
        return usage_error("render", str(e))
    img = draw_map(built, truth, changes, crop=args.crop or "seen", size=args.size)
    img.save(args.out)
    print(f"wrote {args.out} ({img.width}x{img.height}, map frame, north up)")
    return 0
