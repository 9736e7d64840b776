"""Render speed of training data: today's 1600x900 path against the training-resolution one, side by side.

    python -m scalablemap.data.synth_speed --samples 8 --seed 9 [--preset nano] [--style rich] [--out DIR]
    python -m scalablemap.data.synth_speed --compare-images 1,2,3 --samples 4 --seed 9 [--style rich]

Writes sample i of the seed with `synth`'s own `generate` (six JPEGs, mask and manifest line each) once at
1600x900 (what training sets were rendered at, shrunk by the loader) and once at the preset's training view
(`synth --preset`), the two interleaved sample by sample (one process each, started once), so load on a shared
machine falls on both alike. `--baseline-src DIR` renders the 1600x900 samples with another copy of the code
(DIR/scalablemap: today's, before this renderer's cuts). Prints seconds per sample of each and the ratio; `--json` writes them. docs/synthetic.md.

`--compare-images` measures how close a training-view render comes to what the network is fed from the
1600x900 render of the same sample (JPEG at the sample's quality, decoded and resized as the loader does),
for each supersampling factor: the mean absolute difference (0-255) over the rows the network sees.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import statistics
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from scalablemap.data.synth_cli import view_for_preset

_CHILD = """
import json, sys
sys.path[:0] = [p for p in sys.argv[1:] if p]
from scalablemap.data.synth_cli import generate
for line in sys.stdin:
    job = json.loads(line)
    size = tuple(job.pop("size"))
    if job.pop("preset") is not None:
        from scalablemap.data.synth_cli import view_for_preset
        size = view_for_preset(*size)
    print(json.dumps(generate(image_size=size, **job)["seconds"]), flush=True)
"""


class _Renderer:
    """A process that renders with `generate` on request: this installation's code, or (src) another source
    tree first on the path (a copy of an older version: "today's" path)."""

    def __init__(self, src: Path | None = None):
        import subprocess
        import sys

        self.proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(src) if src else ""],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )

    def render(self, out: Path, seed: int, start: int, style: str, size, preset=None) -> float:
        job = {"out": str(out), "samples": 1, "seed": seed, "start": start, "scene_style": style}
        self.proc.stdin.write(json.dumps({**job, "size": list(size), "preset": preset}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the renderer process stopped (exit {self.proc.poll()})")
        return float(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def measure(samples: int, seed: int, preset: str, style: str, out: Path, supersample=None, baseline_src=None) -> dict:
    """{path: [seconds per sample]} for "1600x900" and the preset's view, interleaved sample by sample, each in
    its own process; `baseline_src`: a source tree (today's code) for the 1600x900 renders."""
    view = view_for_preset(preset, supersample)
    full, fast = _Renderer(baseline_src), _Renderer()
    names = ("1600x900" + (" (baseline source)" if baseline_src else ""), f"{preset} view")
    times: dict[str, list[float]] = {n: [] for n in names}
    try:
        full.render(out / "warm-full", seed, samples, style, (1600, 900))  # imports, caches: not timed
        fast.render(out / "warm-view", seed, samples, style, (preset, view.supersample), "preset")
        for i in range(samples):
            times[names[0]].append(full.render(out / "full", seed, i, style, (1600, 900)))
            times[names[1]].append(fast.render(out / "view", seed, i, style, (preset, view.supersample), "preset"))
    finally:
        full.close()
        fast.close()
    w, h = view.size
    return {
        "samples": samples,
        "seed": seed,
        "style": style,
        "baseline_src": str(baseline_src) if baseline_src else None,
        "view": {"image_size": [w, h], "rendered_from_row": view.row0, "supersample": view.supersample},
        "seconds": times,
    }


def network_view(images, quality, calibration, cfg) -> np.ndarray:
    """What the loader feeds the network from these images (stored as JPEGs): (6, 3, h, w) on 0-255."""
    from scalablemap.data.dataset import load_image
    from scalablemap.model.preprocess import IMAGENET_MEAN, IMAGENET_STD, preprocess_sample

    arrays, sizes = [], []
    for img, q in zip(images, quality):
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=int(q))
        buf.seek(0)
        arr, src = load_image(buf, tuple(cfg.image_size))
        arrays.append(arr)
        sizes.append(src)
    x, _ = preprocess_sample(arrays, calibration, cfg, source_sizes=sizes)
    h = cfg.image_size[0] - cfg.crop_top
    std = np.asarray(IMAGENET_STD, np.float32)[:, None, None]
    mean = np.asarray(IMAGENET_MEAN, np.float32)[:, None, None]
    return x.numpy()[:, :, :h, : cfg.image_size[1]] * std + mean


def compare_images(samples: int, seed: int, preset: str, style: str, factors) -> dict:
    """{factor: mean |training view - 1600x900 shrunk|} (0-255, the network's rows), over samples 0..n-1."""
    from scalablemap.data.synth import make_sample
    from scalablemap.model.config import get_preset
    from scalablemap.schema import ManifestSample

    cfg = get_preset(preset)
    diffs: dict[int, list[float]] = {int(f): [] for f in factors}
    for i in range(samples):
        ref = make_sample(seed, i, (1600, 900), style=style)
        calib = ManifestSample.model_validate(sample_record(ref)).calibration()
        want = network_view(ref["images"], ref["jpeg_quality"], calib, cfg)
        for f in diffs:
            s = make_sample(seed, i, view_for_preset(preset, f), style=style)
            got = network_view(
                s["images"], s["jpeg_quality"], ManifestSample.model_validate(sample_record(s)).calibration(), cfg
            )
            diffs[f].append(float(np.abs(got - want).mean()))
    return {
        "samples": samples,
        "seed": seed,
        "style": style,
        "mean_abs_difference": {f: sum(d) / len(d) for f, d in diffs.items()},
    }


def sample_record(s: dict) -> dict:
    images = {cam: f"{cam}.jpg" for cam in s["cameras"]}
    return {"sample_id": s["sample_id"], "images": images, "cameras": s["cameras"], "vectors": s["vectors"]}


def summary(result: dict) -> list[str]:
    names = list(result["seconds"])
    full, fast = (result["seconds"][n] for n in names)
    lines = [
        f"{n}: {sum(s) / len(s):.3f} s/sample (median {statistics.median(s):.3f})" for n, s in zip(names, (full, fast))
    ]
    lines.append(f"ratio (1600x900 time / training-view time): {sum(full) / sum(fast):.2f}x")
    pairs = statistics.median(a / b for a, b in zip(full, fast))
    lines.append(f"median ratio of the interleaved pairs (robust to load spikes): {pairs:.2f}x")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scalablemap.data.synth_speed", description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--seed", type=int, default=9)
    p.add_argument("--preset", default="nano")
    p.add_argument("--style", default="rich", choices=("clean", "rich", "distractors"))
    p.add_argument("--supersample", type=int, default=None)
    p.add_argument(
        "--baseline-src",
        type=Path,
        default=None,
        help="render the 1600x900 path with this source tree first on the path (a copy of today's package, "
        "holding scalablemap/): the code before the training view, side by side with this one",
    )
    p.add_argument("--out", type=Path, default=None, help="folder for the two datasets (default: a temporary one)")
    p.add_argument("--json", type=Path, default=None, help="write the timings here")
    p.add_argument("--compare-images", default=None, metavar="FACTORS", help="e.g. 1,2,3: image difference instead")
    args = p.parse_args(argv)
    if args.compare_images:
        factors = [int(f) for f in args.compare_images.split(",")]
        result = compare_images(args.samples, args.seed, args.preset, args.style, factors)
        for f, d in result["mean_abs_difference"].items():
            print(f"supersample {f}: mean |difference| {d:.2f} (0-255) against 1600x900 shrunk by the loader")
        if args.json is not None:
            args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        return 0
    tmp = None if args.out is not None else Path(tempfile.mkdtemp(prefix="synth-speed-"))
    try:
        result = measure(
            args.samples, args.seed, args.preset, args.style, args.out or tmp, args.supersample, args.baseline_src
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    for line in summary(result):
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


__all__ = ["compare_images", "main", "measure", "network_view", "sample_record", "summary"]


if __name__ == "__main__":
    raise SystemExit(main())
