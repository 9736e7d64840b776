"""`scalablemap render`: draw a prediction file to PNG (BEV; with a sample, the six cameras; with --ground-truth,
the manifest's vectors beside it). Every coordinate is in the nuScenes ego frame (x forward, y left, metres).

    scalablemap render --prediction labels/sample-0001.geojson --out bev.png
    scalablemap render --prediction p.geojson --sample data/manifest.jsonl:12 --ground-truth --out fig.png
    scalablemap render --prediction p.geojson --sample data/ --sample-id sample-0001 --out fig.png

`--sample` is a manifest file plus `:LINE` (1-based) or `:SAMPLE_ID`, or a manifest file / dataset folder with
`--sample-id` (default: the prediction's sample_id). Image paths are relative to the manifest's folder.

The parser also holds the whole-map picture's options (`--map`, `--truth`, `--changes`, `--crop`: map frame,
drawn by `scalablemap.maps.render_cli`). A file of the other kind is refused naming the option that reads it: a
map, town or change file (it has a `profile`) given to --prediction, an option of the other picture.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scalablemap.client._manifest import ManifestError, find_sample, resolve_image_paths
from scalablemap.client._types import MapPrediction
from scalablemap.console import usage_error
from scalablemap.formats.geojson import GEOJSON_PROFILE, WGS84_PROFILE
from scalablemap.schema import ManifestSample


class RenderUsageError(Exception):
    pass


def resolve_sample(spec: str, sample_id: str | None) -> tuple[ManifestSample, Path]:
    """(sample, manifest path) for a `--sample` spec (see the module docstring)."""
    p = Path(spec)
    key: str | None = None
    if not p.exists() and ":" in spec:
        head, _, key = spec.rpartition(":")
        p = Path(head)
    if p.is_dir():
        p = p / "manifest.jsonl"
    if not p.is_file():
        raise RenderUsageError(f"--sample: no manifest file at {p}")
    if key is not None and sample_id is not None:
        raise RenderUsageError("--sample with ':LINE_OR_ID' and --sample-id are exclusive")
    try:
        if key is not None and key.isdigit():
            return find_sample(p, line_no=int(key)), p
        sid = key if key is not None else sample_id
        if sid is None:
            raise RenderUsageError(
                "--sample needs a line (FILE:LINE), a sample id (FILE:ID or --sample-id), "
                "or a prediction with a sample_id"
            )
        return find_sample(p, sample_id=sid), p
    except KeyError as e:
        raise RenderUsageError(str(e.args[0])) from None
    except ManifestError as e:
        raise RenderUsageError(str(e)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Every option of `scalablemap render`, both pictures' (the one parser; `--map` runs
    `scalablemap.maps.render_cli`)."""
    parser.description = (
        "Draw to PNG either a prediction (--prediction: GeoJSON in the ego frame, x forward, y left, metres, or a "
        "WGS 84 label file): its BEV, with --sample the six camera images, with --ground-truth the manifest's "
        "vectors; or a whole map (--map: map frame, x east, y north, metres, north up) over --truth, with "
        "--changes highlighted."
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--prediction", type=Path, metavar="FILE.geojson", help="a prediction or label file")
    what.add_argument("--map", type=Path, metavar="MAP.geojson", help="a map from `scalablemap map build` (or a town)")
    one = parser.add_argument_group("with --prediction")
    one.add_argument(
        "--sample",
        default=None,
        metavar="MANIFEST[:LINE|:ID] | DIR",
        help="the sample's manifest line, for camera images and ground truth",
    )
    one.add_argument("--sample-id", default=None, help="sample id in --sample (default: the prediction's)")
    one.add_argument("--ground-truth", action="store_true", help="draw the manifest's vectors side by side")
    one.add_argument("--no-cameras", action="store_true", help="with --sample: BEV only")
    one.add_argument("--score-threshold", type=float, default=None, help="hide elements below this score")
    whole = parser.add_argument_group("with --map")
    whole.add_argument("--truth", type=Path, metavar="TOWN.geojson", help="the town truth drawn underneath")
    whole.add_argument(
        "--changes", type=Path, metavar="CHANGES.geojson", help="changes from `scalablemap map diff` (or a town's)"
    )
    whole.add_argument(
        "--crop",
        choices=("seen", "all"),
        default=None,
        help="seen: the area the map covers, its drives' tracks and changes (default); all: the whole --truth too",
    )
    parser.add_argument(
        "--size",
        type=int,
        default=None,
        help="picture height in pixels (--prediction: the BEV; --map: its longer side)",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.png")


ONLY_WITH = {  # option -> (its dest, the picture it belongs to)
    "--sample": ("sample", "--prediction"),
    "--sample-id": ("sample_id", "--prediction"),
    "--ground-truth": ("ground_truth", "--prediction"),
    "--no-cameras": ("no_cameras", "--prediction"),
    "--score-threshold": ("score_threshold", "--prediction"),
    "--truth": ("truth", "--map"),
    "--changes": ("changes", "--map"),
    "--crop": ("crop", "--map"),
}


def misplaced_option(args: argparse.Namespace, picture: str) -> str | None:
    """The sentence for an option given that the other picture reads (`--truth` with --prediction), or None."""
    for flag, (dest, belongs) in ONLY_WITH.items():
        if belongs != picture and getattr(args, dest, None) not in (None, False):
            return f"{flag}: this option goes with {belongs}, not {picture}"
    return None


def not_a_prediction(path: Path, doc) -> str | None:
    """Why the parsed JSON `doc` of --prediction is another kind of file (a map, a town, a change set: its
    `profile` is not a prediction's), naming the option that reads it; None for a prediction."""
    profile = doc.get("profile") if isinstance(doc, dict) else None
    if profile is None or profile in (GEOJSON_PROFILE, WGS84_PROFILE):  # ego metres, or a --crs wgs84 label file
        return None
    reader = "--changes (with --map)" if "changes" in str(profile) else "--map"
    return f"--prediction {path} is not a prediction but a {profile!r} file; draw it with {reader}"


def _check_args(args: argparse.Namespace) -> None:
    """The paths and values, before any work (RenderUsageError names the option)."""
    problem = misplaced_option(args, "--prediction")
    if problem:
        raise RenderUsageError(problem)
    if not args.prediction.is_file():
        raise RenderUsageError(f"--prediction {args.prediction}: no such file")
    if args.size is not None and not 16 <= args.size <= 8192:
        raise RenderUsageError(f"--size is the BEV height in pixels, 16 to 8192, got {args.size}")
    if args.score_threshold is not None and not 0.0 <= args.score_threshold <= 1.0:
        raise RenderUsageError(f"--score-threshold must be between 0 and 1, got {args.score_threshold}")
    if args.out.is_dir():
        raise RenderUsageError(f"--out {args.out} is a folder; give the PNG file to write")


def _read_prediction(path: Path) -> MapPrediction:
    try:
        doc = json.loads(path.read_bytes())
    except (ValueError, OSError) as e:
        raise RenderUsageError(f"--prediction {path}: not a valid prediction file: {e}") from None
    problem = not_a_prediction(path, doc)
    if problem:
        raise RenderUsageError(problem)
    try:
        return MapPrediction.from_geojson(doc)
    except ValueError as e:
        raise RenderUsageError(f"--prediction {path}: not a valid prediction file: {e}") from None


def main(args: argparse.Namespace) -> int:
    """`scalablemap render --prediction` (with --map, `scalablemap.maps.render_cli.main` runs instead)."""
    from scalablemap.render import render_figure

    try:
        _check_args(args)
        pred = _read_prediction(args.prediction)
        sample = images = calibration = gt = None
        if args.sample is not None:
            sid = args.sample_id
            if sid is None and ":" not in Path(args.sample).name:
                sid = pred.sample_id
            sample, manifest = resolve_sample(args.sample, sid)
            if pred.sample_id is not None and pred.sample_id != sample.sample_id:
                print(
                    f"scalablemap render: warning: prediction is for {pred.sample_id!r}, "
                    f"the sample is {sample.sample_id!r}",
                    file=sys.stderr,
                )
            if not args.no_cameras:
                images = resolve_image_paths(sample, manifest)
                missing = [str(p) for p in images.values() if not p.is_file()]
                if missing:
                    raise RenderUsageError(f"missing image files: {missing[:3]}")
                calibration = sample.calibration()
        if args.ground_truth:
            if sample is None:
                raise RenderUsageError("--ground-truth needs --sample")
            if not sample.vectors:
                raise RenderUsageError(f"sample {sample.sample_id!r} has no ground-truth vectors")
            gt = sample
        img = render_figure(
            pred,
            images=images,
            calibration=calibration,
            ground_truth=gt,
            size=args.size,
            score_threshold=args.score_threshold or 0.0,
        )
    except (RenderUsageError, ValueError, OSError) as e:
        return usage_error("render", str(e))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    img.save(args.out, format="PNG")
    print(f"wrote {args.out} ({img.width}x{img.height}, ego frame)", file=sys.stderr)
    return 0


__all__ = ["ONLY_WITH", "add_arguments", "main", "misplaced_option", "not_a_prediction", "resolve_sample"]
