"""`scalablemap label --engine ray`: Ray's options, beside the labelers' shared ones (`scalablemap.labeling`).

    scalablemap label --engine ray --manifest s3://bucket/fleet/manifest.jsonl --out labels/ \\
        [--checkpoint model.safetensors | --server http://gpu-a:8000 ...] [--ray-address auto] \\
        [--num-actors N] [--actor-cpus 1] [--decode-cpus 1] [--device auto] [--batch-size B] [--window 5000]

Without `--server` the model runs in Ray actors (the checkpoint loaded once per actor, one GPU each when the
cluster has GPUs); with it, the actors call those services through the client library. The output folder is the
HTTP labeler's (ego frame: x forward, y left, z up, metres, or --crs wgs84), so either labeler resumes the
other's. Exit status 0 only if every sample is labelled, 1 otherwise (or when the run stopped early or the Ray
job failed), 2 on usage errors or a missing [ray] extra.
"""

from __future__ import annotations

import argparse
import signal
import threading

from scalablemap._extras import require

# dest -> default of the Ray engine's own options; argparse leaves a dest out unless it is given (SUPPRESS), so
# `misplaced` knows one given with --engine http
RAY_DEFAULTS = {
    "checkpoint": None,
    "preset": "nano",
    "ray_address": None,
    "num_actors": None,
    "actor_cpus": 1.0,
    "decode_cpus": 1.0,
    "device": "auto",
    "batch_size": None,
    "window": 5000,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The Ray engine's own options, added to `scalablemap label`'s one parser after the labelers' shared ones."""
    g = parser.add_argument_group(
        "--engine ray",
        "Label on a Ray cluster (Ray Data: CPU decode tasks, a pool of model actors); the HTTP labeler's folder "
        "layout, resumable by either",
    )
    unset = {"default": argparse.SUPPRESS}
    g.add_argument("--checkpoint", **unset, help="weights the actors load (default: the embedded nano checkpoint)")
    g.add_argument("--preset", **unset, help="preset when no --checkpoint is given (default nano)")
    g.add_argument(
        "--ray-address",
        **unset,
        metavar="ADDR",
        help="the cluster to join ('auto', host:port, ray://...; default $RAY_ADDRESS, else a local cluster)",
    )
    g.add_argument("--num-actors", type=int, **unset, help="model actors (default: one per GPU, else 1)")
    g.add_argument("--actor-cpus", type=float, **unset, help="CPUs reserved per model actor (default 1)")
    g.add_argument("--decode-cpus", type=float, **unset, help="CPUs per decode task (default 1)")
    g.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        **unset,
        help="auto: cuda (num_gpus=1 per actor, batched forward) when the cluster has GPUs, else cpu",
    )
    g.add_argument("--batch-size", type=int, **unset, help="samples per model call (default 16 GPU, 4 CPU)")
    g.add_argument("--window", type=int, **unset, help="samples handed to Ray at a time (default 5000)")


def misplaced(args: argparse.Namespace) -> str | None:
    """The sentence for a Ray option given to the HTTP engine (it would be ignored), or None."""
    given = [dest for dest in RAY_DEFAULTS if hasattr(args, dest)]
    if not given:
        return None
    return f"--{given[0].replace('_', '-')} is an option of --engine ray; the engine here is {args.engine}"


def main(args: argparse.Namespace) -> int:
    require("ray", "torch", "safetensors", extra="ray", what="scalablemap label --engine ray")
    from scalablemap.fleet.engine import RayOptions, label_manifest_ray
    from scalablemap.labeling import LabelJobError, LabelUsageError, run_label_command, stop_on_signal

    for dest, default in RAY_DEFAULTS.items():  # the options not given (left out of the namespace)
        if not hasattr(args, dest):
            setattr(args, dest, default)
    ray_options = RayOptions(
        address=args.ray_address,
        num_actors=args.num_actors,
        actor_cpus=args.actor_cpus,
        decode_cpus=args.decode_cpus,
        device=args.device,
        batch_size=args.batch_size,
        window=args.window,
    )
    stop = threading.Event()

    def on_signal(sig, _frame):
        stop_on_signal(stop, sig, "stopping after the batch being written")

    def label(options, progress):
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            return label_manifest_ray(
                args.manifest,
                args.out,
                options,
                servers=args.server,
                checkpoint=args.checkpoint,
                preset=args.preset,
                ray_options=ray_options,
                progress=progress,
                stop=stop,
            )
        except LabelUsageError:
            raise
        except Exception as e:  # the Ray job failed (a worker that cannot be restarted, a lost cluster)
            text = str(e).strip().splitlines()
            raise LabelJobError(
                f"the Ray job failed ({type(e).__name__}: {text[0] if text else ''}); what was written is kept, "
                "a rerun labels the rest"
            ) from None
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    return run_label_command(args, label)


__all__ = ["RAY_DEFAULTS", "add_arguments", "main", "misplaced"]
