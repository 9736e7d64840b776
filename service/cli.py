"""`scalablemap serve`: run the HTTP inference service.

Every option is also an environment variable SCALABLEMAP_<NAME> (e.g. SCALABLEMAP_PORT=8080); a CLI flag
wins over the environment, which wins over the default. With no arguments: preset `nano` with the embedded
checkpoint (or, until it exists, an untrained random init, logged as a WARNING) on 127.0.0.1:8000.
"""

from __future__ import annotations

import argparse
import sys

from scalablemap.console import error_line, usage_error

# flag -> Settings field
_FLAGS = {
    "preset": ("--preset", str, "model preset when no checkpoint is given (default nano)"),
    "checkpoint": ("--checkpoint", str, "safetensors checkpoint (default: the embedded nano weights)"),
    "device": ("--device", str, "auto | cpu | cuda (default auto: the GPU when present)"),
    "host": ("--host", str, "bind address (default 127.0.0.1; 0.0.0.0 in containers)"),
    "port": ("--port", int, "TCP port (default 8000)"),
    "max_batch_size": ("--max-batch-size", int, "most requests per batch (default 4)"),
    "max_wait_ms": ("--max-wait-ms", float, "longest wait for a batch to fill (default auto: 0 on CPU, 5 on GPU)"),
    "max_queue": ("--max-queue", int, "most queued requests before 503 + Retry-After (default 32)"),
    "batch_mode": ("--batch-mode", str, "auto | batched | sequential (default auto)"),
    "backend": (
        "--backend",
        str,
        "torch | onnxruntime | openvino | auto: the forward's engine (default torch; the others run the ONNX "
        "export of the checkpoint, made at start-up and cached; auto: the fastest installed, measured)",
    ),
    "onnx": ("--onnx", str, "an ONNX export of the checkpoint for --backend onnxruntime/openvino (default: export)"),
    "export_cache_dir": ("--export-cache-dir", str, "cache of start-up exports (default $XDG_CACHE_HOME/scalablemap)"),
    "openvino_precision": (
        "--openvino-precision",
        str,
        "f32 | bf16: --backend openvino's float precision (default f32; bf16 needs AVX512_BF16 or AMX)",
    ),
    "dtype": ("--dtype", str, "float32 | bfloat16 | float16: autocast compute dtype on CUDA (default float32)"),
    "drain_timeout_s": ("--drain-timeout", float, "seconds to finish admitted requests after SIGTERM (default 30)"),
    "inference_streams": (
        "--inference-streams",
        int,
        "forwards run side by side, the cores divided among them (default auto: on a CPU with the torch engine, "
        "two elastic streams: a forward alone gets every core, two at once half each; else 1)",
    ),
    "decode_threads": ("--decode-threads", int, "image decode threads (default auto: one per core, at most 6)"),
    "http": ("--http", str, "auto | httptools | h11: HTTP/1.1 parser (default auto: httptools when installed)"),
    "log_level": ("--log-level", str, "DEBUG | INFO | WARNING (default INFO)"),
    "api_keys_file": (
        "--api-keys-file",
        str,
        "file of bearer keys, one per line ('#' comments); protects every route but /healthz and /readyz",
    ),
}
# Keys themselves are never accepted on argv (every local user can read a process list): these flags only say so.
_REFUSED_KEY_FLAGS = ("--api-key", "--api-keys")
_REFUSED_KEY_MESSAGE = (
    "{flag} is not accepted: a key on the command line is visible in the process list; "
    "set SCALABLEMAP_API_KEYS in the environment or pass --api-keys-file FILE (SCALABLEMAP_API_KEYS_FILE), "
    "one key per line"
)


class _RefuseKey(argparse.Action):
    """Records which refused flag was given and drops its value (the key is not kept anywhere)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, option_string)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    for field, (flag, typ, help_text) in _FLAGS.items():
        kw = {"choices": ["auto", "cpu", "cuda"]} if field == "device" else {}
        if field == "batch_mode":
            kw = {"choices": ["auto", "batched", "sequential"]}
        if field == "dtype":
            kw = {"choices": ["float32", "bfloat16", "float16"]}
        if field == "backend":
            kw = {"choices": ["torch", "onnxruntime", "openvino", "auto"]}
        if field == "http":
            kw = {"choices": ["auto", "httptools", "h11"]}
        parser.add_argument(
            flag, dest=field, type=typ, default=None, help=help_text + f" [env SCALABLEMAP_{field.upper()}]", **kw
        )
    for flag in _REFUSED_KEY_FLAGS:
        parser.add_argument(flag, dest="refused_key_flag", nargs="?", action=_RefuseKey, help=argparse.SUPPRESS)


def settings_from_args(args: argparse.Namespace):
    from .config import Settings

    overrides = {f: getattr(args, f) for f in _FLAGS if getattr(args, f, None) is not None}
    return Settings(**overrides)


def startup_problem(settings) -> str | None:
    """A sentence naming what makes the model load fail, found before the server binds its port by cheap checks
    (a --checkpoint that is not a file or whose safetensors header does not parse, an --onnx that is not an ONNX
    file or not an export of the checkpoint, --device cuda without CUDA), or None. The load, in the background
    after binding, states any other reason itself (the file and the reason, in one line)."""
    path = settings.checkpoint
    if path is not None and not path.is_file():
        what = "is a folder" if path.is_dir() else "does not exist"
        return f"--checkpoint {path} {what} (or SCALABLEMAP_CHECKPOINT); give a .safetensors file"
    problem = _file_problem(settings)
    if problem:
        return problem
    from .tracing import config_problem

    traces = config_problem()  # an OTEL_* value the service cannot honour
    if traces:
        return traces
    problem = _backend_problem(settings)
    if problem:
        return problem
    if settings.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            return f"--device {settings.device}: CUDA is not available on this machine; use --device cpu or auto"
    return None


def _file_problem(settings) -> str | None:
    """The checkpoint's safetensors header, and --onnx: its ONNX metadata and that it names the checkpoint
    (`scalablemap.model.export.graph_identity_problem`, the one identity rule). Reads headers and metadata only, never the weights' tensors."""
    from scalablemap.model.checkpoint import CheckpointError, file_sha256, read_header
    from scalablemap.model.inference import checkpoint_file

    path = checkpoint_file(settings.preset, settings.checkpoint)
    if path is not None:
        try:
            read_header(path)
        except CheckpointError as e:
            return f"--checkpoint {e}"
    if settings.onnx is None or settings.backend == "torch" or not settings.onnx.is_file():
        return None  # (_backend_problem words those)
    from scalablemap._extras import MissingDependency
    from scalablemap.model.export import graph_identity_problem, read_metadata

    try:
        meta = read_metadata(settings.onnx)
    except MissingDependency:
        return None  # the load reports the missing extra
    except Exception as e:  # whatever the protobuf parser raises: the file is not ONNX
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return f"--onnx {settings.onnx} is not an ONNX file (its header does not parse: {reason[:200]})"
    mismatch = graph_identity_problem(settings.onnx, file_sha256(path) if path is not None else None, meta)
    if mismatch:
        return f"{mismatch}; export this checkpoint (`scalablemap export`) or drop --onnx"
    return None


def _backend_problem(settings) -> str | None:
    """A missing extra of --backend, an --onnx that is not a file, or an --onnx without a graph backend."""
    from scalablemap.model.engines import backend_problem

    problem = backend_problem(settings.backend)
    if problem:
        return f"{problem} (or SCALABLEMAP_BACKEND)"
    if settings.onnx is not None:
        if settings.backend == "torch":
            return "--onnx needs --backend onnxruntime, openvino or auto (the torch backend runs the checkpoint)"
        if not settings.onnx.is_file():
            return f"--onnx {settings.onnx} is not a file (or SCALABLEMAP_ONNX); give an ONNX export"
    if settings.backend in ("onnxruntime", "openvino") and settings.device == "cuda":
        return f"--backend {settings.backend} runs on the CPU here; use --device cpu or --backend torch"
    return None


def main(args: argparse.Namespace) -> int:
    from scalablemap._extras import EXTRAS, require

    # fail before binding the port when the [serve] extra is incomplete (not later, in the model load)
    require(*EXTRAS["serve"], extra="serve", what="scalablemap serve")
    refused = getattr(args, "refused_key_flag", None)
    if refused:
        return usage_error("serve", _REFUSED_KEY_MESSAGE.format(flag=refused))
    from pydantic import ValidationError

    from .logs import setup_logging

    try:
        settings = settings_from_args(args)
    except ValidationError as e:
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"])
            loc = _FLAGS[loc][0] if loc in _FLAGS else loc  # the option's name, e.g. --port
            msg = err["msg"].removeprefix("Value error, ")
            print(error_line("serve", f"invalid setting {loc}: {msg}" if loc else msg), file=sys.stderr)
        return 2
    problem = startup_problem(settings)
    if problem:
        return usage_error("serve", problem)
    setup_logging(settings.log_level, settings.log_json)
    from .server import serve

    return serve(settings)


__all__ = ["add_arguments", "main", "settings_from_args", "startup_problem"]
