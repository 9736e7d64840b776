"""Inference engines: one `forward(imgs, ego2img) -> dict of tensors` per backend, behind the Predictor.

The invariant: every engine returns the network's output dict for the same prepared inputs (`pred_logits`
(B, N, C), `pred_points` (B, N, P, 2) normalised (u, v) of the BEV range in the nuScenes ego frame,
`drivable_logits` (B, 2, H, W) or None), so preprocessing, batching, decode and post-processing stay one code path
in `scalablemap.model.inference.Predictor`; only the forward differs.

    torch        the PyTorch module in eager mode (autocast for bfloat16/float16); the default
    onnxruntime  an ONNX export (`scalablemap.model.export`) on ONNX Runtime's CPU provider  ([onnx] extra)
    openvino     the same ONNX file compiled by OpenVINO for the CPU                       ([openvino] extra)
    auto         each installed backend timed on the warm-up sample at start-up; the fastest serves

The ONNX file of a loaded model is exported once and cached (`cached_onnx`) under a key of the checkpoint's
sha256 (or, for an untrained init, a digest of its weights), the config, the opset and the batch mode. An engine
whose graph has a fixed batch of 1 runs a larger batch sample by sample, so any batch size the service forms works.
"""

from __future__ import annotations

import hashlib
import logging
import os
import queue
import time
from pathlib import Path

import numpy as np
import torch

from scalablemap._extras import require
from scalablemap.model.export import (
    DEFAULT_OPSET,
    INPUT_NAMES,
    as_output_dict,
    export_onnx,
    graph_precision,
    read_metadata,
)
from scalablemap.model.precision import as_float32

log = logging.getLogger("scalablemap.model.engines")

BACKENDS = ("torch", "onnxruntime", "openvino", "auto")
OPENVINO_PRECISIONS = ("f32", "bf16")  # INFERENCE_PRECISION_HINT values the openvino engine accepts
EXTRA_OF = {"onnxruntime": ("onnx", ("onnxruntime", "onnx")), "openvino": ("openvino", ("openvino", "onnx"))}


class TorchEngine:
    """The PyTorch module itself (eager); with an `autocast` dtype (bfloat16, float16) under `torch.autocast`."""

    name = "torch"

    def __init__(self, model: torch.nn.Module, device: torch.device, autocast: torch.dtype | None = None):
        self.model, self.device, self.autocast = model, device, autocast
        self.version = torch.__version__
        self.precision = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}.get(autocast, str(autocast))

    def forward(self, imgs: torch.Tensor, ego2img: torch.Tensor) -> dict:
        if self.autocast is None:
            return self.model(imgs, ego2img)
        with torch.autocast(device_type=self.device.type, dtype=self.autocast):
            out = self.model(imgs, ego2img)
        return as_float32(out)


def set_threads_here(n: int) -> None:
    """Give the calling thread `n` torch intra-op threads (torch.set_num_threads is per thread with OpenMP). A
    thread's first torch call sets its threads from the process-wide value (the last set by any thread), so that
    call is made first and this thread's own setting sticks; an unchanged count is not set again."""
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def graph_forward(engine, imgs: torch.Tensor, ego2img: torch.Tensor) -> dict:
    """The forward of an ONNX engine (`run_arrays`, `output_names`, `static_batch`): float32 arrays in, the output
    dict out; a graph with a fixed batch of 1 runs a larger batch sample by sample."""
    x = imgs.detach().cpu().float().contiguous().numpy()
    e = ego2img.detach().cpu().float().contiguous().numpy()
    if engine.static_batch is not None and x.shape[0] != engine.static_batch:
        parts = [engine.run_arrays(x[i : i + 1], e[i : i + 1]) for i in range(x.shape[0])]
        arrays = [np.concatenate(col, axis=0) for col in zip(*parts)]
    else:
        arrays = engine.run_arrays(x, e)
    return as_output_dict(engine.output_names, [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays])


def _static_batch(dim) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class OnnxRuntimeEngine:
    """An ONNX file on ONNX Runtime's CPU execution provider, `threads` intra-op threads (default: torch's). Its
    session runs concurrent calls (`streams` of them are the caller's business: nothing to set here)."""

    name = "onnxruntime"

    def __init__(self, path: str | Path, threads: int | None = None, streams: int = 1):
        require("onnxruntime", extra="onnx", what="--backend onnxruntime")
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads or torch.get_num_threads())
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.version = ort.__version__
        self.precision = graph_precision(self.session.get_modelmeta().custom_metadata_map)
        self.output_names = tuple(o.name for o in self.session.get_outputs())
        self.static_batch = _static_batch(self.session.get_inputs()[0].shape[0])

    def run_arrays(self, imgs: np.ndarray, ego2img: np.ndarray) -> list[np.ndarray]:
        return self.session.run(list(self.output_names), {INPUT_NAMES[0]: imgs, INPUT_NAMES[1]: ego2img})

    def forward(self, imgs: torch.Tensor, ego2img: torch.Tensor) -> dict:
        return graph_forward(self, imgs, ego2img)


class OpenVinoEngine:
    """An ONNX file compiled by OpenVINO for the CPU (`threads` inference threads per stream). One stream: the
    latency hint; `streams` > 1: that many OpenVINO streams and an infer request each, so as many calls run at
    once. `inference_precision` is OpenVINO's INFERENCE_PRECISION_HINT for the float parts: f32 (the default,
    stated: on a CPU with BF16 support OpenVINO's own default is bf16) or bf16 (asked for; judged by mAP, see
    docs/export.md). An int8 (QDQ) file runs its quantized convolutions in int8 either way."""

    name = "openvino"

    def __init__(self, path: str | Path, threads: int | None = None, streams: int = 1, inference_precision="f32"):
        require("openvino", extra="openvino", what="--backend openvino")
        import openvino as ov

        if inference_precision not in OPENVINO_PRECISIONS:
            raise ValueError(f"inference_precision must be one of {OPENVINO_PRECISIONS}, got {inference_precision!r}")
        core = ov.Core()
        model = core.read_model(str(path))
        per_stream = int(threads or torch.get_num_threads())
        config = {
            "PERFORMANCE_HINT": "LATENCY" if streams == 1 else "THROUGHPUT",
            "INFERENCE_NUM_THREADS": per_stream * streams,
            "INFERENCE_PRECISION_HINT": inference_precision,
        }
        if streams > 1:
            config["NUM_STREAMS"] = int(streams)
        self.compiled = core.compile_model(model, "CPU", config)
        self.requests: queue.SimpleQueue = queue.SimpleQueue()  # an idle infer request per stream
        for _ in range(streams):
            self.requests.put(self.compiled.create_infer_request())
        self.version = ov.get_version()
        self.precision = graph_precision(read_metadata(path))
        self.inference_precision = _compiled_precision(self.compiled)  # what OpenVINO runs, not what was asked
        if self.inference_precision != inference_precision:
            log.warning(
                "openvino: inference precision %s asked, %s runs (bf16 needs AVX512_BF16 or AMX)",
                inference_precision,
                self.inference_precision,
            )
        # an output tensor can carry several names (the ONNX graph's and an inner node's): take the exported one
        self.output_names = tuple(_graph_name(o.get_names(), o.get_any_name()) for o in model.outputs)
        batch_dim = model.inputs[0].get_partial_shape()[0]
        self.static_batch = None if batch_dim.is_dynamic else batch_dim.get_length()

    def run_arrays(self, imgs: np.ndarray, ego2img: np.ndarray) -> list[np.ndarray]:
        request = self.requests.get()
        try:
            result = request.infer({INPUT_NAMES[0]: imgs, INPUT_NAMES[1]: ego2img})
            # the request reuses its output buffers on the next call: copy
            return [np.array(result[out], copy=True) for out in self.compiled.outputs]
        finally:
            self.requests.put(request)

    def forward(self, imgs: torch.Tensor, ego2img: torch.Tensor) -> dict:
        return graph_forward(self, imgs, ego2img)


def _compiled_precision(compiled) -> str:
    """The INFERENCE_PRECISION_HINT a compiled OpenVINO model runs at, as f32 / bf16 / f16."""
    hint = compiled.get_property("INFERENCE_PRECISION_HINT")
    name = hint.get_type_name() if hasattr(hint, "get_type_name") else str(hint)
    return {"float32": "f32", "bfloat16": "bf16", "float16": "f16"}.get(name, name)


def _graph_name(names: set[str], fallback: str) -> str:
    from scalablemap.model.export import OUTPUT_NAMES

    known = [n for n in OUTPUT_NAMES if n in names]
    return known[0] if known else fallback


GRAPH_ENGINES = {"onnxruntime": OnnxRuntimeEngine, "openvino": OpenVinoEngine}


def backend_problem(backend: str) -> str | None:
    """Why `--backend BACKEND` cannot run in this install (a sentence naming the extra), or None."""
    import importlib.util

    from scalablemap._extras import install_hint

    if backend not in BACKENDS:
        return f"--backend {backend!r} is not a backend; choose from {', '.join(BACKENDS)}"
    if backend in EXTRA_OF:
        extra, modules = EXTRA_OF[backend]
        missing = [m for m in modules if importlib.util.find_spec(m) is None]
        if missing:
            return (
                f"--backend {backend} needs {', '.join(missing)}, which is not installed; "
                f"it comes with the [{extra}] extra: {install_hint(extra)}"
            )
    return None


def installed_backends() -> tuple[str, ...]:
    """torch and every graph backend whose extra is installed (what `auto` measures)."""
    return ("torch", *(b for b in GRAPH_ENGINES if backend_problem(b) is None))


def weights_digest(model: torch.nn.Module) -> str:
    """sha256 of the module's state (names, shapes, bytes): the cache key of an untrained init."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/scalablemap/exports (default ~/.cache/scalablemap/exports)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "scalablemap" / "exports"


def export_cache_key(ident: str, cfg, opset: int, batch: str, precision="fp32", calibration_sha256=None) -> str:
    """The export cache's key: the checkpoint's identity, the config, the opset, the batch mode, the torch version,
    and the precision with the calibration set's digest (an int8 file of other calibration scenes is another)."""
    text = f"{ident}\n{cfg.to_json()}\n{opset}\n{batch}\n{torch.__version__}"
    if precision != "fp32":
        text += f"\n{precision}\n{calibration_sha256}"
    return hashlib.sha256(text.encode()).hexdigest()


def cached_onnx(
    model, cfg, checkpoint_sha256, batch: str, cache_dir=None, opset: int = DEFAULT_OPSET, calibration=None
) -> Path:
    """The ONNX export of `model` in the cache (exported now when absent; written to a temporary name and renamed,
    so two servers starting at once never read a partial file). With `calibration` (a
    `scalablemap.model.quantize.CalibrationSet`), the int8 graph quantized from the cached fp32 one."""
    ident = checkpoint_sha256 or f"untrained-{weights_digest(model)}"
    precision = "fp32" if calibration is None else "int8"
    digest = None if calibration is None else calibration.digest
    key = export_cache_key(ident, cfg, opset, batch, precision, digest)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{cfg.name}-{key[:20]}-opset{opset}-batch{batch}{'' if precision == 'fp32' else '-int8'}.onnx"
    if path.is_file():
        log.info("ONNX export from the cache", extra={"path": str(path)})
        return path
    fp32 = None if calibration is None else cached_onnx(model, cfg, checkpoint_sha256, batch, cache_dir, opset)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    t0 = time.perf_counter()
    try:
        if fp32 is None:
            export_onnx(model, cfg, tmp, checkpoint_sha256, batch=batch, opset=opset)
        else:
            from scalablemap.model.quantize import quantize_onnx

            quantize_onnx(fp32, tmp, calibration)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    log.info("exported ONNX for the backend", extra={"path": str(path), "seconds": round(time.perf_counter() - t0, 1)})
    return path


def measure(engines: dict, imgs: torch.Tensor, ego2img: torch.Tensor, rounds: int = 5) -> dict[str, float]:
    """Median forward time (ms) of each engine on one input, after one warm call each, in interleaved rounds."""
    times: dict[str, list[float]] = {name: [] for name in engines}
    with torch.inference_mode():
        for engine in engines.values():
            engine.forward(imgs, ego2img)
        for _ in range(rounds):
            for name, engine in engines.items():
                t0 = time.perf_counter()
                engine.forward(imgs, ego2img)
                times[name].append((time.perf_counter() - t0) * 1000.0)
    return {name: round(float(np.median(t)), 2) for name, t in times.items()}


__all__ = [
    "BACKENDS",
    "GRAPH_ENGINES",
    "OPENVINO_PRECISIONS",
    "OnnxRuntimeEngine",
    "OpenVinoEngine",
    "TorchEngine",
    "backend_problem",
    "cached_onnx",
    "set_threads_here",
    "default_cache_dir",
    "export_cache_key",
    "graph_forward",
    "installed_backends",
    "measure",
    "weights_digest",
]
