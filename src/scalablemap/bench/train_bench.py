"""`scalablemap bench train`: training throughput (samples/s) of presets, fp32 against bf16 autocast and one
process against two (torchrun, gloo on CPU / NCCL on CUDA), as ratios taken within one run.

    scalablemap bench train [--preset nano --preset paper-r50-long] [--precision fp32 --precision bf16]
        [--processes 1 --processes 2] [--steps 3] [--warmup 1] [--batch-size PRESET=B] [--data DIR] [--json F]

Every setting is a real `scalablemap train` run in a child process (torchrun for more than one process) on the
same synthetic long-range dataset (`scalablemap synth` at --image-size, or --data), with augmentation on,
`--log-every 1`; the figure is the median over the timed steps (after --warmup steps) of the samples per second
the run logs (global samples of a step / its wall time, data loading included). The CPU threads are split
evenly between the processes (OMP_NUM_THREADS = cores / processes). Settings run one after the other, in
--rounds interleaved rounds (A B C D A B C D ...) so that a change in the machine's load hits every setting;
a setting's figure is the median over its rounds.
Ratios: bf16 / fp32 at the same process count, N processes / 1 process at the same precision (the global batch
grows with the processes: per-process batch fixed).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

DEFAULT_BATCH = {"nano": 2, "paper-r50-long": 1, "paper-r50-regular": 1}


def add_parser(sub) -> None:
    t = sub.add_parser("train", help="training samples/s: presets, fp32 vs bf16, 1 vs N processes")
    t.add_argument("--preset", action="append", help="preset (repeatable); default nano and paper-r50-long")
    t.add_argument("--precision", action="append", choices=["fp32", "bf16"], help="repeatable; default both")
    t.add_argument("--processes", action="append", type=int, help="process counts (repeatable); default 1 and 2")
    t.add_argument("--steps", type=int, default=3, help="timed steps per setting")
    t.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    t.add_argument("--rounds", type=int, default=1, help="interleaved rounds over the settings")
    t.add_argument("--batch-size", action="append", default=[], metavar="PRESET=B", help="per-process batch")
    t.add_argument("--device", default="cpu", help="cpu or cuda (one GPU per process)")
    t.add_argument("--data", help="a long-range dataset folder (default: synthesise one)")
    t.add_argument("--samples", type=int, default=16, help="synthetic samples when --data is not given")
    t.add_argument("--image-size", default="800x450", help="synthetic camera image size WxH")
    t.add_argument("--workdir", help="keep the dataset and the runs here (default: a temporary folder)")
    t.add_argument("--timeout", type=float, default=1800.0, help="seconds per setting")
    t.add_argument("--json", help="write the results here")


def _machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "gpu": gpu,
        "torch": torch.__version__,
        "python": sys.version.split()[0],
    }


def _batches(items: list[str]) -> dict[str, int]:
    out = dict(DEFAULT_BATCH)
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not value.isdigit() or int(value) < 1:
            raise ValueError(f"--batch-size: expected PRESET=B with B >= 1, got {item!r}")
        out[name] = int(value)
    return out


def run_setting(preset, precision, processes, batch, data, out, steps, warmup, device, timeout) -> dict:
    """One `scalablemap train` run; returns its logged samples/s (median over the timed steps)."""
    args = ["train", "--preset", preset, "--data", str(data), "--out", str(out), "--steps", str(steps + warmup)]
    args += ["--batch-size", str(batch), "--precision", precision, "--log-every", "1", "--no-progress"]
    args += ["--ckpt-every", str(10**9), "--device", device, "--overwrite"]  # a kept --workdir's old runs go
    if processes > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"]
        cmd += ["-m", "scalablemap.cli"] + args
    else:
        cmd = [sys.executable, "-m", "scalablemap.cli"] + args
    threads = max((os.cpu_count() or 1) // processes, 1)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(
            f"{preset} {precision} x{processes}: train failed ({proc.returncode}): {proc.stderr[-2000:]}"
        )
    recs = [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]
    timed = [r["samples_per_s"] for r in recs if r["step"] > warmup]
    return {
        "preset": preset,
        "precision": precision,
        "processes": processes,
        "batch_per_process": batch,
        "global_batch": batch * processes,
        "threads_per_process": threads,
        "samples_per_s": round(statistics.median(timed), 4),
        "samples_per_s_steps": timed,
        "wall_s": round(wall, 1),
    }


def ratios(results: list[dict]) -> dict:
    by = {(r["preset"], r["precision"], r["processes"]): r["samples_per_s"] for r in results}
    out = {}
    for (p, prec, n), v in by.items():
        if prec == "bf16" and (p, "fp32", n) in by:
            out[f"{p} x{n}: bf16 / fp32"] = round(v / by[(p, "fp32", n)], 3)
        if n > 1 and (p, prec, 1) in by:
            out[f"{p} {prec}: {n} processes / 1"] = round(v / by[(p, prec, 1)], 3)
    return out


def format_table(results: list[dict]) -> str:
    lines = [
        "| preset | precision | processes | batch / process | threads / process | samples/s |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['processes']} | {r['batch_per_process']} | "
            f"{r['threads_per_process']} | {r['samples_per_s']:.3f} |"
        )
    return "\n".join(lines)


def run(args, log) -> dict:
    presets = args.preset or ["nano", "paper-r50-long"]
    precisions = args.precision or ["fp32", "bf16"]
    counts = args.processes or [1, 2]
    if args.steps < 1 or args.warmup < 0:
        raise ValueError("--steps must be >= 1 and --warmup >= 0")
    batches = _batches(args.batch_size)
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        work = Path(args.workdir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        data = Path(args.data) if args.data else work / "data"
        if not args.data and not (data / "manifest.jsonl").exists():
            log(f"synthesising {args.samples} long-range samples at {args.image_size} into {data} ...")
            cmd = [sys.executable, "-m", "scalablemap.cli", "synth", "--out", str(data), "--samples", str(args.samples)]
            cmd += ["--seed", "909", "--image-size", args.image_size]
            subprocess.run(cmd, check=True, capture_output=True, text=True)
        settings = [(p, prec, n) for p in presets for n in counts for prec in precisions]
        runs: dict[tuple, list[dict]] = {s: [] for s in settings}
        for rnd in range(max(args.rounds, 1)):
            for p, prec, n in settings:
                b = batches.get(p, 1)
                log(f"bench train round {rnd + 1}: {p} {prec} x{n} process(es), batch {b} per process ...")
                out = work / f"run-{p}-{prec}-{n}-r{rnd}"
                r = run_setting(p, prec, n, b, data, out, args.steps, args.warmup, args.device, args.timeout)
                runs[(p, prec, n)].append(r)
                log(f"  {r['samples_per_s']:.3f} samples/s")
        results = []
        for s in settings:
            rs = runs[s]
            results.append(
                {
                    **rs[0],
                    "samples_per_s": round(statistics.median(r["samples_per_s"] for r in rs), 4),
                    "samples_per_s_rounds": [r["samples_per_s"] for r in rs],
                    "samples_per_s_steps": [r["samples_per_s_steps"] for r in rs],
                    "wall_s": [r["wall_s"] for r in rs],
                }
            )
    table = format_table(results)
    rat = ratios(results)
    print(table)
    print(json.dumps(rat, indent=2))
    return {
        "machine": _machine(),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "steps": args.steps,
        "warmup": args.warmup,
        "rounds": args.rounds,
        "device": args.device,
        "results": results,
        "ratios": rat,
    }
