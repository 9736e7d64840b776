"""`scalablemap bench map`: map-build throughput (frames/s) against the number of frames, locally and on Ray,
and the local builder's peak memory for 1x and 4x the frames of the same area.

The labels are simulated (`scalablemap.maps.simulate`: a known street grid seen by drives with a per-frame
model's errors), so the benchmark needs no model and measures the builder alone. Each build runs as its own
`scalablemap map build` process; its peak resident memory comes from the kernel's accounting of that child
(`os.wait4`), its time from the wall clock. Compare ratios within one run, on one machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def add_parser(sub) -> None:
    m = sub.add_parser("map", help="map build frames/s vs frames (local, Ray) and peak memory for 1x vs 4x frames")
    m.add_argument("--streets", type=int, default=3, help="parallel streets of the simulated town (80 m apart)")
    m.add_argument("--length", type=float, default=400.0, help="street length, metres")
    m.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4], help="drives per street and direction")
    m.add_argument("--ray", action="store_true", help="also time --engine ray at the smallest and largest scale")
    m.add_argument("--workdir", help="keep the labels here (default: a temporary folder)")
    m.add_argument("--json", help="write the results here")


def street_grid(streets: int, length: float):
    from scalablemap.maps.mapfile import MapFeature

    feats = []
    x = np.linspace(0.0, length, int(length) + 1)
    for s in range(streets):
        y0 = 80.0 * s
        centre = np.stack([x, y0 + 4.0 * np.sin(x / 70.0 + s)], axis=1)
        for k, (cat, d) in enumerate([("divider", 0.0), ("divider", 3.5), ("boundary", 7.0), ("boundary", -7.0)]):
            feats.append(MapFeature(cat, centre + [0.0, d], False, {"element_id": f"s{s}-{k}"}))
        for xc in np.arange(75.0, length - 50.0, 150.0):
            yc = float(np.interp(xc, centre[:, 0], centre[:, 1]))
            ring = np.array([[xc - 2, yc - 7], [xc + 2, yc - 7], [xc + 2, yc + 7], [xc - 2, yc + 7], [xc - 2, yc - 7]])
            feats.append(MapFeature("ped_crossing", ring, True, {"element_id": f"s{s}-x{int(xc)}"}))
    return feats


def simulated_labels(folder: Path, streets: int, length: float, scale: int, seed: int = 0) -> int:
    """Write the labels of `scale` drives per street and direction; returns the number of frames."""
    from scalablemap.maps.simulate import LabelNoise, drive_along, observe, write_label_folder

    feats = street_grid(streets, length)
    rng = np.random.default_rng(seed)
    frames = []
    n = int((length - 20.0) / 10.0)
    for s in range(streets):
        route = next(f.points for f in feats if f.properties["element_id"] == f"s{s}-0")  # the street's centre
        for k in range(scale):
            for rev in (False, True):
                d = f"s{s}-k{k}-{'w' if rev else 'e'}"
                frames += drive_along(route, d, n, 10.0, 5.0 + 2.0 * k, -1.75, reverse=rev, t0=len(frames) * 10**6)
    for f in frames:
        f.elements = observe(f, feats, rng, LabelNoise())
    write_label_folder(folder, frames)
    return len(frames)


def _timed_build(labels: Path, out: Path, engine: str) -> dict:
    from scalablemap.bench.label_bench import CHILD_PEAK

    code = CHILD_PEAK + "import sys\nfrom scalablemap.cli import main\nrc = main(sys.argv[1:])\n"
    code += "print('peak_rss_mb', _peak_mb(), file=sys.stderr)\nsys.exit(rc)\n"
    cmd = [
        sys.executable,
        "-c",
        code,
        "map",
        "build",
        "--labels",
        str(labels),
        "--origin",
        "42.3365,-71.0577",
        "--engine",
        engine,
        "--out",
        str(out),
    ]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"map build failed: {p.stderr[-2000:]}")
    peak = float(p.stderr.rsplit("peak_rss_mb", 1)[1].split()[0])  # the child's own VmHWM (label_bench.CHILD_PEAK)
    return {"seconds": round(wall, 2), "peak_rss_mb": round(peak, 1)}


def run(args, log) -> dict:
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-map-"))
    results = []
    for scale in args.scales:
        labels = work / f"labels-x{scale}"
        if not labels.exists():
            n = simulated_labels(labels, args.streets, args.length, scale)
        else:
            n = len(list(labels.glob("*.geojson")))
        engines = ["local"] + (["ray"] if args.ray and scale in (min(args.scales), max(args.scales)) else [])
        for engine in engines:
            log(f"bench map: {n} frames, {engine}...")
            r = _timed_build(labels, work / f"map-x{scale}-{engine}.geojson", engine)
            results.append(
                {"scale": scale, "frames": n, "engine": engine, **r, "frames_per_s": round(n / r["seconds"], 2)}
            )
    local = [r for r in results if r["engine"] == "local"]
    base = min(local, key=lambda r: r["scale"])
    top = max(local, key=lambda r: r["scale"])
    out = {
        "results": results,
        "area": f"{args.streets} streets x {args.length:.0f} m",
        "peak_rss_ratio_largest_vs_smallest": round(top["peak_rss_mb"] / base["peak_rss_mb"], 3),
        "frames_ratio": round(top["frames"] / base["frames"], 2),
        "workdir": str(work),
        "machine": {"cpu": _cpu(), "cores": os.cpu_count()},
    }
    for r in results:
        print(
            f"{r['engine']:5s} x{r['scale']}: {r['frames']:5d} frames  {r['seconds']:7.1f} s  "
            f"{r['frames_per_s']:7.1f} frames/s  peak RSS {r['peak_rss_mb']:7.1f} MB"
        )
    print(f"peak RSS {top['frames']} vs {base['frames']} frames: x{out['peak_rss_ratio_largest_vs_smallest']}")
    return out


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""
