"""The exported graph on a GPU (bench/gpu.sh): ONNX Runtime's CUDA and TensorRT providers, or trtexec.

    python bench/gpu_exported.py ONNX_FILE JSON_OUT [--repeats N] [--int8 QDQ_FILE]

Each path that this machine lacks is skipped with the reason in the JSON and on stderr (no network on the GPU
machine: nothing is installed here). Timings are medians of `repeats` runs after warm-up, batch as exported,
inputs seeded noise of the graph's own shapes (speed only; scalablemap.model.export's tests check the outputs).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time

import numpy as np


def _inputs(session) -> dict:
    rng = np.random.default_rng(0)
    return {
        i.name: rng.standard_normal([d if isinstance(d, int) else 1 for d in i.shape]).astype(np.float32)
        for i in session.get_inputs()
    }


def ort_provider(path: str, provider, repeats: int) -> dict:
    """Median ms of one provider (a name or a (name, options) pair), or why it could not run."""
    import onnxruntime as ort

    name = provider if isinstance(provider, str) else provider[0]
    if name not in ort.get_available_providers():
        return {"skipped": f"{name} is not in this onnxruntime ({ort.__version__}) build"}
    t0 = time.perf_counter()
    try:
        session = ort.InferenceSession(path, providers=[provider, "CPUExecutionProvider"])
    except Exception as e:  # a provider that is listed but cannot load (missing CUDA/TensorRT libraries)
        return {"skipped": f"{name}: {type(e).__name__}: {e}"}
    if session.get_providers()[0] != name:
        return {"skipped": f"{name} fell back to {session.get_providers()[0]}"}
    feeds = _inputs(session)
    for _ in range(3):
        session.run(None, feeds)
    setup_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        session.run(None, feeds)  # run() returns host arrays: the time includes the copies back
        times.append(time.perf_counter() - t)
    return {"p50_ms": float(np.median(times) * 1e3), "setup_s": setup_s, "onnxruntime": ort.__version__}


def trtexec(path: str, fp16: bool, int8: bool = False) -> dict:
    """trtexec's median GPU compute time, when trtexec is on PATH (`int8`: a QDQ graph, explicit quantization)."""
    exe = shutil.which("trtexec")
    if exe is None:
        return {"skipped": "trtexec is not on PATH"}
    cmd = [exe, f"--onnx={path}", "--iterations=50", "--warmUp=500"] + (["--fp16"] if fp16 else [])
    cmd += ["--int8"] if int8 else []
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    m = re.search(r"GPU Compute Time:.*?median = ([0-9.]+) ms", proc.stdout)
    if proc.returncode != 0 or m is None:
        return {"skipped": f"trtexec failed (exit {proc.returncode}): {proc.stdout[-300:]}{proc.stderr[-300:]}"}
    return {"p50_ms": float(m.group(1)), "what": "trtexec GPU compute time (no host copies)"}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("onnx")
    p.add_argument("out")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--int8", help="a QDQ int8 export (scalablemap export --quantize int8 --symmetric-activations)")
    a = p.parse_args()
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        runs = {"onnxruntime": {"skipped": "onnxruntime is not installed (the [onnx] extra)"}}
    else:
        trt = "TensorrtExecutionProvider"
        runs = {
            "ort_cuda_fp32": ort_provider(a.onnx, "CUDAExecutionProvider", a.repeats),
            "ort_tensorrt_fp32": ort_provider(a.onnx, (trt, {"trt_fp16_enable": False}), a.repeats),
            "ort_tensorrt_fp16": ort_provider(a.onnx, (trt, {"trt_fp16_enable": True}), a.repeats),
        }
        if a.int8:  # explicit quantization: TensorRT takes the graph's QDQ scales; the float parts in fp16
            int8 = {"trt_int8_enable": True, "trt_fp16_enable": True}
            runs["ort_tensorrt_int8"] = ort_provider(a.int8, (trt, int8), a.repeats)
    if "p50_ms" not in runs.get("ort_tensorrt_fp16", {}):
        runs["trtexec_fp32"], runs["trtexec_fp16"] = trtexec(a.onnx, False), trtexec(a.onnx, True)
    if a.int8 and "p50_ms" not in runs.get("ort_tensorrt_int8", {}):
        runs["trtexec_int8"] = trtexec(a.int8, True, int8=True)
    for k, v in runs.items():
        sys.stderr.write(
            f"{k:20s} " + (f"{v['p50_ms']:8.2f} ms" if "p50_ms" in v else f"skipped: {v['skipped']}") + "\n"
        )
    with open(a.out, "w") as f:
        json.dump({"onnx": a.onnx, "runs": runs}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
