"""The table `bench/gpu.sh` prints at the end: the model-only and HTTP figures of one GPU run's JSON files.

    python -m scalablemap.bench.summary OUT_DIR

Reads the JSON files gpu.sh writes into OUT_DIR: the model runs (`scalablemap bench model --json`: fp32, bf16,
fp16, fp32 and bf16 with torch.compile), the exported graph's runs (bench/gpu_exported.py: a line each, a skipped
one with its reason) and the bf16 HTTP run (`scalablemap bench serve --json`); a run whose file is missing (it
failed or timed out) is left out of the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

MODEL_RUNS = ("model_fp32", "model_bf16", "model_fp16", "model_fp32_compile", "model_bf16_compile")
EXPORTED_RUN = "exported"  # bench/gpu_exported.py: ONNX Runtime CUDA / TensorRT / trtexec, batch 1
NANO_INT8_RUN = "exported_nano_int8"  # the same, nano's fp32, fp16 and QDQ int8 graphs (TensorRT int8)
SERVE_RUN = "serve_bf16"


def gpu_table(out_dir: str | Path) -> str:
    """One line per (model run, batch size) and per (HTTP setting, concurrency): p50 latency and samples/s."""
    out = Path(out_dir)
    lines = [f"{'setting':34s} {'B':>3s} {'p50 ms':>9s} {'samples/s':>10s}"]
    for name in MODEL_RUNS:
        f = out / f"{name}.json"
        if f.exists():
            for r in json.loads(f.read_text())["results"]:
                lines.append(
                    f"{name:34s} {r['batch_size']:>3d} {r['latency_ms']['p50']:9.2f} {r['samples_per_s']:10.1f}"
                )
    for run, label in ((EXPORTED_RUN, "exported"), (NANO_INT8_RUN, "nano")):
        f = out / f"{run}.json"
        if not f.exists():
            continue
        for name, r in json.loads(f.read_text())["runs"].items():
            tail = f"{r['p50_ms']:9.2f} {1e3 / r['p50_ms']:10.1f}" if "p50_ms" in r else f"skipped: {r['skipped']}"
            lines.append(f"{label + ' ' + name:34s} {1:>3d} {tail}")
    f = out / f"{SERVE_RUN}.json"
    if f.exists():
        s = json.loads(f.read_text())
        for setting, res in s["results"].items():
            for c, r in res.items():
                p50 = r["latency_ms"].get("p50", float("nan"))
                lines.append(f"{'http ' + setting + ' c=' + c:34s} {'':>3s} {p50:9.2f} {r['samples_per_s']:10.1f}")
        lines.append(f"overhead_ratio {s['overhead_ratio']} batching_gain {s['batching_gain']}")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2 or not Path(sys.argv[1]).is_dir():
        sys.exit("usage: python -m scalablemap.bench.summary OUT_DIR (the folder bench/gpu.sh wrote)")
    print("\n" + gpu_table(sys.argv[1]))
