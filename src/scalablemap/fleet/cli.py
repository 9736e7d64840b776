"""`scalablemap label --engine ray`: the arguments of the HTTP labeler (`scalablemap.client.label`) plus Ray's.

    scalablemap label --engine ray --manifest s3://bucket/fleet/manifest.jsonl --out labels/ \\
        [--checkpoint model.safetensors | --server http://gpu-a:8000 ...] [--ray-address auto] \\
        [--num-actors N] [--actor-cpus 1] [--decode-cpus 1] [--device auto] [--batch-size B] [--window 5000]

Without `--server` the model runs in Ray actors (the checkpoint loaded once per actor, one GPU each when the
cluster has GPUs); with it, the actors call those services through the client library. The output folder is the
HTTP labeler's (ego frame: x forward, y left, z up, metres), so either labeler resumes the other's. Exit status
0 only if every sample is labelled, 1 otherwise, 2 on usage errors or a missing [ray] extra.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from scalablemap._extras import require


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from scalablemap.client import label

    label.add_arguments(parser)
    parser.description = (
        "Label a dataset manifest on a Ray cluster (Ray Data: CPU decode tasks, a pool of model actors): one "
        "GeoJSON per sample (ego frame: x forward, y left, z up, metres) written atomically, an index.jsonl, a "
        "failures.jsonl; the HTTP labeler's layout, resumable by either."
    )
    for action in parser._actions:
        if action.dest == "server":  # optional here: without it the model runs in the actors
            action.required = False
            action.help = "call these services from the model actors instead of loading the model (repeatable)"
        elif action.dest == "manifest":  # a URI must stay a string (Path would fold 's3://' into 's3:/')
            action.type = str
            action.help = "manifest.jsonl: a local path or a URI pyarrow reads (s3://, gs://, hdfs://, file://)"
        elif action.dest == "concurrency":
            action.help = "with --server: requests in flight per model actor (default 8)"
    g = parser.add_argument_group("Ray")
    g.add_argument("--checkpoint", default=None, help="weights the actors load (default: the embedded nano checkpoint)")
    g.add_argument("--preset", default="nano", help="preset when no --checkpoint is given (default nano)")
    g.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="the cluster to join ('auto', host:port, ray://...; default $RAY_ADDRESS, else a local cluster)",
    )
    g.add_argument("--num-actors", type=int, default=None, help="model actors (default: one per GPU, else 1)")
    g.add_argument("--actor-cpus", type=float, default=1.0, help="CPUs reserved per model actor (default 1)")
    g.add_argument("--decode-cpus", type=float, default=1.0, help="CPUs per decode task (default 1)")
    g.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="auto: cuda (num_gpus=1 per actor, batched forward) when the cluster has GPUs, else cpu",
    )
    g.add_argument("--batch-size", type=int, default=None, help="samples per model call (default 16 GPU, 4 CPU)")
    g.add_argument("--window", type=int, default=5000, help="samples handed to Ray at a time (default 5000)")


def main(args: argparse.Namespace) -> int:
    require("ray", "torch", "safetensors", extra="ray", what="scalablemap label --engine ray")
    from scalablemap.client.label import LabelUsageError, Progress, _parse_origin, resolve_api_key
    from scalablemap.fleet.engine import RayOptions, label_manifest_ray

    try:
        api_key = resolve_api_key(args)
        origin = None if args.origin is None else _parse_origin(args.origin)
    except LabelUsageError as e:
        print(f"scalablemap label: {e}", file=sys.stderr)
        return 2
    if args.retries < 0 or (args.timeout is not None and args.timeout <= 0) or args.max_image_bytes < 1:
        print("scalablemap label: --retries must be >= 0, --timeout > 0, --max-image-bytes >= 1", file=sys.stderr)
        return 2
    progress = Progress(None, sys.stderr, enabled=not args.quiet)
    stop = threading.Event()

    def on_signal(sig, _frame):
        if stop.is_set():
            os._exit(130)
        print(f"\nscalablemap label: {signal.Signals(sig).name}: stopping (again to abort)", file=sys.stderr)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = label_manifest_ray(
            args.manifest,
            args.out,
            servers=args.server,
            checkpoint=args.checkpoint,
            preset=args.preset,
            ray_options=RayOptions(
                address=args.ray_address,
                num_actors=args.num_actors,
                actor_cpus=args.actor_cpus,
                decode_cpus=args.decode_cpus,
                device=args.device,
                batch_size=args.batch_size,
                window=args.window,
            ),
            concurrency=args.concurrency,
            api_key=api_key,
            retries=args.retries,
            timeout=args.timeout,
            score_threshold=args.score_threshold,
            max_elements=args.max_elements,
            max_image_bytes=args.max_image_bytes,
            allow_outside_paths=args.allow_outside_paths,
            light_uploads=not args.full_resolution,
            crs=args.crs,
            location=args.location,
            origin=origin,
            progress=progress,
            stop=stop,
        )
    except LabelUsageError as e:
        print(f"scalablemap label: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # the Ray job failed (a worker that cannot be restarted, a lost cluster)
        text = str(e).strip().splitlines()
        print(
            f"scalablemap label: the Ray job failed ({type(e).__name__}: {text[0] if text else ''}); what was "
            f"written is kept, a rerun labels the rest",
            file=sys.stderr,
        )
        return 1
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    from pathlib import Path

    print(summary.text(Path(args.out).resolve()), file=sys.stderr)
    return 0 if summary.success else 1


__all__ = ["add_arguments", "main"]
