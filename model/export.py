"""Export the network to ONNX or a torch.export ExportedProgram, from the prepared inputs to the raw head outputs.

Frame: the graph's inputs are what `scalablemap.model.preprocess` returns (ImageNet-normalised, zero-padded images
and the ego->image matrices of the nuScenes ego frame: x forward, y left, z up, metres); its outputs are the raw
heads of the final decoder layer (`pred_logits` (B, N, C) logits, `pred_points` (B, N, P, 2) normalised (u, v) in
[0, 1] of the BEV range, `drivable_logits` (B, 2, H, W) when the preset has SGFF). Post-processing (scores,
metres, thresholds) stays in the project (`scalablemap.model.postprocess.PostProcess`), so every backend shares
one decode. The auxiliary layers' outputs are training-only and are not exported.

Both formats carry the same metadata (`export_metadata`): the preset, the checkpoint's sha256, the input and
output names and shapes, the batch mode, the frame; in ONNX as `metadata_props`, in a `.pt2` as the extra file
`scalablemap.json`. `read_metadata(path)` reads either.

ONNX uses the TorchScript-based exporter (`dynamo=False` where torch has the switch): at opset 18 it exports the
`grid_sample` deformable attention as `GridSample` and matches PyTorch to about 1e-4 (docs/export.md has the
figures and the ops).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from scalablemap.geometry import EGO_FRAME, nuscenes_rig
from scalablemap.model.config import ModelConfig

FORMATS = ("onnx", "exported-program")
BATCH_MODES = ("1", "dynamic")
DEFAULT_OPSET = 18
OPSETS = range(16, 21)  # GridSample entered ONNX at 16; 20 is the TorchScript-based exporter's newest
INPUT_NAMES = ("imgs", "ego2img")
OUTPUT_NAMES = ("pred_logits", "pred_points", "drivable_logits")  # every output a preset can have, in graph order
METADATA_FILE = "scalablemap.json"  # the .pt2 extra file holding the metadata
MAX_DYNAMIC_BATCH = 256  # the largest batch a dynamic ExportedProgram admits (Settings.max_batch_size's bound)


class RawHeads(torch.nn.Module):
    """The network as a graph with tensor outputs only: (imgs, ego2img) -> the final layer's raw heads (a tuple
    in `output_names(cfg)` order)."""

    def __init__(self, model: torch.nn.Module, cfg: ModelConfig):
        super().__init__()
        self.model = model
        self.with_drivable = "drivable_logits" in output_names(cfg)

    def forward(self, imgs: torch.Tensor, ego2img: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """
        Args:
            imgs: (B, 6, 3, H_p, W_p) normalised, padded images (CAMERA_ORDER).
            ego2img: (B, 6, 4, 4) image-from-ego matrices of the padded images.
        """
        out = self.model(imgs, ego2img)
        heads = (out["pred_logits"], out["pred_points"])
        return (*heads, out["drivable_logits"]) if self.with_drivable else heads


def output_names(cfg: ModelConfig) -> tuple[str, ...]:
    """The exported outputs, in graph order: drivable_logits only for a preset with the SGFF drivable head."""
    return OUTPUT_NAMES if cfg.use_sgff else OUTPUT_NAMES[:2]


def io_shapes(cfg: ModelConfig, batch: str = "1") -> dict[str, dict[str, list]]:
    """{"inputs": {name: shape}, "outputs": {name: shape}}; the batch axis is 1 or the string "batch"."""
    b: int | str = 1 if batch == "1" else "batch"
    Hp, Wp = cfg.padded_size
    H, W = cfg.bev_size
    n = len(cfg.cameras)
    outputs = {
        "pred_logits": [b, cfg.num_instances, len(cfg.classes)],
        "pred_points": [b, cfg.num_instances, cfg.num_points, 2],
        "drivable_logits": [b, 2, H, W],
    }
    return {
        "inputs": {"imgs": [b, n, 3, Hp, Wp], "ego2img": [b, n, 4, 4]},
        "outputs": {k: outputs[k] for k in output_names(cfg)},
    }


def export_metadata(cfg: ModelConfig, checkpoint_sha256: str | None, batch: str, fmt: str, opset=None) -> dict:
    """What an exported file says about itself (string values, as ONNX metadata_props holds them)."""
    from scalablemap import __version__

    shapes = io_shapes(cfg, batch)
    meta = {
        "scalablemap.preset": cfg.name,
        "scalablemap.checkpoint_sha256": checkpoint_sha256 or "none (untrained random init)",
        "scalablemap.config": cfg.to_json(),
        "scalablemap.format": fmt,
        "scalablemap.batch": batch,
        "scalablemap.inputs": json.dumps(shapes["inputs"]),
        "scalablemap.outputs": json.dumps(shapes["outputs"]),
        "scalablemap.frame": json.dumps(EGO_FRAME),
        "scalablemap.frame_note": "inputs: preprocess_sample's images and ego->image matrices (nuScenes ego "
        "frame: x forward, y left, z up, metres); pred_points are (u, v) in [0, 1] of the config's x_range, "
        "y_range; decode with scalablemap.model.postprocess.PostProcess",
        "scalablemap.precision": "fp32",  # an int8 file (scalablemap.model.quantize) says int8 and its calibration
        "scalablemap.version": __version__,
        "scalablemap.torch": torch.__version__,
    }
    if opset is not None:
        meta["scalablemap.opset"] = str(opset)
    return meta


def example_inputs(cfg: ModelConfig, batch_size: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Realistic prepared inputs for tracing: seeded noise images through `preprocess_sample` with the nuScenes
    rig's calibration, repeated `batch_size` times -> ((B,6,3,Hp,Wp), (B,6,4,4))."""
    from scalablemap.model.preprocess import preprocess_sample
    from scalablemap.schema import Calibration

    rig = nuscenes_rig()
    w, h = rig["image_size"]
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (h // 4, w // 4, 3), dtype=np.uint8) for _ in cfg.cameras]
    calib = Calibration.model_validate({"cameras": rig["cameras"]})
    imgs, ego2img = preprocess_sample(images, calib, cfg, [(w, h)] * len(images))
    return imgs.unsqueeze(0).repeat(batch_size, 1, 1, 1, 1), ego2img.unsqueeze(0).repeat(batch_size, 1, 1, 1)


@contextlib.contextmanager
def _eval_mode(wrapped: torch.nn.Module, model: torch.nn.Module):
    """Export in eval mode and leave `model` in the mode it had: the ONNX exporter restores the mode the wrapper
    had before the export, which for a fresh wrapper is training mode, recursively."""
    was_training = model.training
    wrapped.eval()
    try:
        yield
    finally:
        model.train(was_training)


def _check_args(batch: str, out: Path) -> None:
    if batch not in BATCH_MODES:
        raise ValueError(f"batch must be one of {BATCH_MODES}, got {batch!r}")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise OSError(f"cannot write {out}: the folder {parent} does not exist")


def export_onnx(
    model: torch.nn.Module,
    cfg: ModelConfig,
    out: str | Path,
    checkpoint_sha256: str | None = None,
    batch: str = "1",
    opset: int = DEFAULT_OPSET,
) -> Path:
    """Write `model` (a ScalableMap) as ONNX to `out` with the metadata of `export_metadata`; returns the path.

    batch "1": every shape static; "dynamic": the batch axis of every input and output is named "batch"."""
    from scalablemap._extras import require

    require("onnx", extra="onnx", what="ONNX export")
    import onnx

    out = Path(out)
    _check_args(batch, out)
    names = output_names(cfg)
    dynamic = {n: {0: "batch"} for n in (*INPUT_NAMES, *names)} if batch == "dynamic" else None
    kwargs = {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}
    wrapped = RawHeads(model, cfg)
    with _eval_mode(wrapped, model), warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings on the shape asserts: the shapes are fixed by the config
        torch.onnx.export(
            wrapped,
            example_inputs(cfg, 2 if batch == "dynamic" else 1),
            str(out),
            input_names=list(INPUT_NAMES),
            output_names=list(names),
            dynamic_axes=dynamic,
            opset_version=opset,
            do_constant_folding=True,
            **kwargs,
        )
    proto = onnx.load(str(out))
    for key, value in export_metadata(cfg, checkpoint_sha256, batch, "onnx", opset).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(out))
    return out


def export_program(
    model: torch.nn.Module, cfg: ModelConfig, out: str | Path, checkpoint_sha256: str | None = None, batch="1"
) -> Path:
    """Write `model` as a torch.export ExportedProgram (`torch.export.save`, a .pt2 archive) with the metadata in
    its extra file `scalablemap.json`; batch "dynamic" marks the batch axis as a Dim (1..MAX_DYNAMIC_BATCH)."""
    out = Path(out)
    _check_args(batch, out)
    wrapped = RawHeads(model, cfg)
    args = example_inputs(cfg, 2 if batch == "dynamic" else 1)
    shapes = None
    if batch == "dynamic":
        dim = torch.export.Dim("batch", min=1, max=MAX_DYNAMIC_BATCH)
        shapes = ({0: dim}, {0: dim})
    with _eval_mode(wrapped, model), torch.no_grad():
        program = torch.export.export(wrapped, args, dynamic_shapes=shapes)
    meta = export_metadata(cfg, checkpoint_sha256, batch, "exported-program")
    torch.export.save(program, str(out), extra_files={METADATA_FILE: json.dumps(meta)})
    return out


def read_metadata(path: str | Path) -> dict:
    """The metadata an exported file carries (ONNX metadata_props or the .pt2's scalablemap.json)."""
    path = Path(path)
    if path.suffix == ".onnx":
        from scalablemap._extras import require

        require("onnx", extra="onnx", what="reading ONNX metadata")
        import onnx

        proto = onnx.load(str(path), load_external_data=False)
        return {p.key: p.value for p in proto.metadata_props}
    extra = {METADATA_FILE: ""}
    torch.export.load(str(path), extra_files=extra)
    return json.loads(extra[METADATA_FILE]) if extra[METADATA_FILE] else {}


def graph_precision(meta: dict) -> str:
    """The precision an exported file's metadata says ("fp32" or "int8"); a file from before precisions were
    recorded is fp32."""
    return meta.get("scalablemap.precision", "fp32")


def graph_identity(meta: dict) -> dict:
    """What identifies an exported graph: the checkpoint's sha256, the precision and the calibration set's digest
    (None for fp32). The export cache keys on all three; `graph_identity_problem` checks the first."""
    return {
        "checkpoint_sha256": meta.get("scalablemap.checkpoint_sha256"),
        "precision": graph_precision(meta),
        "calibration_sha256": meta.get("scalablemap.calibration_sha256"),
    }


def graph_identity_problem(path: str | Path, checkpoint_sha256: str | None, meta: dict | None = None) -> str | None:
    """Why the exported file `path` cannot run for the checkpoint `checkpoint_sha256` (a sentence naming the file,
    both checkpoints and the file's precision), or None. The one rule for `serve --onnx`, `eval --onnx` and the
    server's pre-bind check: the file's metadata must name the loaded checkpoint; an untrained init (None)
    accepts an fp32 file of its preset but never an int8 one (its calibration measured other weights)."""
    path = Path(path)
    if not path.is_file():
        return f"--onnx {path} does not exist" if not path.exists() else f"--onnx {path} is not a file"
    try:
        meta = read_metadata(path) if meta is None else meta
    except Exception as e:  # a truncated or foreign file
        return f"--onnx {path}: not a readable ONNX file ({type(e).__name__}: {e})"
    ident = graph_identity(meta)
    made_from, precision = ident["checkpoint_sha256"], ident["precision"]
    if made_from is None:
        return f"--onnx {path} carries no scalablemap metadata: export it with `scalablemap export`"
    if checkpoint_sha256 is None:
        if precision != "fp32":
            return f"--onnx {path} is an {precision} graph of checkpoint {made_from}; the loaded model is untrained"
        return None
    if made_from != checkpoint_sha256:
        return (
            f"--onnx {path} was exported from checkpoint {made_from}, not the loaded {checkpoint_sha256} "
            f"(precision {precision})"
        )
    return None


def load_program(path: str | Path) -> torch.nn.Module:
    """An exported .pt2 as a callable module: (imgs, ego2img) -> tuple of raw outputs."""
    return torch.export.load(str(path)).module()


def as_output_dict(names: tuple[str, ...], values) -> dict[str, torch.Tensor]:
    """Graph outputs (tensors or arrays, in `names` order) -> the network's output dict (CPU float tensors)."""
    out = {n: torch.as_tensor(np.asarray(v)) if not isinstance(v, torch.Tensor) else v for n, v in zip(names, values)}
    out.setdefault("drivable_logits", None)
    return out


def load_for_export(checkpoint: str, preset: str | None, seed: int = 0):
    """(model, cfg, checkpoint_sha256 or None) for `--checkpoint` (a path, 'embedded' or 'random').

    Raises ValueError with a sentence naming the option when the checkpoint cannot be used."""
    from scalablemap.model import checkpoint as ckpt
    from scalablemap.model.config import get_preset

    if checkpoint == "random":
        from scalablemap.model.network import ScalableMap

        cfg = get_preset(preset or "nano")
        torch.manual_seed(seed)
        return ScalableMap(cfg).eval(), cfg, None
    if checkpoint == "embedded":
        path = ckpt.default_checkpoint_path()
        if path is None or not Path(path).is_file():
            raise ValueError("--checkpoint embedded: this install has no embedded nano checkpoint")
    else:
        path = Path(checkpoint)
        if not path.is_file():
            what = "is a folder" if path.is_dir() else "does not exist"
            raise ValueError(f"--checkpoint {path} {what}; give a .safetensors file, 'embedded' or 'random'")
    try:
        model, cfg, _meta = ckpt.load_checkpoint(path, map_location="cpu")
    except Exception as e:  # a truncated or foreign file: say which and why
        raise ValueError(f"--checkpoint {path}: not a loadable checkpoint ({type(e).__name__}: {e})") from None
    if preset is not None and preset != cfg.name:
        raise ValueError(f"--preset {preset} disagrees with the checkpoint {path}, which holds preset {cfg.name!r}")
    return model.eval(), cfg, ckpt.file_sha256(path)


__all__ = [
    "BATCH_MODES",
    "DEFAULT_OPSET",
    "FORMATS",
    "INPUT_NAMES",
    "METADATA_FILE",
    "OPSETS",
    "OUTPUT_NAMES",
    "RawHeads",
    "as_output_dict",
    "example_inputs",
    "export_metadata",
    "graph_identity",
    "load_for_export",
    "graph_identity_problem",
    "graph_precision",
    "export_onnx",
    "export_program",
    "io_shapes",
    "load_program",
    "output_names",
    "read_metadata",
]
