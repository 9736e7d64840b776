"""The Predictor: preprocessing + forward + post-processing for the service, evaluation and benchmarks.

Output frame: nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the ground).

`predict(list of (images, calibration, source_sizes))` runs `prepare` (resize/normalise/pad and the ego->image
matrices, the PyTorch reference path) then `run` (forward under `torch.inference_mode` and post-processing
WITHOUT threshold decay). The service instead builds its input camera by camera with `begin_prepare()`: each
decode thread resizes and normalises its own image straight into the shared input buffer (the NumPy fast path
of `scalablemap.model.preprocess`, equal to the reference up to float rounding), then `finish` adds the
matrices; `run` executes on the service's single inference thread.

Batch execution (`batch_mode`): "batched" stacks the batch into one forward (the right choice on CUDA);
"sequential" loops over batch-1 forwards (on a few CPU cores a batched convolution is slower per sample
than single ones, and per-sample results then do not depend on the batch's other members); "auto" picks
batched on CUDA and sequential on CPU.
"""

from __future__ import annotations

import logging
import threading
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig
from scalablemap.model.config import ModelConfig, get_preset
from scalablemap.model.precision import as_float32
from scalablemap.model.preprocess import InputBuilder, collate, preprocess_sample
from scalablemap.schema import Calibration

log = logging.getLogger("scalablemap.model.inference")

# Decoded images arrive as read-only numpy views of PIL's buffer; preprocessing only reads them (the first op
# converts to a new float tensor), so the copy torch would like is unnecessary and so is its warning.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable", category=UserWarning)

BATCH_MODES = ("auto", "batched", "sequential")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def device_problem(device: str) -> str | None:
    """Why `--device DEVICE` cannot run on this machine, as a sentence naming the option, or None."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        return f"--device {device!r} is not a torch device (cpu, cuda, cuda:N)"
    if dev.type == "cuda" and not torch.cuda.is_available():
        return f"--device {device}: this machine has no CUDA device (use --device cpu)"
    return None


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available")
    return torch.device(device)


def checkpoint_file(preset: str, checkpoint: str | Path | None, use_default: bool = True) -> Path | None:
    """The file `Predictor.load` reads: `checkpoint`, else the embedded default for `nano` (when it is there),
    else None (an untrained model). The service checks this file before it binds its port."""
    if checkpoint is not None:
        return Path(checkpoint)
    if use_default and preset == "nano":
        from scalablemap.model import checkpoint as ckpt

        default = ckpt.default_checkpoint_path()
        if default is not None and Path(default).exists():
            return Path(default)
    return None


def resolve_batch_mode(batch_mode: str, device: torch.device) -> str:
    if batch_mode not in BATCH_MODES:
        raise ValueError(f"batch_mode must be one of {BATCH_MODES}, got {batch_mode!r}")
    if batch_mode == "auto":
        return "batched" if device.type == "cuda" else "sequential"
    return batch_mode


def _file_precision(path) -> str:
    from scalablemap.model.export import graph_precision, read_metadata

    return graph_precision(read_metadata(path))


def _filter(elements: list[dict], score_threshold: float, max_elements: int) -> list[dict]:
    """Per-request threshold (strict, as PostProcess) and cap on an already score-sorted list."""
    out = [e for e in elements if e["score"] > score_threshold]
    return out[:max_elements]


class Predictor:
    """Holds the config, the model (eval mode, on its device) and the post-processor.

    Args:
        cfg: the model's ModelConfig.
        model: a ScalableMap (moved to `device`, put in eval mode here).
        device: "cpu", "cuda", "cuda:1" or "auto".
        checkpoint_sha256: sha256 of the weights file, None for an untrained random init.
        postprocess: a PostProcess; default `PostProcess(cfg)`.
        batch_mode: "auto" | "batched" | "sequential".
        dtype: "float32" (default), "bfloat16" or "float16": the forward runs under `torch.autocast` with this
            compute dtype (the model keeps its reference-point refinement and heads in float32); outputs are
            cast back to float32 before post-processing.
    """

    # The builder of `begin_prepare` resizes each camera in its decode thread; its `finish` only computes the
    # ego->image matrices (microseconds), so the service runs it inline on the event loop.
    inline_finish: bool = True
    # The checkpoint's model card (scalablemap.model.card), and why it could not be read (the weights load anyway).
    model_card: dict | None = None
    model_card_error: str | None = None

    def __init__(
        self,
        cfg: ModelConfig,
        model: torch.nn.Module,
        device="cpu",
        checkpoint_sha256: str | None = None,
        postprocess=None,
        batch_mode: str = "auto",
        weights: str = "checkpoint",
        dtype: str = "float32",
    ):
        from scalablemap.model.postprocess import PostProcess

        self.cfg = cfg
        self.device = resolve_device(str(device))
        self.model = model.to(self.device).eval()
        self.postprocess = postprocess if postprocess is not None else PostProcess(cfg)
        self.batch_mode = resolve_batch_mode(batch_mode, self.device)
        self.checkpoint_sha256 = checkpoint_sha256
        self.weights = weights  # "checkpoint" | "untrained"
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.dtype = dtype
        self.warm_batch_sizes: tuple[int, ...] = ()
        from scalablemap.model.engines import TorchEngine

        autocast = None if dtype == "float32" else DTYPES[dtype]
        self.engine = TorchEngine(self.model, self.device, autocast)  # `use_backend` swaps it for an exported graph
        self.backend_forward_ms: dict[str, float] | None = None  # what `auto` measured
        self.graph_file: Path | None = None  # the ONNX file an exported-graph backend runs (`use_backend`)
        self.openvino_precision = "f32"  # the openvino engine's INFERENCE_PRECISION_HINT (f32, or bf16 asked for)
        self.streams = 1  # forwards allowed at once (`set_streams`; the service's inference streams)
        self._graph: tuple[Path, int | None] | None = None  # a graph engine's (file, threads): rebuilt by set_streams
        self.shared_threads: int | None = None  # elastic streams: the threads the running forwards share
        self._lock = threading.BoundedSemaphore(1)
        self._running = 0  # forwards executing now
        self._running_lock = threading.Lock()

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(
        cls,
        preset: str = "nano",
        checkpoint: str | Path | None = None,
        device: str = "auto",
        batch_mode: str = "auto",
        seed: int = 0,
        use_default_checkpoint: bool = True,
        dtype: str = "float32",
    ) -> Predictor:
        """A checkpoint (its own config wins), else the embedded default for `nano`, else an untrained model
        (random init with `seed`, logged as a WARNING)."""
        from scalablemap.model import checkpoint as ckpt
        from scalablemap.model.card import card_for_display

        dev = resolve_device(device)
        path = checkpoint_file(preset, checkpoint, use_default_checkpoint)
        if path is not None:
            if not path.exists():
                raise FileNotFoundError(f"checkpoint not found: {path}")
            model, cfg, _meta = ckpt.load_checkpoint(path, map_location="cpu")
            sha = ckpt.file_sha256(path)
            log.info("loaded checkpoint", extra={"checkpoint": str(path), "sha256": sha, "preset": cfg.name})
            predictor = cls(cfg, model, dev, sha, batch_mode=batch_mode, dtype=dtype)
            predictor.model_card, predictor.model_card_error = card_for_display(path)
            if predictor.model_card_error:
                log.warning("checkpoint %s: model card not shown: %s", path, predictor.model_card_error)
            return predictor
        from scalablemap.model.network import ScalableMap  # the network alone: no losses, matching or targets

        cfg = get_preset(preset)
        torch.manual_seed(seed)
        model = ScalableMap(cfg)
        log.warning(
            "no checkpoint for preset %r: serving an UNTRAINED model (random init, seed %d); predictions are "
            "meaningless until trained weights are provided (--checkpoint)",
            preset,
            seed,
        )
        return cls(cfg, model, dev, None, batch_mode=batch_mode, weights="untrained", dtype=dtype)

    # ------------------------------------------------------------------ stages
    def prepare(self, images: Sequence, calibration: Calibration, source_sizes=None):
        """Six images (CAMERA_ORDER) -> (imgs (6,3,Hp,Wp), ego2img (6,4,4)) float32 CPU tensors (the PyTorch
        reference path, as training and evaluation)."""
        return preprocess_sample(images, calibration, self.cfg, source_sizes)

    def begin_prepare(self) -> InputBuilder:
        """A per-camera input builder (the service's fast path; see InputBuilder)."""
        return InputBuilder(self.cfg)

    def run(
        self,
        prepared: Sequence[tuple[torch.Tensor, torch.Tensor]],
        score_threshold=None,
        max_elements=None,
    ) -> list[list[dict]]:
        """Forward + post-processing of prepared samples.

        Args:
            prepared: list of (imgs (6,3,Hp,Wp), ego2img (6,4,4)).
            score_threshold: None (cfg default), a float, or one value (or None) per sample.
            max_elements: None (cfg.max_dets), an int, or one value (or None) per sample.
        Returns:
            per sample, elements {"category", "score", "points" (P,2) ego metres, "closed", "query_id"},
            sorted by score descending.
        """
        n = len(prepared)
        thr = self._per_sample(score_threshold, n, self.cfg.score_threshold, float)
        cap = self._per_sample(max_elements, n, self.cfg.max_dets, int)
        k = max(cap) if cap else 0
        low = min(thr) if thr else 0.0
        with self._lock, torch.inference_mode():
            if self.batch_mode == "batched":
                imgs, ego2img = collate(prepared)
                with self._forward_threads():
                    out = self._forward(imgs.to(self.device, non_blocking=True), ego2img.to(self.device))
                    elems = self.postprocess(out, score_threshold=low, max_elements=k, decay=False)
            else:
                elems = []
                for imgs, ego2img in prepared:  # the threads are chosen per sample: streams start and end between
                    with self._forward_threads():
                        out = self._forward(imgs.unsqueeze(0).to(self.device), ego2img.unsqueeze(0).to(self.device))
                        elems.extend(self.postprocess(out, score_threshold=low, max_elements=k, decay=False))
        assert len(elems) == n
        return [_filter(e, t, c) for e, t, c in zip(elems, thr, cap)]

    def _forward(self, imgs: torch.Tensor, ego2img: torch.Tensor) -> dict:
        return self.engine.forward(imgs, ego2img)

    def set_streams(self, streams: int, shared_threads: int | None = None) -> None:
        """Let `streams` forwards run at once, before or after `use_backend` (a graph engine already built for
        another count is built again for this one: OpenVINO compiles a stream and an infer request per forward).
        The module and the graph sessions are read-only at inference, so concurrent calls are safe.

        shared_threads: elastic streams for the torch engine on the CPU: a forward that starts alone runs on all
        `shared_threads` threads (the latency of one stream), one that starts while k others run on
        shared_threads // (k + 1) (under load the streams split the cores; torch.set_num_threads is per calling
        thread with OpenMP, so each forward sets its own)."""
        if int(streams) < 1:
            raise ValueError(f"streams must be >= 1, got {streams}")
        rebuild = self._graph is not None and int(streams) != self.streams
        self.streams = int(streams)
        self.shared_threads = int(shared_threads) if shared_threads else None
        self._lock = threading.BoundedSemaphore(self.streams)
        if rebuild:
            from scalablemap.model.engines import GRAPH_ENGINES

            self.engine = GRAPH_ENGINES[self.engine.name](*self._graph, self.streams)

    @contextmanager
    def _forward_threads(self):
        """Counts the running forwards; with elastic streams, sets this thread's torch threads for this forward."""
        with self._running_lock:
            self._running += 1
            running = self._running
        try:
            if self.shared_threads and self.engine.name == "torch":
                from scalablemap.model.engines import set_threads_here

                set_threads_here(max(1, self.shared_threads // running))
            yield
        finally:
            with self._running_lock:
                self._running -= 1

    # ------------------------------------------------------------------ backends
    def use_backend(self, backend: str, onnx: str | Path | None = None, cache_dir=None, threads=None) -> None:
        """Run the forward on `backend` (scalablemap.model.engines.BACKENDS); the rest of the path is unchanged.

        onnxruntime / openvino run `onnx` (an export of this model: its metadata must name this checkpoint) or the
        cached export of the loaded model (batch 1 when sequential, else dynamic); auto times every installed
        backend on the warm-up sample and keeps the fastest (`backend_forward_ms` holds the figures)."""
        from scalablemap.model import engines

        problem = engines.backend_problem(backend)
        if problem:
            raise ValueError(problem)
        if backend == "torch":
            return
        cpu32 = self.device.type == "cpu" and self.dtype == "float32"
        if backend == "auto" and not cpu32:
            log.info(
                "backend auto: torch (the exported graphs run float32 on the CPU; this is %s on %s)",
                self.dtype,
                self.device,
            )
            return
        if not cpu32:
            raise ValueError(
                f"--backend {backend} runs float32 on the CPU; this predictor is {self.dtype} on {self.device} "
                "(use --device cpu --dtype float32, or --backend torch)"
            )
        names = engines.installed_backends() if backend == "auto" else (backend,)
        graph = self._graph_file(onnx, cache_dir) if any(n != "torch" for n in names) else None
        if backend == "auto" and graph is not None and _file_precision(graph) != "fp32":
            raise ValueError(
                f"--backend auto never serves an {_file_precision(graph)} graph by itself: --onnx {graph} is one; "
                "give --backend onnxruntime or openvino to serve it"
            )
        self.graph_file = graph
        built = {n: self.engine if n == "torch" else self._graph_engine(n, graph, threads) for n in names}
        if backend == "auto":
            imgs, ego2img = self.warmup_sample()
            self.backend_forward_ms = engines.measure(built, imgs.unsqueeze(0), ego2img.unsqueeze(0))
            backend = min(self.backend_forward_ms, key=self.backend_forward_ms.get)
            log.info("backend auto: %s is the fastest (forward ms %s)", backend, self.backend_forward_ms)
        self.engine = built[backend]
        self._graph = None if backend == "torch" else (graph, threads)

    def _graph_engine(self, name: str, graph: Path, threads):
        from scalablemap.model.engines import GRAPH_ENGINES

        if name == "openvino":
            return GRAPH_ENGINES[name](graph, threads, self.streams, self.openvino_precision)
        return GRAPH_ENGINES[name](graph, threads, self.streams)

    def _graph_file(self, onnx, cache_dir) -> Path:
        from scalablemap.model.engines import cached_onnx
        from scalablemap.model.export import graph_identity_problem

        if onnx is None:
            batch = "1" if self.batch_mode == "sequential" else "dynamic"
            return cached_onnx(self.model, self.cfg, self.checkpoint_sha256, batch, cache_dir)
        path = Path(onnx)
        if not path.is_file():
            raise FileNotFoundError(f"--onnx {path} does not exist")
        problem = graph_identity_problem(path, self.checkpoint_sha256)
        if problem:
            raise ValueError(problem)
        return path

    def predict(self, batch: Sequence, score_threshold=None, max_elements=None) -> list[list[dict]]:
        """list of (images, calibration, source_sizes) -> list of element lists (ego metres)."""
        prepared = [self.prepare(*item) if len(item) == 3 else self.prepare(*item, None) for item in batch]
        return self.run(prepared, score_threshold, max_elements)

    @staticmethod
    def _per_sample(value, n: int, default, typ) -> list:
        if isinstance(value, (list, tuple)):
            if len(value) != n:
                raise ValueError(f"expected {n} per-sample values, got {len(value)}")
            return [default if v is None else typ(v) for v in value]
        return [default if value is None else typ(value)] * n

    # ------------------------------------------------------------------ warm-up and info
    def batch_sizes(self, max_batch_size: int) -> tuple[int, ...]:
        """The forward batch sizes the service will run."""
        return (1,) if self.batch_mode == "sequential" else tuple(range(1, max_batch_size + 1))

    def warmup(self, max_batch_size: int = 1) -> tuple[int, ...]:
        """Run every batch size once on a synthetic sample (allocator, kernels, autotuning) before ready; with
        several streams, on all of them at once (so the warm process's peak memory holds their activations)."""
        from concurrent.futures import ThreadPoolExecutor

        sample = self.warmup_sample()
        sizes = self.batch_sizes(max_batch_size)
        for b in sizes:
            if self.streams == 1:
                self.run([sample] * b)
                continue
            with ThreadPoolExecutor(self.streams, thread_name_prefix="warmup") as pool:
                list(pool.map(self.run, [[sample] * b] * self.streams))
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.warm_batch_sizes = sizes
        return sizes

    def warmup_sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The warm-up images on the nuScenes rig, prepared: (imgs (6,3,Hp,Wp), ego2img (6,4,4))."""
        rig = nuscenes_rig()
        calib = Calibration.model_validate({"cameras": rig["cameras"]})
        w, h = rig["image_size"]
        return self.prepare(self.warmup_images(), calib, [(w, h)] * len(CAMERA_ORDER))

    def warmup_images(self) -> list[np.ndarray]:
        """Six grey images slightly larger than the input size, so warm-up also runs the resize kernels."""
        H, W = self.cfg.image_size
        return [np.full((H + H // 4, W + W // 4, 3), 127, dtype=np.uint8) for _ in CAMERA_ORDER]

    def info(self) -> dict:
        cfg = self.cfg
        return {
            "preset": cfg.name,
            "checkpoint_sha256": self.checkpoint_sha256,
            "weights": self.weights,
            "device": str(self.device),
            "batch_mode": self.batch_mode,
            "dtype": self.dtype,
            "backend": self.engine.name,
            "backend_version": self.engine.version,
            **({"onnx_file": str(self.graph_file)} if self.graph_file and self.engine.name != "torch" else {}),
            "precision": getattr(self.engine, "precision", "fp32"),  # fp32 | int8 (an int8 graph) | bf16 | fp16
            **({"inference_precision": self.engine.inference_precision} if self.engine.name == "openvino" else {}),
            "inference_streams": self.streams,
            **({"inference_threads": f"elastic, {self.shared_threads} shared"} if self.shared_threads else {}),
            **({"backend_forward_ms": dict(self.backend_forward_ms)} if self.backend_forward_ms else {}),
            "classes": list(cfg.classes),
            "camera_order": list(cfg.cameras),
            "x_range": list(cfg.x_range),
            "y_range": list(cfg.y_range),
            "bev_size": list(cfg.bev_size),
            **cfg.input_description(),  # input_size, crop_top, padded_size: as `scalablemap info` says it
            "vertex_schedule": list(cfg.effective_schedule),
            "num_points": cfg.num_points,
            "num_instances": cfg.num_instances,
            "score_threshold": cfg.score_threshold,
            "max_elements": cfg.max_dets,
            "model_card": self.model_card,  # what it was trained on, held-out results, intended use, limitations
            **({"model_card_error": self.model_card_error} if self.model_card_error else {}),
        }


__all__ = [
    "BATCH_MODES",
    "DTYPES",
    "InputBuilder",  # re-exported from scalablemap.model.preprocess
    "as_float32",  # re-exported from scalablemap.model.precision
    "Predictor",
    "checkpoint_file",
    "resolve_batch_mode",
    "resolve_device",
]
