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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The Ray engine's own options, added to `scalablemap label`'s one parser after the labelers' shared ones."""
    g = parser.add_argument_group(
        "--engine ray",
        "Label on a Ray cluster (Ray Data: CPU decode tasks, a pool of model actors); the HTTP labeler's folder "
        "layout, resumable by either",
    )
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
    from scalablemap.fleet.engine import RayOptions, label_manifest_ray
    from scalablemap.labeling import LabelJobError, LabelUsageError, run_label_command, stop_on_signal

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


__all__ = ["add_arguments", "main"]
