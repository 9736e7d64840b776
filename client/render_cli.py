"""`scalablemap render`: draw a prediction file to PNG (BEV; with a sample, the six cameras; with --ground-truth,
the manifest's vectors beside it). Every coordinate is in the nuScenes ego frame (x forward, y left, metres).

    scalablemap render --prediction labels/sample-0001.geojson --out bev.png
    scalablemap render --prediction p.geojson --sample data/manifest.jsonl:12 --ground-truth --out fig.png
    scalablemap render --prediction p.geojson --sample data/ --sample-id sample-0001 --out fig.png

`--sample` is a manifest file plus `:LINE` (1-based) or `:SAMPLE_ID`, or a manifest file / dataset folder with
`--sample-id` (default: the prediction's sample_id). Image paths are relative to the manifest's folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scalablemap.client._manifest import ManifestError, find_sample, resolve_image_paths
from scalablemap.client._types import MapPrediction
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
    parser.description = (
        "Draw a prediction (GeoJSON, ego frame: x forward, y left, metres) to PNG: BEV, and with "
        "--sample the six camera images; --ground-truth adds the manifest's vectors."
    )
    parser.add_argument("--prediction", required=True, type=Path, metavar="FILE.geojson")
    parser.add_argument(
        "--sample",
        default=None,
        metavar="MANIFEST[:LINE|:ID] | DIR",
        help="the sample's manifest line, for camera images and ground truth",
    )
    parser.add_argument("--sample-id", default=None, help="sample id in --sample (default: the prediction's)")
    parser.add_argument("--ground-truth", action="store_true", help="draw the manifest's vectors side by side")
    parser.add_argument("--no-cameras", action="store_true", help="with --sample: BEV only")
    parser.add_argument("--score-threshold", type=float, default=0.0, help="hide elements below this score")
    parser.add_argument("--size", type=int, default=None, help="BEV height in pixels")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.png")


def _check_args(args: argparse.Namespace) -> None:
    """The paths and values, before any work (RenderUsageError names the option)."""
    if not args.prediction.is_file():
        raise RenderUsageError(f"--prediction {args.prediction}: no such file")
    if args.size is not None and not 16 <= args.size <= 8192:
        raise RenderUsageError(f"--size is the BEV height in pixels, 16 to 8192, got {args.size}")
    if not 0.0 <= args.score_threshold <= 1.0:
        raise RenderUsageError(f"--score-threshold must be between 0 and 1, got {args.score_threshold}")
    if args.out.is_dir():
        raise RenderUsageError(f"--out {args.out} is a folder; give the PNG file to write")


def main(args: argparse.Namespace) -> int:
    from scalablemap.render import render_figure

    try:
        _check_args(args)
        try:
            pred = MapPrediction.from_file(args.prediction)
        except ValueError as e:
            raise RenderUsageError(f"--prediction {e}") from None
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
            score_threshold=args.score_threshold,
        )
    except (RenderUsageError, ValueError, OSError) as e:
        print(f"scalablemap render: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    img.save(args.out, format="PNG")
    print(f"wrote {args.out} ({img.width}x{img.height}, ego frame)", file=sys.stderr)
    return 0


__all__ = ["add_arguments", "main", "resolve_sample"]
