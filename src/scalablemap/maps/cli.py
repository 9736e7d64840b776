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
import contextlib
import json
import os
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
    p.add_argument(
        "--allow-missing",
        action="store_true",
        help="score manifest frames without labels as empty (default: an error that counts them)",
    )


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
        from scalablemap.maps.mapfile import write_atomic

        write_atomic(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8"))


def main(args: argparse.Namespace) -> int:
    try:
        if args.what == "build":
            return _main_build(args)
        if args.what == "eval":
            return _main_eval(args)
        return _main_diff(args)
    except MapInputError as e:
        return usage_error(f"map {args.what}", str(e))


@contextlib.contextmanager
def _out_lock(out: Path):
    """One `map build` per output folder at a time: an exclusive lock on the folder (released by the OS even on
    SIGKILL); a second build is refused (exit 2) rather than interleaved."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: no lock
        yield
        return
    fd = os.open(out.parent, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise MapInputError(
                "--out", f"another `map build` is writing in {out.parent}; try again when it ends"
            ) from None
        yield
    finally:
        os.close(fd)


def _read_prior(args):
    """The --prior, read and checked before any work (never written: refused as --out)."""
    from scalablemap.maps.mapfile import map_frame_path, read_map

    if args.prior is None:
        return None
    outs = {args.out.resolve(), map_frame_path(args.out).resolve()}
    if args.prior.resolve() in outs:
        raise MapInputError("--prior", f"{args.prior} is also the output; write the new map to another file")
    prior = read_map(args.prior)
    from scalablemap.maps.mapfile import same_origin
    from scalablemap.maps.pipeline import dataset_origin

    known = dataset_origin(args.manifest)
    if args.origin is not None:
        known = {"lat": args.origin[0], "lon": args.origin[1]}
    if known is not None and not same_origin(prior.origin, known):
        raise MapInputError("--prior", f"{args.prior}: another origin ({prior.origin}) than the new map's {known}")
    return prior


def _main_build(args) -> int:
    from scalablemap.maps.build import BuildOptions
    from scalablemap.maps.mapfile import map_frame_path, remove_stale_temps, same_origin, write_document
    from scalablemap.maps.pipeline import build_map

    _check_out(args.out, "--out")
    prior = _read_prior(args)
    if args.engine == "ray":
        from scalablemap.maps.ray_build import build_map_ray as builder
    else:
        builder = build_map
    with _out_lock(args.out):
        for p in (args.out, map_frame_path(args.out)):
            remove_stale_temps(p)
        opt = BuildOptions(align=not args.no_align)
        doc, frames = builder(args.labels, manifest=args.manifest, origin=args.origin, options=opt)
        if prior is not None:
            from scalablemap.maps.update import merge_prior

            if not same_origin(prior.origin, doc.origin):
                raise MapInputError(
                    "--prior", f"{args.prior}: another origin ({prior.origin}) than the new map's {doc.origin}"
                )
            doc = merge_prior(doc, prior, frames)
        write_document(map_frame_path(args.out), doc, map_frame_only=True)
        write_document(args.out, doc)
    _print_build(args, doc, frames)
    return 0


def _print_build(args, doc, frames) -> None:
    from scalablemap.maps.mapfile import map_frame_path

    counts = {c: sum(f.category == c for f in doc.features) for c in CLASSES}
    print(
        f"map: {len(doc.features)} elements ({', '.join(f'{v} {k}' for k, v in counts.items())}) from "
        f"{len(frames)} frames of {len(doc.members['map']['drives'])} drive(s), "
        f"{doc.members['coverage']['area_m2'] / 1e6:.3f} km2 seen"
    )
    if doc.members["map"].get("frame_windows", {}).get("note"):
        print(f"note: {doc.members['map']['frame_windows']['note']}")
    skipped = doc.members["map"].get("skipped") or {"count": 0, "files": []}
    if skipped["count"]:
        print(f"skipped: {skipped['count']} label file(s) or index line(s) (listed in the map's map.skipped):")
        for s in skipped["files"][:10]:
            print(f"  {s['path']}: {s['why']}")
    print(f"output: {args.out} (RFC 7946, WGS 84 [lon, lat] degrees)")
    print(f"output: {map_frame_path(args.out)} (map frame: x east, y north, metres at {readable(doc.origin)})")


def _main_eval(args) -> int:
    from scalablemap.maps.evaluate import evaluate_map, format_report

    if args.json is not None:
        _check_out(args.json, "--json")
    report = evaluate_map(
        args.map,
        args.truth,
        args.manifest,
        labels=args.labels,
        truth_poses=args.truth_poses,
        allow_missing=args.allow_missing,
    )
    print(format_report(report))
    _write_json(args.json, report)
    return 0


def _main_diff(args) -> int:
    from scalablemap.maps.diff import diff_main

    _check_out(args.out, "--out")
    if args.json is not None and args.truth_changes is None:
        raise MapInputError("--json", "scores need --truth-changes (the known edits)")
    if args.json is not None:
        _check_out(args.json, "--json")
    return diff_main(args)
