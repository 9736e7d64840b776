#!/usr/bin/env bash
# GPU benchmark of paper-r50-long on one CUDA card (reference: H100), in one run well under 10 minutes.
#   bash bench/gpu.sh [OUT_DIR]
# Measures: model-only fp32, bf16 and fp16, batch 1 and batch 8, eager and torch.compile (fp32 and bf16); the
# exported graph (scalablemap export, ONNX opset 18) on ONNX Runtime's CUDA provider and on TensorRT (ONNX
# Runtime's TensorRT provider, fp32 and fp16, else trtexec where it is on PATH; and nano's fp32, fp16 and int8
# (a QDQ export calibrated on 64 synthetic scenes) side by side), each skipped with its reason
# when this machine lacks it (no network here: nothing is installed); then through HTTP (real server, six
# 1600x900 JPEGs per request) at concurrency 1 and 16 with max_batch_size 1 and 8.
# Prints a short table and writes JSON files into OUT_DIR (default bench-out/).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-bench-out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
python - <<'PY'
import torch, sys
assert torch.cuda.is_available(), "no CUDA device"
print("torch", torch.__version__, "on", torch.cuda.get_device_name(0))
PY
# The project itself, without touching the preinstalled torch.
python -m pip install -q --no-deps -e . >/dev/null 2>&1 || true
python -c "import scalablemap.model, fastapi, uvicorn, safetensors" || {
  echo "missing packages: pip install -c constraints.txt '.[serve]' (without torch) first"; exit 2; }

P=paper-r50-long
timeout 240 scalablemap bench model --preset $P --device cuda --batch-size 1 --batch-size 8 --dtype float32 \
  --repeats 30 --warmup 5 --json "$OUT/model_fp32.json"
timeout 240 scalablemap bench model --preset $P --device cuda --batch-size 1 --batch-size 8 --dtype bfloat16 \
  --repeats 30 --warmup 5 --json "$OUT/model_bf16.json"
timeout 300 scalablemap bench model --preset $P --device cuda --batch-size 1 --batch-size 8 --dtype bfloat16 \
  --compile --repeats 30 --warmup 5 --json "$OUT/model_bf16_compile.json" || echo "compile run failed or timed out"
timeout 240 scalablemap bench model --preset $P --device cuda --batch-size 1 --batch-size 8 --dtype float16 \
  --repeats 30 --warmup 5 --json "$OUT/model_fp16.json" || echo "fp16 run failed or timed out"
timeout 300 scalablemap bench model --preset $P --device cuda --batch-size 1 --dtype float32 --compile \
  --repeats 30 --warmup 5 --json "$OUT/model_fp32_compile.json" || echo "fp32 compile run failed or timed out"
# The exported graph (paper-r50-long has no trained weights: a seeded random init, speed only).
if timeout 300 scalablemap export --checkpoint random --preset $P --format onnx --out "$OUT/$P.onnx"; then
  timeout 900 python bench/gpu_exported.py "$OUT/$P.onnx" "$OUT/exported.json" --repeats 30 \
    || echo "exported-graph run failed or timed out"
else
  echo "scalablemap export failed or timed out (needs the [onnx] extra): exported paths skipped"
fi
# TensorRT int8 beside fp32 and fp16 on the trained nano (an int8 graph needs trained weights and calibration
# scenes: paper-r50-long has neither). Symmetric int8 activations (zero point 0) are the QDQ form TensorRT's
# explicit quantization takes; the sampling path stays float (fp16 here), as on the CPU.
if timeout 300 scalablemap synth --out "$OUT/calib" --samples 64 --seed 777000 --image-size 384x216 --workers 4 \
    >/dev/null \
  && timeout 120 scalablemap export --checkpoint embedded --format onnx --out "$OUT/nano.onnx" >/dev/null \
  && timeout 600 scalablemap export --checkpoint embedded --format onnx --quantize int8 --symmetric-activations \
    --calibration "$OUT/calib" --out "$OUT/nano-int8.onnx" >/dev/null; then
  timeout 900 python bench/gpu_exported.py "$OUT/nano.onnx" "$OUT/exported_nano_int8.json" --repeats 30 \
    --int8 "$OUT/nano-int8.onnx" || echo "nano fp32/fp16/int8 TensorRT run failed or timed out"
else
  echo "nano int8 export failed or timed out (needs the [quantize] extra): TensorRT int8 skipped"
fi
timeout 300 scalablemap bench serve --preset $P --device cuda --concurrency 1 16 --max-batch-size 8 \
  --max-wait-ms 5 --requests-per-worker 8 --server-arg=--dtype=bfloat16 --workdir "$OUT/serve" \
  --json "$OUT/serve_bf16.json" || echo "HTTP run failed or timed out"
timeout 300 scalablemap bench train --device cuda --preset $P --processes 1 --steps 5 --warmup 2 \
  --batch-size $P=2 --workdir "$OUT/train" --json "$OUT/train.json" || echo "train run failed or timed out"

python -m scalablemap.bench.summary "$OUT"  # the table (the benchmark code lives in scalablemap.bench)
