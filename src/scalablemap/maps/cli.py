"""`scalablemap map build | eval | diff`: one map per area from many frames' labels.

    scalablemap map build --labels LABELS [LABELS ...] [--manifest FILE] [--origin LAT,LON] [--prior MAP]
        [--engine local|ray] --out MAP.geojson
    scalablemap map eval --map MAP --truth DIR/town.geojson --manifest DIR/manifest.jsonl --labels LABELS
        [--json OUT]
    scalablemap map diff --prior PRIOR.geojson --map NEW.geojson [--manifest FILE] --out CHANGES.geojson
        [--moved-threshold 1.0] [--truth-changes changes.geojson --json OUT]

Per-frame labels are in the ego frame (x forward, y left, metres) or WGS 84; the map is RFC 7946 GeoJSON in
WGS 84 [lon, lat] degrees with the map-frame copy (x east, y north, metres at the origin) beside it as
`<name>.map-frame.geojson`. Exit status: 0 on success, 2 on a usage error or bad input (one sentence naming the
file or option), 1 when a scored goal is not met is never used: scores are reported, not judged.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from scalablemap.console import readable, usage_error
from scalablemap.geometry import CLASSES
from scalablemap.maps.frames import MapInputError


def _origin(text: str) -> tuple[float, float]:
    from scalablemap.geo import GeoError, parse_origin

    try:
        return parse_origin(text)
    except GeoError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _add_build(sub) -> None:
    p = sub.add_parser("build", help="build one map from label folders (map frame + WGS 84)")
    p.add_argument("--labels", type=Path, nargs="+", required=True, help="label folders (either labeler, either frame)")
    p.add_argument(
        "--manifest", type=Path, help="the manifest: drive ids, timestamps, and poses where labels lack them"
    )
    p.add_argument("--origin", type=_origin, help="map origin LAT,LON (default: the labels' or the town's)")
    p.add_argument("--prior", type=Path, help="an existing map to add these labels to")
    p.add_argument("--engine", choices=("local", "ray"), default="local", help="local (default) or Ray Data")
    p.add_argument("--no-align", action="store_true", help="trust the recorded poses (no drive-to-drive alignment)")
    p.add_argument("--out", type=Path, required=True, help="the map to write (.geojson)")


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="score a map on the frames' windows and as a whole against a town truth")
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--truth", type=Path, required=True, help="the town truth (town.geojson)")
    p.add_argument("--manifest", type=Path, required=True, help="the frames (their ground truth and poses)")
    p.add_argument("--labels", type=Path, nargs="+", help="the per-frame labels, scored side by side")
    p.add_argument("--truth-poses", type=Path, help="true poses (default: truth-poses.jsonl beside the manifest)")
    p.add_argument("--json", type=Path, help="write the scores as JSON")


def _add_diff(sub) -> None:
    p = sub.add_parser("diff", help="element-level changes of a new map against a prior map")
    p.add_argument("--prior", type=Path, required=True)
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--manifest", type=Path, help="the new drives (the area seen; default: the map's coverage)")
    p.add_argument(
        "--labels", type=Path, nargs="+", help="the new frames' labels, the evidence (default: those the map records)"
    )
    p.add_argument("--out", type=Path, required=True, help="the changes to write (.geojson)")
    p.add_argument("--moved-threshold", type=_positive, default=1.0, help="metres beyond which a match is moved")
    p.add_argument("--truth-changes", type=Path, help="known changes (changes.geojson) to score against")
    p.add_argument("--json", type=Path, help="write the scores as JSON (with --truth-changes)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", required=True)
    _add_build(sub)
    _add_eval(sub)
    _add_diff(sub)


def _check_out(path: Path, option: str) -> None:
    if path.exists() and path.is_dir():
        raise MapInputError(option, f"{path} is a folder; give a file name such as {path / 'map.geojson'}")
    if not path.parent.exists():
        raise MapInputError(option, f"the folder {path.parent} does not exist")


def _write_json(path: Path | None, doc: dict) -> None:
    if path is not None:
        path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def main(args: argparse.Namespace) -> int:
    try:
        if args.what == "build":
            return _main_build(args)
        if args.what == "eval":
            return _main_eval(args)
        return _main_diff(args)
    except MapInputError as e:
        return usage_error(f"map {args.what}", str(e))


def _main_build(args) -> int:
    from scalablemap.maps.mapfile import map_frame_path, write_document
    from scalablemap.maps.pipeline import build_map

    _check_out(args.out, "--out")
    if args.engine == "ray":
        from scalablemap.maps.ray_build import build_map_ray as builder
    else:
        builder = build_map
    from scalablemap.maps.build import BuildOptions

    doc, frames = builder(
        args.labels, manifest=args.manifest, origin=args.origin, options=BuildOptions(align=not args.no_align)
    )
    if args.prior is not None:
        from scalablemap.maps.update import merge_prior

        doc = merge_prior(doc, args.prior, frames)
    write_document(args.out, doc)
    write_document(map_frame_path(args.out), doc, map_frame_only=True)
    counts = {c: sum(f.category == c for f in doc.features) for c in CLASSES}
    print(
        f"map: {len(doc.features)} elements ({', '.join(f'{v} {k}' for k, v in counts.items())}) from "
        f"{len(frames)} frames of {len(doc.members['map']['drives'])} drive(s), "
        f"{doc.members['coverage']['area_m2'] / 1e6:.3f} km2 seen"
    )
    print(f"output: {args.out} (RFC 7946, WGS 84 [lon, lat] degrees)")
    print(f"output: {map_frame_path(args.out)} (map frame: x east, y north, metres at {readable(doc.origin)})")
    return 0


def _main_eval(args) -> int:
    from scalablemap.maps.evaluate import evaluate_map, format_report

    report = evaluate_map(args.map, args.truth, args.manifest, labels=args.labels, truth_poses=args.truth_poses)
    print(format_report(report))
    _write_json(args.json, report)
    return 0


def _main_diff(args) -> int:
    from scalablemap.maps.diff import diff_main

    _check_out(args.out, "--out")
    if args.json is not None and args.truth_changes is None:
        raise MapInputError("--json", "scores need --truth-changes (the known edits)")
    return diff_main(args)
