"""`scalablemap synth`: write a synthetic surround-view dataset (nuScenes-like layout, ego-frame ground truth).

Output folder:
    samples/<CAMERA>/<sample_id>.jpg   six JPEGs per sample (quality 90; the rich style's sensor effect draws a
                                       quality per camera), CAMERA_ORDER names
    masks/<sample_id>.png              drivable area (255 = drivable, row 0 at the front, column 0 at the left)
    manifest.jsonl                     one ManifestSample per line (calibration of the written images)
    dataset.json                       x/y range, range name, frame, generator, seed (and scene_style / effects
                                       of a rich or distractors dataset)
    preview/<sample_id>.png            (--preview) cameras with GT projected + BEV with GT
Frame: nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the ground).
Sample i of seed S depends only on (S, i), not on --workers.
An existing dataset is extended (same seed and settings, --start at or after its next index) or, with
--overwrite, replaced; nothing else is written over it (scalablemap.data.synth_target).
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
from PIL import Image

from scalablemap.console import error_line
from scalablemap.data.manifest import RANGES, write_dataset_info
from scalablemap.formats.manifest import MANIFEST_NAME, sample_to_json
from scalablemap.geometry import CAMERA_ORDER, EGO_FRAME

log = logging.getLogger("scalablemap.synth")

# sub-pixels per axis of a training-resolution render (--preset): the smallest that brings a render to the
# 1600x900-then-shrunk one (docs/synthetic.md, "Training resolution")
PRESET_SUPERSAMPLE = 2


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size must look like 1600x900, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"--image-size {w}x{h} out of range (16..4096)")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output dataset folder")
    p.add_argument("--samples", type=int, default=100, help="number of samples (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed; sample i depends only on (seed, i)")
    p.add_argument(
        "--range", choices=sorted(RANGES), default="long", help="GT range: long (x +-60 m) or regular (+-30 m)"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--preview", action="store_true", help="also write PNG previews with the GT projected")
    p.add_argument("--image-size", type=_parse_size, default=None, help="camera image size WxH (default 1600x900)")
    p.add_argument(
        "--preset",
        default=None,
        metavar="NAME",
        help="render at training resolution for a model preset (e.g. nano): its input size, only the rows its "
        "crop keeps (the rows above are copied, not rendered), supersampled (docs/synthetic.md); not with "
        "--image-size",
    )
    p.add_argument(
        "--supersample",
        type=int,
        default=None,
        metavar="N",
        help=f"N x N sub-pixels per pixel (1..8; default {PRESET_SUPERSAMPLE} with --preset, else 1)",
    )
    p.add_argument("--jitter", action="store_true", help="small per-sample calibration perturbations")
    from scalablemap.data.rich_effects import EFFECTS, STYLES

    p.add_argument(
        "--scene-style",
        choices=STYLES,
        default="clean",
        help="clean (default, the original world), rich (traffic, shadows, distractor paint, surfaces, sensor "
        "effects) or distractors (distractor paint and no dividers); docs/synthetic.md",
    )
    p.add_argument(
        "--effects",
        default=None,
        metavar="LIST",
        help=f"comma-separated effect families of --scene-style rich/distractors (default: all for rich); "
        f"from {','.join(EFFECTS)}",
    )
    p.add_argument("--start", type=int, default=0, help="first sample index (to extend a dataset)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        dest="overwrite",
        help="replace the dataset already in --out (its images, masks and manifest are removed first); without "
        "it, synth only writes a new dataset or extends the one there (same seed and settings, --start at or "
        "after its next index)",
    )
    from scalablemap.data.town_cli import add_town_arguments

    add_town_arguments(p)


def view_for_preset(name: str, supersample: int | None = None):
    """The RenderView of a model preset's input: its image size, rows from its crop_top, `supersample`
    (default PRESET_SUPERSAMPLE). ValueError names the presets when `name` is not one."""
    from scalablemap.data.synth_render import RenderView
    from scalablemap.model.config import get_preset

    cfg = get_preset(name)
    h, w = (int(v) for v in cfg.image_size)
    ss = PRESET_SUPERSAMPLE if supersample is None else int(supersample)
    return RenderView((w, h), int(getattr(cfg, "crop_top", 0)), ss)


def resolve_view(image_size, preset: str | None, supersample: int | None):
    """--image-size / --preset / --supersample -> a RenderView; ValueError with a sentence naming the option."""
    from scalablemap.data.synth_render import RenderView

    if supersample is not None and not 1 <= supersample <= 8:
        raise ValueError(f"--supersample must be in 1..8, got {supersample}")
    if preset is not None:
        if image_size is not None:
            raise ValueError("--preset sets the image size (the preset's input); leave out --image-size")
        try:
            return view_for_preset(preset, supersample)
        except ValueError as e:
            raise ValueError(f"--preset: {e}") from None
    return RenderView(image_size or (1600, 900), 0, supersample or 1)


def preview_image(images, cameras, vectors, x_range, y_range, drivable=None, tile_w: int = 480) -> Image.Image:
    """Mosaic: FRONT_LEFT/FRONT/FRONT_RIGHT over BACK_LEFT/BACK/BACK_RIGHT with GT, plus the BEV panel."""
    from scalablemap.data.draw import draw_vectors_on_bev, draw_vectors_on_camera
    from scalablemap.geometry import ego_to_image

    H0, W0 = images[0].shape[:2]
    s = tile_w / W0
    tile_h = int(round(H0 * s))
    layout = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
    bev_h = 2 * tile_h
    bev_w = max(40, int(round(bev_h * (y_range[1] - y_range[0]) / (x_range[1] - x_range[0]))))
    canvas = Image.new("RGB", (3 * tile_w + bev_w + 8, bev_h), (20, 20, 20))
    for k, name in enumerate(layout):
        i = CAMERA_ORDER.index(name)
        im = Image.fromarray(images[i]).resize((tile_w, tile_h), Image.BILINEAR)
        cam = cameras[name]
        M = ego_to_image(cam["intrinsics"], cam["sensor2ego"]["translation"], cam["sensor2ego"]["rotation"], (s, s))
        draw_vectors_on_camera(im, vectors, M, width=2)
        canvas.paste(im, ((k % 3) * tile_w, (k // 3) * tile_h))
    if drivable is not None:
        bev = Image.fromarray((np.asarray(drivable) // 4 + 30).astype(np.uint8)).convert("RGB").resize((bev_w, bev_h))
    else:
        bev = Image.new("RGB", (bev_w, bev_h), (30, 30, 30))
    draw_vectors_on_bev(bev, vectors, x_range, y_range, width=2)
    from PIL import ImageDraw

    d = ImageDraw.Draw(bev)  # the ego at the origin, pointing up (forward)
    ex = (y_range[1] - 0.0) / (y_range[1] - y_range[0]) * bev_w
    ey = (x_range[1] - 0.0) / (x_range[1] - x_range[0]) * bev_h
    d.polygon([(ex, ey - 6), (ex - 4, ey + 4), (ex + 4, ey + 4)], fill=(0, 255, 0))
    canvas.paste(bev, (3 * tile_w + 8, 0))
    return canvas


class SynthError(RuntimeError):
    """A sample could not be generated; the message names the sample and how to continue."""


def _work(job) -> str:
    """Generate, write and describe one sample; returns its manifest line (JSON)."""
    try:
        return _write_sample(job)
    except Exception as e:  # name the sample: (seed, index) reproduces it exactly
        raise SynthError(f"sample {job[2]} of seed {job[1]} failed: {type(e).__name__}: {e}") from None


def _write_sample(job) -> str:
    from scalablemap.data.synth import make_sample

    out, seed, index, view, jitter, range_name, preview, style, effects = job
    out = Path(out)
    xr, yr = RANGES[range_name]["x_range"], RANGES[range_name]["y_range"]
    s = make_sample(seed, index, view, jitter, xr, yr, style, effects)
    sid = s["sample_id"]
    images = {}
    for cam, arr, quality in zip(CAMERA_ORDER, s["images"], s["jpeg_quality"]):
        rel = f"samples/{cam}/{sid}.jpg"
        Image.fromarray(arr).save(out / rel, quality=int(quality))
        images[cam] = rel
    mask_rel = f"masks/{sid}.png"
    Image.fromarray(s["drivable"]).save(out / mask_rel, optimize=False)
    if preview:
        preview_image(s["images"], s["cameras"], s["vectors"], xr, yr, s["drivable"]).save(out / f"preview/{sid}.png")
    record = {
        "sample_id": sid,
        "images": images,
        "cameras": s["cameras"],
        "ego_pose": {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]},
        "vectors": s["vectors"],
        "drivable_mask": mask_rel,
        "meta": {**s["meta"], "frame": "ego", "image_size": list(view.size)},
    }
    return sample_to_json(record)


def _commit_manifest(out: Path, tmp: Path, start: int) -> None:
    """Move the written lines into manifest.jsonl (appended when extending a dataset with --start > 0)."""
    manifest = out / MANIFEST_NAME
    if start > 0 and manifest.exists():
        with manifest.open("a", encoding="utf-8") as f:
            f.write(tmp.read_text(encoding="utf-8"))
        tmp.unlink()
    else:
        tmp.replace(manifest)


def _prepare(out: Path, seed, start, range_name, view, jitter, overwrite, preview, style, effects) -> None:
    """Check what the run may do to `out` (TargetError), clear a replaced dataset, make the folders and write
    dataset.json (an extended dataset keeps its own: the same settings, checked)."""
    from scalablemap.data.synth_target import check_target, clear_dataset

    mode = check_target(
        out,
        seed=seed,
        start=start,
        range_name=range_name,
        image_size=view.size,
        jitter=jitter,
        overwrite=overwrite,
        scene_style=style,
        effects=effects,
        rendered_from_row=view.row0,
        supersample=view.supersample,
    )
    if mode == "replace":
        clear_dataset(out)
    for cam in CAMERA_ORDER:
        (out / "samples" / cam).mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    if preview:
        (out / "preview").mkdir(parents=True, exist_ok=True)
    if mode != "extend":
        r = RANGES[range_name]
        # a clean dataset's dataset.json stays as it was before styles existed (no style means clean)
        styled = {} if style == "clean" else {"scene_style": style, "effects": list(effects)}
        write_dataset_info(
            out,
            r["x_range"],
            r["y_range"],
            range_name,
            "scalablemap.synth",
            seed=seed,
            **view.info(),
            jitter=jitter,
            **styled,
        )


def generate(
    out,
    samples: int,
    seed: int = 0,
    range_name: str = "long",
    workers: int = 1,
    preview: bool = False,
    image_size=(1600, 900),
    jitter: bool = False,
    start: int = 0,
    overwrite: bool = False,
    scene_style: str = "clean",
    effects=None,
) -> dict:
    """Write a synthetic dataset; returns {"samples", "seconds", "rate"} (samples per second).

    An existing dataset in `out` is only extended (same seed and settings, `start` at or after its next index)
    or, with `overwrite`, replaced; anything else raises `synth_target.TargetError` before a file is written.
    `image_size`: (W, H) or a synth_render.RenderView (training resolution, `view_for_preset`).
    `scene_style` / `effects` (names, or None for the style's default): rich_effects; EffectsError when invalid."""
    from scalablemap.data.rich_effects import resolve_effects

    out = Path(out)
    from scalablemap.data.synth_render import as_view

    fx = resolve_effects(scene_style, None if effects is None else tuple(effects))
    view = as_view(image_size)
    _prepare(out, seed, start, range_name, view, jitter, overwrite, preview, scene_style, fx)
    jobs = [
        (str(out), seed, i, view, jitter, range_name, preview, scene_style, fx) for i in range(start, start + samples)
    ]
    t0 = time.perf_counter()
    tmp = out / (MANIFEST_NAME + ".tmp")
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    done = 0
    try:
        with tmp.open("w", encoding="utf-8") as f, ctx.Pool(workers) if workers > 1 else nullcontext() as pool:
            # imap keeps the order, so the written part is always a contiguous run of samples
            lines = pool.imap(_work, jobs, chunksize=1) if pool is not None else map(_work, jobs)
            for line in lines:
                f.write(line + "\n")
                done += 1
                if done % 50 == 0:
                    log.info("%d / %d samples", done, samples)
    except SynthError as e:
        # Keep the samples already written (they are complete) and say how to go on after the failing one.
        if done:
            _commit_manifest(out, tmp, start)
            kept = f"the {done} samples before it ({start}..{start + done - 1}) are in {out / MANIFEST_NAME}"
        else:
            tmp.unlink(missing_ok=True)
            kept = "no sample of this run was added to the manifest"
        rest = samples - done - 1
        hint = f"; to go on without it: --start {start + done + 1} --samples {rest}" if rest > 0 else ""
        raise SynthError(f"{e}; {kept}{hint}") from None
    _commit_manifest(out, tmp, start)
    dt = time.perf_counter() - t0
    return {"samples": samples, "seconds": dt, "rate": samples / dt if dt > 0 else float("inf")}


def _options(args):
    """(effects, None) for good scene options, else (None, the sentence saying what is wrong)."""
    from scalablemap.data.rich_effects import EffectsError, parse_effects, resolve_effects

    try:
        effects = parse_effects(args.effects)
        resolve_effects(args.scene_style, effects)
    except EffectsError as e:
        return None, str(e)
    for flag, value, least in (
        ("--samples", args.samples, 1),
        ("--start", args.start, 0),
        ("--workers", args.workers, 1),
    ):
        if value < least:
            return None, f"{flag} must be at least {least}, got {value}"
    return effects, None


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        args.image_size = resolve_view(
            args.image_size, getattr(args, "preset", None), getattr(args, "supersample", None)
        )
    except ValueError as e:
        log.error("%s", error_line("synth", str(e)))
        return 2
    if getattr(args, "town", None) is not None:
        from scalablemap.data.town_cli import main_town

        return main_town(args)
    from scalablemap.data.synth_target import TargetError

    effects, problem = _options(args)
    if problem:
        log.error("%s", error_line("synth", problem))
        return 2
    try:
        stats = generate(
            args.out,
            args.samples,
            args.seed,
            args.range,
            args.workers,
            args.preview,
            args.image_size,
            args.jitter,
            args.start,
            args.overwrite,
            args.scene_style,
            effects,
        )
    except TargetError as e:
        log.error("%s", error_line("synth", str(e)))
        return 2
    except SynthError as e:
        log.error("%s", error_line("synth", str(e)))
        return 1
    log.info(
        "wrote %d samples to %s in %.1f s (%.2f samples/s); frame: %s (%s)",
        stats["samples"],
        args.out,
        stats["seconds"],
        stats["rate"],
        EGO_FRAME["description"],
        "x forward, y left, z up, metres",
    )
    return 0


__all__ = [
    "PRESET_SUPERSAMPLE",
    "SynthError",
    "add_arguments",
    "generate",
    "main",
    "preview_image",
    "resolve_view",
    "view_for_preset",
]
