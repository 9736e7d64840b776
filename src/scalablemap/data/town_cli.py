"""`scalablemap synth --town SEED`: drives through a persistent synthetic town (town.py), as a dataset.

Output folder (docs/towns.md):
    samples/<CAMERA>/<sample_id>.jpg  six JPEGs per frame (quality 90), rendered at the frame's true pose
    masks/<sample_id>.png             drivable area (synth's convention)
    manifest.jsonl                    one ManifestSample per frame, drive then time order, with `timestamp`
                                      (microseconds), `drive_id` and the recorded `ego_pose` (ego -> map frame)
    dataset.json                      synth's fields plus `town`
    truth-poses.jsonl                 the true pose of every frame
    town.geojson                      the town's truth (RFC 7946, profile scalablemap-town/1)
    town-prior.geojson, changes.geojson   with --town-edits: the unedited town and the edits
Frames and their ground truth are in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear
axle on the ground); the town and the poses are in the map frame (x east, y north, metres, at the origin).
Frame (drive d, index k) depends only on the seeds, the town size and (d, k), not on --workers.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing as mp
import shutil
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
from PIL import Image

from scalablemap.console import error_line
from scalablemap.data.manifest import RANGES, write_dataset_info
from scalablemap.data.town import DEFAULT_ORIGIN, TOWN_SIZE, TownError, parse_town_size
from scalablemap.formats.manifest import MANIFEST_NAME, sample_to_json
from scalablemap.geometry import CAMERA_ORDER

log = logging.getLogger("scalablemap.synth")
GENERATOR = "scalablemap.data.town"
TOWN_ENTRIES = ("samples", "masks", MANIFEST_NAME, MANIFEST_NAME + ".tmp", "dataset.json", "truth-poses.jsonl",
                "town.geojson", "town-prior.geojson", "changes.geojson")  # fmt: skip
MAX_DRIVES, MAX_FRAMES = 1000, 100_000


def _origin(text: str) -> tuple[float, float]:
    from scalablemap.geo import GeoError, parse_origin

    try:
        return parse_origin(text)
    except GeoError as e:
        raise argparse.ArgumentTypeError(e.message) from None


def _pose_noise(text: str) -> tuple[float, float]:
    parts = str(text).split(",")
    try:
        m, d = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected METRES,DEGREES (e.g. 0.5,0.5), got {text!r}") from None
    if not (math.isfinite(m) and math.isfinite(d) and 0 <= m <= 50 and 0 <= d <= 30):
        raise argparse.ArgumentTypeError(f"{text!r}: metres must be in [0, 50] and degrees in [0, 30]")
    return m, d


def _town_size(text: str) -> tuple[float, float]:
    try:
        return parse_town_size(text)
    except TownError as e:
        raise argparse.ArgumentTypeError(e.message) from None


def _seed(option: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not 0 <= v < 2**63:
            raise argparse.ArgumentTypeError(f"expected a seed in [0, 2**63), got {v}")
        return v

    return parse


def add_town_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "town mode", "synth --town SEED: drives through one persistent synthetic town (docs/towns.md); --out, "
        "--image-size, --range, --workers, --overwrite, --scene-style rich and --effects apply, "
        "--samples/--seed/--start/--jitter do not"
    )  # fmt: skip
    g.add_argument("--town", type=_seed("--town"), default=None, metavar="SEED", help="the town's seed")
    g.add_argument("--drives", type=int, default=3, help="drives through the town (default 3)")
    g.add_argument("--frames", type=int, default=40, help="frames per drive, one every 0.5 s (default 40)")
    g.add_argument("--origin", type=_origin, default=DEFAULT_ORIGIN, metavar="LAT,LON",
                   help=f"WGS 84 position of the map frame's origin (default {DEFAULT_ORIGIN[0]},{DEFAULT_ORIGIN[1]})")  # fmt: skip
    g.add_argument("--pose-noise", type=_pose_noise, default=None, metavar="METRES,DEGREES",
                   help="perturb the recorded ego poses (not the images): RMS offset per axis and RMS yaw")  # fmt: skip
    g.add_argument("--town-edits", type=_seed("--town-edits"), default=None, metavar="SEED2",
                   help="render an edited town and write town-prior.geojson and changes.geojson")  # fmt: skip
    g.add_argument("--town-size", type=_town_size, default=TOWN_SIZE, metavar="WxH",
                   help="town size in metres (default 800x650)")  # fmt: skip


# ---------------------------------------------------------------- frames (one process per worker, fork)

_STATE: dict = {}


def _frame_job(job) -> tuple[str, str]:
    """Render and write one frame; returns (manifest line, truth-pose line)."""
    from scalablemap.data.town_io import truth_pose_line
    from scalablemap.data.town_render import cameras, frame_drivable, frame_vectors, render_frame_styled
    from scalablemap.formats.mapworld import yaw_quaternion

    d, k = job
    st = _STATE
    town, drive, out = st["town"], st["drives"][d], st["out"]
    pose = (float(drive.xy[k, 0]), float(drive.xy[k, 1]), float(drive.yaw[k]))
    drive_id = f"{st['tag']}-d{d:02d}"  # ids name the town and its edits seed: towns never mix
    sid = f"{drive_id}-f{k:03d}"
    rng = np.random.default_rng([int(town.plan.seed), 7, d, k])
    words = [int(town.plan.seed), 8, d, k]  # the effects' streams (rich style), apart from the main stream
    images, quality, info = render_frame_styled(town, pose, st["image_size"], rng, st["style"], st["effects"], words)
    rels = {}
    for cam, arr, q in zip(CAMERA_ORDER, images, quality):
        rel = f"samples/{cam}/{sid}.jpg"
        Image.fromarray(arr).save(out / rel, quality=int(q))
        rels[cam] = rel
    mask_rel = f"masks/{sid}.png"
    Image.fromarray(frame_drivable(town, pose, st["x_range"], st["y_range"])).save(out / mask_rel)
    true_t, true_q = [pose[0], pose[1], 0.0], yaw_quaternion(pose[2])
    rec_t, rec_q = true_t, true_q
    if st["noise"] is not None:
        dxy, dyaw = st["noise"][d]
        rec_t = [pose[0] + float(dxy[k, 0]), pose[1] + float(dxy[k, 1]), 0.0]
        rec_q = yaw_quaternion(pose[2] + float(dyaw[k]))
    record = {
        "sample_id": sid,
        "images": rels,
        "cameras": cameras(st["image_size"].size),
        "ego_pose": {"translation": rec_t, "rotation": rec_q},
        "vectors": frame_vectors(town, pose, st["x_range"], st["y_range"]),
        "drivable_mask": mask_rel,
        "timestamp": drive.timestamps[k],
        "drive_id": drive_id,
        "meta": {
            "generator": GENERATOR,
            "town_seed": int(town.plan.seed),
            "drive": d,
            "frame_index": k,
            "frame": "ego",
            "image_size": list(st["image_size"].size),
        },  # fmt: skip
    }
    if st["style"] != "clean":
        record["meta"].update({"scene_style": st["style"], "effects": list(st["effects"]), **info})
    return sample_to_json(record), truth_pose_line(sid, drive_id, drive.timestamps[k], true_t, true_q)


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise TownError("--out", f"{out} is a file, not a folder")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise TownError("--out", f"{out} is not empty; pass --overwrite to replace the town dataset there")
        for name in TOWN_ENTRIES:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    for cam in CAMERA_ORDER:
        (out / "samples" / cam).mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)


def _write_documents(out: Path, prior, town, changes, origin, obj: dict) -> None:
    from scalablemap.data.town_io import town_document, write_json

    write_json(out / "town.geojson", town_document(town, origin, obj))
    if changes is not None:
        from scalablemap.data.town_edits import changes_document

        write_json(out / "town-prior.geojson", town_document(prior, origin, obj))
        write_json(out / "changes.geojson", changes_document(changes, origin, obj))


def _realise_towns(plan, edits_seed):
    """(prior, town, changes): the unedited town, the town the frames show (edited with edits_seed) and its edits."""
    from scalablemap.data.town import realise

    prior = realise(plan)
    if edits_seed is None:
        return prior, prior, None
    from scalablemap.data.town_edits import edit_town

    town, changes = edit_town(plan, edits_seed)
    return prior, town, changes


def _town_effects(scene_style: str, effects) -> tuple[str, ...]:
    """The effect families of a town's frames (rich_effects); a town keeps its dividers, so no distractors style."""
    from scalablemap.data.rich_effects import EffectsError, resolve_effects

    if scene_style == "distractors":
        raise EffectsError(
            "--scene-style distractors does not apply to town mode (a town keeps its dividers); "
            "use --scene-style rich, with --effects to pick families"
        )
    return resolve_effects(scene_style, None if effects is None else tuple(effects))


def generate_town(
    out,
    seed: int,
    drives: int = 3,
    frames: int = 40,
    origin=DEFAULT_ORIGIN,
    pose_noise=None,
    edits_seed: int | None = None,
    town_size=TOWN_SIZE,
    image_size=(1600, 900),
    range_name: str = "long",
    workers: int = 1,
    overwrite: bool = False,
    scene_style: str = "clean",
    effects=None,
) -> dict:
    """Write a town dataset (see the module docstring); returns {"frames", "seconds", "rate"}. `scene_style`
    clean or rich (with `effects`, rich_effects) renders the frames; the ground truth does not depend on it."""
    from scalablemap.data.synth_render import as_view
    from scalablemap.data.town import draw_plan
    from scalablemap.data.town_drives import plan_drives
    from scalablemap.data.town_drives import pose_noise as noise_of
    from scalablemap.data.town_io import town_member
    from scalablemap.data.town_render import prepare
    from scalablemap.geo import MapOrigin

    fx = _town_effects(scene_style, effects)
    out = Path(out)
    geo_origin = MapOrigin(float(origin[0]), float(origin[1]), "wgs84")
    _prepare_out(out, overwrite)
    plan = draw_plan(seed, town_size)
    prior, town, changes = _realise_towns(plan, edits_seed)
    runs = plan_drives(town, drives, frames, seed)
    noise = None if pose_noise is None else [noise_of(r, pose_noise[0], pose_noise[1], seed) for r in runs]
    r = RANGES[range_name]
    obj = town_member(town, geo_origin, drives, frames, pose_noise, edits_seed)
    styled = {} if scene_style == "clean" else {"scene_style": scene_style, "effects": list(fx)}
    view = as_view(image_size)
    write_dataset_info(out, r["x_range"], r["y_range"], range_name, GENERATOR, town=obj, **view.info(),
                       **styled)  # fmt: skip
    _write_documents(out, prior, town, changes, geo_origin, obj)
    tag = f"town-{seed}" + ("" if edits_seed is None else f"-e{edits_seed}")
    _STATE.update(tag=tag, town=town, drives=runs, out=out, image_size=view, noise=noise,
                  x_range=r["x_range"], y_range=r["y_range"], style=scene_style, effects=fx)  # fmt: skip
    prepare(town)
    jobs = [(d, k) for d in range(drives) for k in range(frames)]
    t0 = time.perf_counter()
    _write_frames(out, jobs, workers)
    dt = time.perf_counter() - t0
    return {"frames": len(jobs), "seconds": dt, "rate": len(jobs) / dt if dt > 0 else float("inf")}


def _write_frames(out: Path, jobs: list, workers: int) -> None:
    """Render every (drive, frame) job of `_STATE` and write the manifest and the true poses, each through a
    temporary file renamed at the end (an interrupted run leaves no manifest)."""
    from scalablemap.formats.mapworld import TRUTH_POSES_NAME

    tmp, poses = out / (MANIFEST_NAME + ".tmp"), out / (TRUTH_POSES_NAME + ".tmp")
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with tmp.open("w", encoding="utf-8") as f, poses.open("w", encoding="utf-8") as g:
        with ctx.Pool(workers) if workers > 1 else nullcontext() as pool:
            lines = pool.imap(_frame_job, jobs, chunksize=1) if pool is not None else map(_frame_job, jobs)
            for n, (line, pose_line) in enumerate(lines, 1):
                f.write(line + "\n")
                g.write(pose_line + "\n")
                if n % 20 == 0:
                    log.info("%d / %d frames", n, len(jobs))
    tmp.replace(out / MANIFEST_NAME)
    poses.replace(out / TRUTH_POSES_NAME)
    _STATE.clear()


def main_town(args) -> int:
    """`synth --town`: validate, write, report; usage errors exit 2 with a sentence naming the option."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from scalablemap._extras import MissingDependency, require

    for flag, value, lo, hi in (
        ("--drives", args.drives, 1, MAX_DRIVES),
        ("--frames", args.frames, 1, MAX_FRAMES),
        ("--workers", args.workers, 1, 256),
    ):
        if not lo <= value <= hi:
            log.error("%s", error_line("synth", f"{flag} must be in {lo}..{hi}, got {value}"))
            return 2
    for flag, used in (("--seed", args.seed != 0), ("--samples", args.samples != 100), ("--start", args.start != 0),
                       ("--jitter", args.jitter), ("--preview", args.preview)):  # fmt: skip
        if used:
            log.error(
                "%s",
                error_line("synth", f"{flag} does not apply to town mode (--town SEED seeds the town and its drives)"),
            )
            return 2
    try:
        require("pyproj", extra="geo", what="synth --town (town.geojson is in WGS 84)")
    except MissingDependency as e:
        log.error("%s", error_line("synth", str(e)))
        return 2
    from scalablemap.data.rich_effects import EffectsError, parse_effects

    try:
        stats = generate_town(
            args.out, args.town, args.drives, args.frames, args.origin, args.pose_noise, args.town_edits,
            args.town_size, args.image_size, args.range, args.workers, args.overwrite,
            getattr(args, "scene_style", "clean"), parse_effects(getattr(args, "effects", None)),
        )  # fmt: skip
    except (TownError, EffectsError) as e:
        log.error("%s", error_line("synth", str(e)))
        return 2
    log.info(
        "wrote %d frames (%d drives) of town %d to %s in %.1f s (%.2f frames/s); frames in the ego frame (x forward, "
        "y left, z up, metres), the town and poses in the map frame (x east, y north, metres)",
        stats["frames"], args.drives, args.town, args.out, stats["seconds"], stats["rate"],
    )  # fmt: skip
    return 0


__all__ = ["add_town_arguments", "generate_town", "main_town"]
