"""`scalablemap bench model|serve`: benchmarks. Numbers are medians after warm-up; compare ratios within a run."""

from __future__ import annotations

import argparse
import json
import sys

from scalablemap.console import usage_error


def _add_model_parser(sub) -> None:
    m = sub.add_parser("model", help="model forward latency per stage")
    m.add_argument("--preset", action="append", help="preset (repeatable); default: every preset")
    m.add_argument("--batch-size", type=int, action="append", help="batch size (repeatable); default 1")
    m.add_argument("--device", default="cpu")
    m.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], default="float32")
    m.add_argument("--compile", action="store_true", help="torch.compile the stages")
    m.add_argument("--repeats", type=int, default=10)
    m.add_argument("--warmup", type=int, default=2)
    m.add_argument("--checkpoint", help="load weights (and preset) from a checkpoint")
    m.add_argument(
        "--backend",
        help="compare backends in one interleaved run, e.g. torch,onnxruntime,openvino,torch-compile, "
        "onnxruntime-int8,openvino-int8 (with --int8-onnx), openvino-bf16 "
        "(scalablemap.bench.backend_bench; torch eager is always included as the reference)",
    )
    m.add_argument("--rounds", type=int, default=6, help="interleaved rounds of --repeats forwards (with --backend)")
    m.add_argument("--threads", type=int, help="intra-op threads of every backend (default: torch's, the cores)")
    m.add_argument("--no-memory", action="store_true", help="skip the child process per backend for peak memory")
    m.add_argument(
        "--http-rounds",
        type=int,
        default=0,
        help="also bench serve's overhead_ratio with the fastest backend, in this many rounds (default 0: skip)",
    )
    m.add_argument(
        "--streams",
        type=int,
        default=1,
        help="with --backend: also the samples/s of this many forwards side by side, threads divided (default 1)",
    )
    m.add_argument("--workdir", help="where the ONNX file and the server logs go (with --backend)")
    m.add_argument(
        "--int8-onnx",
        help="with --backend onnxruntime-int8 / openvino-int8: the int8 export of --checkpoint "
        "(scalablemap export --quantize int8)",
    )
    m.add_argument("--json", help="write the results here")


def _add_serve_parser(sub) -> None:
    s = sub.add_parser("serve", help="HTTP latency/throughput against a real server")
    s.add_argument("--preset")
    s.add_argument("--checkpoint")
    s.add_argument("--concurrency", type=int, nargs="+", default=[1, 8])
    s.add_argument("--max-batch-size", type=int, default=8, help="the batched setting")
    s.add_argument("--max-wait-ms", type=float, default=10.0)
    s.add_argument("--requests-per-worker", type=int, default=6)
    s.add_argument(
        "--open-loop",
        type=float,
        nargs="*",
        default=[],
        metavar="RATE",
        help="also run open-loop Poisson arrivals at these rates (requests/s), batched setting",
    )
    s.add_argument("--open-loop-duration", type=float, default=20.0)
    s.add_argument(
        "--model-repeats", type=int, default=8, help="bare forwards (and concurrency-1 requests) per interleaved round"
    )
    s.add_argument("--rounds", type=int, default=6, help="interleaved rounds for overhead_ratio")
    s.add_argument("--workdir", help="where to keep the sample and server logs")
    s.add_argument("--device", default="cpu", help="device for the server and the model-forward baseline")
    s.add_argument("--server-arg", action="append", default=[], help="extra argument passed to `scalablemap serve`")
    s.add_argument(
        "--uploads",
        choices=["full", "light"],
        default="full",
        help="what every request sends: six 1600x900 JPEGs (full, default) or light uploads at the model's input "
        "size (JPEG 95)",
    )
    s.add_argument(
        "--backend",
        choices=["torch", "onnxruntime", "openvino"],
        default="torch",
        help="the servers' --backend and the bare forward's, so forward_share compares like with like",
    )
    s.add_argument(
        "--light",
        action="store_true",
        help="light uploads (client-side downscale) against full-resolution ones: bytes, decode time, agreement, "
        "overhead_ratio of each (scalablemap.bench.serve_bench.bench_light)",
    )
    s.add_argument("--light-samples", type=int, default=20, help="held-out synthetic samples for --light")
    s.add_argument("--light-seed", type=int, default=515151, help="their synth seed (never used in training)")
    s.add_argument("--light-format", choices=["jpeg", "png"], default="jpeg", help="re-encoding of light uploads")
    s.add_argument("--light-quality", type=int, default=95, help="JPEG quality of light uploads (default 95)")
    s.add_argument("--json", help="write the results here")
    s.add_argument("--plot", help="also write a latency-vs-throughput PNG here")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True)
    _add_model_parser(sub)
    _add_serve_parser(sub)

    from scalablemap.bench.label_bench import add_parser as add_label_parser

    add_label_parser(sub)  # `bench label`: --engine ray against the HTTP labeler

    from scalablemap.bench.soak import add_parser as add_soak_parser

    add_soak_parser(sub)  # `bench soak`: mixed hostile traffic, RSS growth and open descriptors

    from scalablemap.bench.train_bench import add_parser as add_train_parser

    add_train_parser(sub)  # `bench train`: training samples/s, fp32 vs bf16, 1 vs 2 processes

    from scalablemap.bench.map_bench import add_parser as add_map_parser

    add_map_parser(sub)  # `bench map`: map-build frames/s and peak memory (simulated labels)

    pl = sub.add_parser("plot", help="latency-vs-throughput PNG from `bench serve --json` files")
    pl.add_argument("json_files", nargs="+")
    pl.add_argument("--out", required=True)
    pl.add_argument("--title")


def _usage_problem(args) -> str | None:
    """The first bad path or value of a `bench` command line, naming the option (checked before any work)."""
    from pathlib import Path

    checkpoint = getattr(args, "checkpoint", None)
    if checkpoint is not None and not Path(checkpoint).is_file():
        return f"--checkpoint {checkpoint}: no such checkpoint file"
    if args.what == "train" and args.data is not None and not (Path(args.data) / "manifest.jsonl").is_file():
        return f"--data {args.data}: no manifest.jsonl there (a dataset folder is expected)"
    missing = [f for f in getattr(args, "json_files", None) or [] if not Path(f).is_file()]
    if missing:
        return f"{missing[0]}: no such file (bench plot reads the files of `bench serve --json`)"
    if args.what == "model":
        if args.repeats < 1 or args.warmup < 0:
            return f"--repeats must be at least 1 and --warmup at least 0, got {args.repeats} and {args.warmup}"
        if any(b < 1 for b in args.batch_size or []):
            return f"--batch-size must be at least 1, got {args.batch_size}"
        return _backend_problem(args)
    return None


def _backend_problem(args) -> str | None:
    """What is wrong with `bench model --backend ...` (names, counts, a second preset), or None."""
    if args.backend is None:
        return None
    from scalablemap.bench.backend_bench import parse_backends

    try:
        parse_backends(args.backend)
    except ValueError as e:
        return str(e)
    if args.rounds < 1 or (args.threads is not None and args.threads < 1) or args.http_rounds < 0:
        return (
            f"--rounds and --threads must be at least 1 and --http-rounds at least 0, got {args.rounds}, "
            f"{args.threads} and {args.http_rounds}"
        )
    if len(args.preset or []) > 1 or any(b != 1 for b in args.batch_size or []):
        return "--backend compares one preset at batch 1: give at most one --preset and no --batch-size"
    return None


def _run_backends(args, log) -> dict:
    from scalablemap.bench.backend_bench import bench_backends, format_backends

    out = bench_backends(
        (args.preset or ["nano"])[0],
        args.backend.split(","),
        checkpoint=args.checkpoint,
        rounds=args.rounds,
        repeats=args.repeats,
        warmup=args.warmup,
        threads=args.threads,
        workdir=args.workdir,
        memory=not args.no_memory,
        http_rounds=args.http_rounds,
        streams=args.streams,
        int8_onnx=args.int8_onnx,
        log=log,
    )
    print(format_backends(out))
    return out


def _run_model(args, log) -> dict:
    if args.backend is not None:
        return _run_backends(args, log)
    from scalablemap.bench.model_bench import bench_model, format_table
    from scalablemap.model.config import PRESETS

    results = []
    for p in args.preset or list(PRESETS):
        for b in args.batch_size or [1]:
            log(f"bench model {p} batch {b} on {args.device} ({args.dtype})...")
            results.append(
                bench_model(p, b, args.device, args.repeats, args.warmup, args.dtype, args.compile, args.checkpoint)
            )
    print(format_table(results))
    print(
        "stages: backbone (+FPN), position-aware encoder, instance branch + SGFF fusion, decoder + heads, "
        "post-processing; medians in ms"
    )
    return {"results": results}


def _run_light(args, log) -> dict:
    from scalablemap.bench.serve_bench import bench_light

    out = bench_light(
        args.preset,
        args.checkpoint,
        samples=args.light_samples,
        seed=args.light_seed,
        image_format=args.light_format,
        quality=args.light_quality,
        model_repeats=args.model_repeats,
        rounds=args.rounds,
        workdir=args.workdir,
        device=args.device,
        extra_server_args=tuple(args.server_arg),
        log=log,
    )
    print(json.dumps({k: out[k] for k in ("preset", "overhead_ratio", "ratios", "agreement")}, indent=2))
    print(json.dumps({k: {m: out[k][m] for m in ("mAP", "overhead_ratio")} for k in ("full", "light")}, indent=2))
    return out


def _serve_timer(args, workdir, log):
    """The bare forward of `bench serve --backend` (None: torch eager, bench_serve's own ForwardTimer), and the
    server arguments that run the same backend; the engines' ONNX file goes into `workdir`."""
    if args.backend == "torch":
        return None, ()
    import torch

    from scalablemap.bench.backend_bench import build_timer, export_for_engines

    preset = args.preset or "nano"
    log(f"exporting {preset} to ONNX for the {args.backend} forward baseline...")
    onnx = export_for_engines(preset, args.checkpoint, workdir)
    timer = build_timer(args.backend, preset, args.checkpoint, onnx, torch.get_num_threads())
    return timer, ("--backend", args.backend)


def _run_serve(args, log) -> dict:
    import tempfile
    from pathlib import Path

    from scalablemap.bench.serve_bench import bench_serve

    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="smbench-"))  # one folder: ONNX file, sample, logs
    workdir.mkdir(parents=True, exist_ok=True)
    timer, backend_args = _serve_timer(args, workdir, log)
    out = bench_serve(
        args.preset,
        args.checkpoint,
        tuple(args.concurrency),
        args.max_batch_size,
        args.max_wait_ms,
        args.requests_per_worker,
        open_loop_rates=tuple(args.open_loop),
        open_loop_duration=args.open_loop_duration,
        model_repeats=args.model_repeats,
        rounds=args.rounds,
        workdir=str(workdir),
        device=args.device,
        extra_server_args=backend_args + tuple(args.server_arg),
        timer=timer,
        light=args.uploads == "light",
        log=log,
    )
    out["backend"] = args.backend
    print(json.dumps({k: out[k] for k in ("preset", "overhead_ratio", "batching_gain", "forward_share")}, indent=2))
    return out


def _runner(args):
    """The function that runs `bench <what>`: (args, log) -> the JSON-able result."""
    if args.what == "model":
        return _run_model
    if args.what == "soak":
        from scalablemap.bench.soak import run

        return run
    if args.what == "train":
        from scalablemap.bench.train_bench import run

        return run
    if args.what == "label":
        from scalablemap.bench.label_bench import run

        return run
    if args.what == "map":
        from scalablemap.bench.map_bench import run

        return run
    return _run_light if getattr(args, "light", False) else _run_serve


def main(args) -> int:
    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    problem = _usage_problem(args)
    if problem:
        return usage_error(f"bench {args.what}", problem)
    if args.what == "plot":
        from scalablemap.bench.plot import plot_serve

        print(plot_serve(args.json_files, args.out, args.title))
        return 0
    out = _runner(args)(args, log)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if getattr(args, "plot", None):
        from scalablemap.bench.plot import plot_serve

        plot_serve([out], args.plot)
    return 0
