"""`scalablemap bench label`: the Ray engine against the HTTP labeler on the same synthetic samples, in one run.

    scalablemap bench label [--samples 200] [--image-size 1600x900] [--seed 424242] [--workdir DIR] [--json F]

Steps, one machine, one after the other so that each labeler has every core to itself:
1. `scalablemap synth` writes the samples (or `--data` reuses a dataset folder).
2. HTTP: `scalablemap serve` (the embedded nano checkpoint, default settings) in a subprocess; when it is ready,
   `scalablemap label --server URL` in a subprocess (its defaults: concurrency 8, light uploads); the server is
   stopped after.
3. Ray: a local Ray cluster started by this process (`ray.init`, every core, no dashboard); then
   `scalablemap label --engine ray --ray-address ADDR` in a subprocess (its defaults: one model actor of one CPU,
   decode tasks of one CPU each, light uploads reproduced in-process). The object store figures come from the
   cluster's logs after the run (`object_store_figures`).

Figures: each labeler's wall time and samples/s (the driver's whole run; the server's and the cluster's start are
timed apart), the steady-state samples/s between the first and the last output file, the driver's peak RSS
(`getrusage` in the driver process), the server's peak RSS (VmHWM), the object store's peak use and spilled
bytes, and the agreement of the two outputs (samples whose features are identical; the largest coordinate and
score differences otherwise). The ratio `ray / http` of samples/s is the headline; the machine is named in the
output. Output coordinates: nuScenes ego frame (x forward, y left, metres).
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

# Runs the CLI in a child process and reports its own peak RSS (the driver's) and wall time. The peak is VmHWM of
# /proc/self/status, this process's own; ru_maxrss would start at the parent's RSS (Linux carries it over the
# fork and exec), which hid the child's figure under the benchmark's. Where /proc is missing, ru_maxrss is it.
CHILD_PEAK = (
    "def _peak_mb():\n"
    "    try:\n"
    "        for line in open('/proc/self/status'):\n"
    "            if line.startswith('VmHWM:'):\n"
    "                return int(line.split()[1]) / 1024\n"
    "    except OSError:\n"
    "        pass\n"
    "    import resource\n"
    "    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024\n"
)
_WRAPPER = CHILD_PEAK + (
    "import json, sys, time\n"
    "from scalablemap.cli import main\n"
    "t0 = time.monotonic()\n"
    "rc = main(sys.argv[2:])\n"
    "json.dump({'rc': rc, 'wall_s': time.monotonic() - t0, 'peak_rss_mb': _peak_mb()}, open(sys.argv[1], 'w'))\n"
)


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            kb = int(next(line for line in f if line.startswith("MemTotal")).split()[1])
        mem = f", {kb / 1024 / 1024:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}"


def _run_driver(args: list[str], report: Path, log_path: Path) -> dict:
    with log_path.open("wb") as log:
        t0 = time.monotonic()
        rc = subprocess.run(
            [sys.executable, "-c", _WRAPPER, str(report), *args], stdout=log, stderr=subprocess.STDOUT
        ).returncode
        wall = time.monotonic() - t0
    out = json.loads(report.read_text()) if report.exists() else {}
    out["process_wall_s"] = wall
    if rc != 0:
        raise RuntimeError(f"labeler failed (exit {rc}); see {log_path}")
    return out


def _steady_rate(out_dir: Path) -> float | None:
    """Samples/s between the first and the last output file (their modification times)."""
    times = sorted(p.stat().st_mtime for p in out_dir.glob("*.geojson"))
    if len(times) < 3 or times[-1] <= times[0]:
        return None
    return (len(times) - 1) / (times[-1] - times[0])


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _agreement(a_dir: Path, b_dir: Path) -> dict:
    import numpy as np

    same, compared, max_xy, max_score, count_diff = 0, 0, 0.0, 0.0, 0
    for pa in sorted(a_dir.glob("*.geojson")):
        pb = b_dir / pa.name
        if not pb.exists():
            continue
        fa, fb = json.loads(pa.read_text())["features"], json.loads(pb.read_text())["features"]
        compared += 1
        if fa == fb:
            same += 1
            continue
        if len(fa) != len(fb):
            count_diff += 1
            continue
        for x, y in zip(fa, fb):
            max_score = max(max_score, abs(x["properties"]["score"] - y["properties"]["score"]))
            cx = np.asarray(x["geometry"]["coordinates"], dtype=float).ravel()
            cy = np.asarray(y["geometry"]["coordinates"], dtype=float).ravel()
            if cx.shape == cy.shape:
                max_xy = max(max_xy, float(np.abs(cx - cy).max()))
    return {
        "samples_compared": compared,
        "identical": same,
        "different_element_counts": count_diff,
        "max_coordinate_diff_m": max_xy,
        "max_score_diff": max_score,
    }


_UNITS = {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30, "TiB": 2**40}
# Ray Data's executor, every few seconds per operator: "... Resources: ..., 54.0MiB object store (in=...".
_STORE_RE = re.compile(r"^(\S+ \S+?)[,.]\d+\s.*?([\d.]+)(B|KiB|MiB|GiB|TiB) object store \(in=", re.MULTILINE)
_SPILL_RE = re.compile(r"Spilled (\d+) MiB")


def object_store_figures(session_dir: Path) -> dict:
    """Peak object store use by the job's datasets as Ray Data's executor accounts it (the per-operator
    "N object store (in=..., out=...)" figures of its periodic status lines in logs/ray-data/ray-data.log, summed
    over the operators of one status), and the most the raylet reports spilled ("Spilled N MiB" in
    logs/raylet.out; 0 when nothing was spilled)."""
    per_status: dict[str, float] = {}
    log_file = session_dir / "logs" / "ray-data" / "ray-data.log"
    if log_file.exists():
        for m in _STORE_RE.finditer(log_file.read_text(errors="replace")):
            per_status[m.group(1)] = per_status.get(m.group(1), 0.0) + float(m.group(2)) * _UNITS[m.group(3)]
    spilled = 0
    for out in (session_dir / "logs").glob("raylet*.out"):
        for m in _SPILL_RE.finditer(out.read_text(errors="replace")):
            spilled = max(spilled, int(m.group(1)))
    return {
        "peak_used_mb": max(per_status.values(), default=0.0) / 2**20,
        "status_lines": len(per_status),
        "spilled_mb": spilled,
        "source": str(session_dir / "logs"),
    }


def _dataset(data, work: Path, samples: int, image_size: str, seed: int, log) -> Path:
    """The manifest to label: `data`'s, or a synthetic set written into `work/data` (once)."""
    if data is None:
        data = work / "data"
        if not (data / "manifest.jsonl").exists():
            log(f"synth: {samples} samples at {image_size} into {data}")
            cmd = [sys.executable, "-m", "scalablemap.cli", "synth", "--out", str(data), "--samples", str(samples)]
            cmd += ["--seed", str(seed), "--image-size", image_size, "--workers", str(min(2, os.cpu_count() or 1))]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return Path(data) / "manifest.jsonl"


def _http_run(manifest: Path, work: Path, log) -> tuple[dict, Path]:
    """The HTTP labeler against a local `scalablemap serve` -> (its figures, its output folder)."""
    from scalablemap.service.testing import free_port, wait_ready

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server_log = (work / "serve.log").open("wb")
    t0 = time.monotonic()
    server = subprocess.Popen(
        [sys.executable, "-m", "scalablemap.cli", "serve", "--port", str(port)],
        stdout=server_log,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, SCALABLEMAP_LOG_LEVEL="WARNING"),
    )
    http_out = work / "labels-http"
    try:
        wait_ready(url, server, timeout=300.0, log_path=work / "serve.log")
        server_start = time.monotonic() - t0
        log(f"http: server ready in {server_start:.1f} s; labelling")
        load0 = os.getloadavg()
        http = _run_driver(
            ["label", "--manifest", str(manifest), "--server", url, "--out", str(http_out), "--quiet"],
            work / "http-driver.json",
            work / "label-http.log",
        )
        http["loadavg_1min_before_after"] = [load0[0], os.getloadavg()[0]]  # other work on the machine
        http["server_start_s"] = server_start
        http["server_peak_rss_mb"] = _vm_hwm_mb(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        server_log.close()
    return http, http_out


def _ray_run(manifest: Path, work: Path, ray_args: tuple[str, ...], log) -> tuple[dict, Path]:
    """`label --engine ray` on a local Ray cluster started here -> (its figures, its output folder)."""
    import ray

    t0 = time.monotonic()
    ray.init(include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    ray_out = work / "labels-ray"
    try:
        address = ray.get_runtime_context().gcs_address
        ray_start = time.monotonic() - t0
        store_capacity = ray.cluster_resources().get("object_store_memory", 0.0)
        log(f"ray: cluster up in {ray_start:.1f} s ({ray.cluster_resources().get('CPU', 0):g} CPUs); labelling")
        load0 = os.getloadavg()
        rres = _run_driver(
            ["label", "--engine", "ray", "--manifest", str(manifest), "--out", str(ray_out), "--quiet"]
            + ["--ray-address", address, *ray_args],
            work / "ray-driver.json",
            work / "label-ray.log",
        )
        try:  # the session folder of the cluster started above (no public API names it; a benchmark-only read)
            session_dir = Path(ray._private.worker._global_node.get_session_dir_path())
        except AttributeError:
            session_dir = Path("/tmp/ray/session_latest")
    finally:
        ray.shutdown()
    rres["loadavg_1min_before_after"] = [load0[0], os.getloadavg()[0]]
    rres["cluster_start_s"] = ray_start
    rres["ray_args"] = list(ray_args)
    rres["object_store"] = {"capacity_mb": store_capacity / 2**20, **object_store_figures(session_dir)}
    return rres, ray_out


def bench_label(
    samples: int = 200,
    image_size: str = "1600x900",
    seed: int = 424242,
    workdir: str | Path | None = None,
    data: str | Path | None = None,
    ray_args: tuple[str, ...] = (),
    log=print,
) -> dict:
    """Run the comparison (see the module docstring) and return its figures."""
    work = Path(workdir) if workdir else Path.cwd() / f"bench-label-{datetime.now():%Y%m%d-%H%M%S}"
    work.mkdir(parents=True, exist_ok=True)
    manifest = _dataset(data, work, samples, image_size, seed, log)
    n = sum(1 for line in manifest.read_text().splitlines() if line.strip())
    result: dict = {"machine": _machine(), "samples": n, "image_size": image_size, "manifest": str(manifest)}
    http, http_out = _http_run(manifest, work, log)
    http["samples_per_s"] = n / http["wall_s"]
    http["steady_samples_per_s"] = _steady_rate(http_out)
    result["http"] = http
    log(f"http: {http['samples_per_s']:.2f} samples/s")
    rres, ray_out = _ray_run(manifest, work, ray_args, log)
    rres["samples_per_s"] = n / rres["wall_s"]
    rres["steady_samples_per_s"] = _steady_rate(ray_out)
    result["ray"] = rres
    log(f"ray: {rres['samples_per_s']:.2f} samples/s")
    result["ratio_samples_per_s"] = rres["samples_per_s"] / http["samples_per_s"]
    if rres["steady_samples_per_s"] and http["steady_samples_per_s"]:
        result["ratio_steady_samples_per_s"] = rres["steady_samples_per_s"] / http["steady_samples_per_s"]
    result["agreement"] = _agreement(ray_out, http_out)
    return result


def add_parser(sub) -> None:
    """The `bench label` subcommand's arguments (registered by scalablemap.bench.cli)."""
    p = sub.add_parser("label", help="labelling samples/s: --engine ray against the HTTP labeler, same samples")
    p.add_argument("--samples", type=int, default=200, help="synthetic samples (default 200)")
    p.add_argument("--image-size", default="1600x900", help="their camera image size (default 1600x900)")
    p.add_argument("--seed", type=int, default=424242, help="synth seed")
    p.add_argument("--data", help="use this dataset folder instead of synthesising one")
    p.add_argument("--workdir", help="where the data, outputs and logs go (default ./bench-label-<time>)")
    p.add_argument("--ray-arg", action="append", default=[], help="extra argument for `label --engine ray`")
    p.add_argument("--json", help="write the results here")


def run(args, log) -> dict:
    out = bench_label(args.samples, args.image_size, args.seed, args.workdir, args.data, tuple(args.ray_arg), log=log)
    keys = ("machine", "samples", "ratio_samples_per_s", "ratio_steady_samples_per_s", "agreement")
    print(json.dumps({k: out.get(k) for k in keys}, indent=2))
    return out


__all__ = ["add_parser", "bench_label", "run"]
