"""Post-training int8 quantization of an exported ONNX graph, calibrated on dataset scenes (docs/export.md).

The exported fp32 graph (`scalablemap.model.export.export_onnx`) becomes a QDQ graph: QuantizeLinear /
DequantizeLinear pairs around the convolutions (and, with the wider scope, the linear layers) that are
quantized; ONNX Runtime and OpenVINO both run such a graph with integer kernels. The frame is unchanged: the
inputs are `preprocess_sample`'s images and ego->image matrices (nuScenes ego frame: x forward, y left, z up,
metres) and the outputs the raw heads, decoded by the project's post-processing.

What stays float (the rule is `quantized_nodes`): everything outside the scope, and always the sampling path of
the deformable attention and the heads: `GridSample`, the sampling offsets, the attention weights and their
`Softmax`, the reference points and their refinement (`reg_branches`), the class heads, and the camera projection
(`Einsum`). Offsets and reference points are sub-pixel coordinates; a quantization step there moves every
sampled feature, and the heads' few values decide the map's scores and vertices directly.

Calibration reads dataset folders as `scalablemap synth` writes them, through `MapDataset` (the training and
evaluation reader), so the calibration inputs are exactly what the served model sees. The digest of the
calibration set (`calibration_digest`: the manifests and every image file's bytes) goes into the file's metadata
beside the checkpoint's sha256 and the precision.

Two quantizers, both post-training static (min/max ranges over the calibration set, per-channel int8 weights,
uint8 activations): ONNX Runtime's `onnxruntime.quantization.quantize_static` and NNCF's `nncf.quantize`. Both
come with the `[quantize]` extra.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

QUANTIZERS = ("onnxruntime", "nncf")
DEFAULT_QUANTIZER = "onnxruntime"
PRECISIONS = ("fp32", "int8")
# the quantized op types, and the scopes: node-name prefixes of the exported graph (torch module paths)
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")
SCOPES = {
    "backbone-neck": ("/model/backbone/", "/model/neck/"),
    "convs-linears": (
        "/model/backbone/",
        "/model/neck/",
        "/model/fusion/",
        "/model/encoder/layers",
        "/model/instance/",
        "/model/decoder/layers",
    ),
}
DEFAULT_SCOPE = "backbone-neck"
# kept float whatever the scope: the sampling path and the heads (name fragments of the exported nodes)
KEPT_FLOAT = (
    "sampling_offsets",
    "attention_weights",
    "reference_points",
    "reg_branches",
    "cls_branches",
    "pos_embedding",
    "seg_head",
)
MIN_CALIBRATION_SCENES = 4  # below this the ranges are one scene's noise
RECOMMENDED_CALIBRATION_SCENES = 200
MODULES = {"onnxruntime": ("onnx", "onnxruntime"), "nncf": ("onnx", "onnxruntime", "nncf")}


class CalibrationError(ValueError):
    """A calibration folder that cannot be used (not a dataset, too few scenes, another range); names it."""


@dataclass
class CalibrationSet:
    """Prepared calibration inputs: `inputs` a list of {"imgs": (1,6,3,Hp,Wp), "ego2img": (1,6,4,4)} float32
    arrays, `digest` the sha256 of the folders' manifests and image bytes, `folders` the dataset folders read."""

    inputs: list[dict] = field(repr=False)
    digest: str
    folders: tuple[str, ...]

    @property
    def scenes(self) -> int:
        return len(self.inputs)


def require_quantizer(quantizer: str) -> None:
    """MissingDependency naming the [quantize] extra when `quantizer`'s modules are not installed."""
    from scalablemap._extras import require

    if quantizer not in QUANTIZERS:
        raise ValueError(f"--quantizer {quantizer!r}: choose from {', '.join(QUANTIZERS)}")
    require(*MODULES[quantizer], extra="quantize", what=f"--quantize int8 (quantizer {quantizer})")
    if quantizer == "onnxruntime":
        import importlib.util

        if importlib.util.find_spec("onnxruntime.quantization") is None:
            require("onnxruntime.quantization", extra="quantize", what="--quantize int8")


def quantized_nodes(proto, scope: str = DEFAULT_SCOPE) -> tuple[list[str], list[str]]:
    """(quantized, kept float) node names of an exported graph: the QUANTIZED_OPS nodes under the scope's
    prefixes minus the KEPT_FLOAT sampling path and heads; every other node is in the second list."""
    if scope not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}, got {scope!r}")
    prefixes = SCOPES[scope]
    quantized, kept = [], []
    for node in proto.graph.node:
        inside = node.name.startswith(prefixes) and not any(k in node.name for k in KEPT_FLOAT)
        (quantized if node.op_type in QUANTIZED_OPS and inside else kept).append(node.name)
    return quantized, kept


class _Reader:
    """ONNX Runtime's CalibrationDataReader protocol over a CalibrationSet."""

    def __init__(self, calib: CalibrationSet):
        self.items = iter(calib.inputs)

    def get_next(self):
        return next(self.items, None)


def _quantize_ort(fp32: Path, out: Path, calib: CalibrationSet, nodes: list[str], reduce_range: bool, symmetric):
    """uint8 activations with a zero point by default (ONNX Runtime's CPU kernels); `symmetric`: int8
    activations with zero point 0, the only QDQ form TensorRT's explicit quantization takes."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(
        str(fp32),
        str(out),
        _Reader(calib),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(QUANTIZED_OPS),
        per_channel=True,
        reduce_range=reduce_range,
        activation_type=QuantType.QInt8 if symmetric else QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_quantize=nodes,
        calibrate_method=CalibrationMethod.MinMax,
        extra_options={"ActivationSymmetric": bool(symmetric)},
        # the augmented graph outputs ReduceMin/ReduceMax scalars, so every scene is held; not
        # CalibMaxIntermediateOutputs, whose flush drops the collected ranges in onnxruntime 1.32
    )


def _quantize_nncf(fp32: Path, out: Path, calib: CalibrationSet, kept: list[str]) -> None:
    import nncf
    import onnx
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters

    logging.getLogger("nncf").setLevel(logging.WARNING)  # not a line per node kept float
    proto = _identity_output_casts(onnx.load(str(fp32)))
    quantized = nncf.quantize(
        proto,
        nncf.Dataset(calib.inputs),
        subset_size=calib.scenes,
        ignored_scope=nncf.IgnoredScope(names=kept, validate=False),
        # NNCF 3.4's fast bias correction asserts on this graph (a biased node with two activation inputs)
        advanced_parameters=AdvancedQuantizationParameters(disable_bias_correction=True),
    )
    onnx.save(quantized, str(out))


def _identity_output_casts(proto):
    """A Cast from float to float that writes a graph output becomes an Identity: NNCF 3.4's no-op Cast pass
    looks such an output up in value_info, where graph outputs are not (a KeyError)."""
    import onnx

    inferred = onnx.shape_inference.infer_shapes(proto)
    types = {v.name: v.type.tensor_type.elem_type for v in (*inferred.graph.value_info, *inferred.graph.input)}
    outputs = {o.name for o in proto.graph.output}
    for node in proto.graph.node:
        if node.op_type != "Cast" or node.output[0] not in outputs:
            continue
        to = next((onnx.helper.get_attribute_value(a) for a in node.attribute if a.name == "to"), None)
        if to is not None and types.get(node.input[0]) == to:
            node.op_type = "Identity"
            del node.attribute[:]
    return proto


def quantize_onnx(
    fp32: str | Path,
    out: str | Path,
    calib: CalibrationSet,
    quantizer: str = DEFAULT_QUANTIZER,
    scope: str = DEFAULT_SCOPE,
    reduce_range: bool = True,
    symmetric: bool = False,
) -> Path:
    """Quantize the exported fp32 graph `fp32` into the QDQ graph `out`, calibrated on `calib` (`reduce_range`:
    7-bit weights, which cannot saturate the int16 sums of AVX2's uint8 x int8 kernels); its metadata is
    the fp32 file's with `scalablemap.precision` int8, the calibration digest and scenes, the quantizer and
    scope, and the nodes kept float. Returns `out`."""
    import onnx

    require_quantizer(quantizer)
    fp32, out = Path(fp32), Path(out)
    source = onnx.load(str(fp32))
    nodes, kept = quantized_nodes(source, scope)
    if quantizer == "onnxruntime":
        _quantize_ort(fp32, out, calib, nodes, reduce_range, symmetric)
    else:
        _quantize_nncf(fp32, out, calib, kept)
    proto = onnx.load(str(out))
    meta = {p.key: p.value for p in source.metadata_props}
    meta.update(int8_metadata(calib, quantizer, scope, reduce_range, len(nodes), proto))
    meta["scalablemap.activations"] = "int8 symmetric" if symmetric or quantizer == "nncf" else "uint8 asymmetric"
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(out))
    return out


def int8_metadata(calib: CalibrationSet, quantizer: str, scope: str, reduce_range: bool, n_quantized: int, proto):
    """The metadata an int8 file adds to its fp32 source's (string values)."""
    floats = sorted({n.op_type for n in proto.graph.node} - {"QuantizeLinear", "DequantizeLinear"})
    return {
        "scalablemap.precision": "int8",
        "scalablemap.calibration_sha256": calib.digest,
        "scalablemap.calibration_scenes": str(calib.scenes),
        "scalablemap.calibration_folders": json.dumps(list(calib.folders)),
        "scalablemap.quantizer": quantizer,
        "scalablemap.quantized_scope": json.dumps({"scope": scope, "ops": list(QUANTIZED_OPS), "nodes": n_quantized}),
        "scalablemap.kept_float": "the sampling path (GridSample, sampling offsets, attention weights, Softmax, "
        "reference points) and the heads stay float32; op types in the graph: " + " ".join(floats),
        "scalablemap.reduce_range": str(bool(reduce_range)).lower(),
    }


def calibration_stats(calib: CalibrationSet) -> dict:
    """Summary of the calibration inputs (scenes, the images' value range) for the export's printout."""
    lo = min(float(np.min(x["imgs"])) for x in calib.inputs)
    hi = max(float(np.max(x["imgs"])) for x in calib.inputs)
    return {"scenes": calib.scenes, "digest": calib.digest, "imgs_range": [round(lo, 3), round(hi, 3)]}


__all__ = [
    "DEFAULT_QUANTIZER",
    "DEFAULT_SCOPE",
    "KEPT_FLOAT",
    "MIN_CALIBRATION_SCENES",
    "PRECISIONS",
    "QUANTIZED_OPS",
    "QUANTIZERS",
    "RECOMMENDED_CALIBRATION_SCENES",
    "SCOPES",
    "CalibrationError",
    "CalibrationSet",
    "calibration_stats",
    "int8_metadata",
    "quantize_onnx",
    "quantized_nodes",
    "require_quantizer",
]
