"""`scalablemap bench model --backend torch,onnxruntime,openvino,torch-compile`: the backends in one run.

Every backend runs the same forward, batch 1, on the same fixed input: prepared tensors (seeded noise images
through the preprocessing, the nuScenes rig's ego->image matrices) -> the network's raw heads -> the project's
post-processing (ego frame: x forward, y left, z up, metres). Rounds are interleaved (round k times `repeats`
forwards of every backend in turn), so a shared machine's drift lands on every backend alike; each backend's
ratio to torch eager is the ratio of medians over all rounds, with the per-round ratios beside it.

Peak memory is measured in a child process per backend (`peak_memory`): the child imports the project and
torch, reads its resident set (VmRSS), builds the backend (the model, the session) and runs its forwards, then
reads its peak (VmHWM; not ru_maxrss, which a child inherits from its parent at the fork). Both figures and their difference (what the backend costs) are given.

The machine's ceiling (`cpu_peak`): the forward's FLOPs (torch.utils.flop_counter, a multiply-add is 2) over
the cores' peak, cores x clock (/proc/cpuinfo) x FLOP per cycle (32 by default: two 256-bit FMA pipes of
8 fp32 lanes, each FMA 2 FLOP; AVX2, and also AMD Zen 4's AVX-512, which runs on the same two 256-bit pipes).

The HTTP figure with the fastest backend is `bench serve`'s overhead_ratio (scalablemap.bench.serve_bench),
measured against that backend's own bare forward.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from scalablemap.bench.stats import machine_info, summarize_ms

BACKENDS = ("torch", "torch-compile", "onnxruntime", "openvino", "onnxruntime-int8", "openvino-int8", "openvino-bf16")
# the graph backends: name -> (engine of scalablemap.model.engines.GRAPH_ENGINES, the file's precision, OpenVINO's
# inference precision). The int8 ones run the `--int8-onnx` file (`scalablemap export --quantize int8`).
ENGINE_VARIANTS = {
    "onnxruntime": ("onnxruntime", "fp32", "f32"),
    "openvino": ("openvino", "fp32", "f32"),
    "onnxruntime-int8": ("onnxruntime", "int8", "f32"),
    "openvino-int8": ("openvino", "int8", "f32"),
    "openvino-bf16": ("openvino", "fp32", "bf16"),
}
ENGINE_BACKENDS = tuple(ENGINE_VARIANTS)
FLOP_PER_CYCLE = 32


def parse_backends(text: str) -> list[str]:
    """'torch,onnxruntime' -> ['torch', 'onnxruntime']; torch is always measured (the ratios' reference)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in BACKENDS]
    if bad:
        raise ValueError(f"--backend {','.join(bad)}: unknown backend (choose from {', '.join(BACKENDS)})")
    return ["torch"] + [n for n in dict.fromkeys(names) if n != "torch"]


class BackendTimer:
    """One backend's forward on the fixed input: `measure(n)` -> seconds per forward (for the interleaved rounds
    here and for `bench serve`'s baseline, which needs `cfg` and `measure`)."""

    def __init__(self, name: str, forward: Callable[[], object], cfg, version: str, warmup: int = 2):
        self.name, self.forward, self.cfg, self.version = name, forward, cfg, version
        self.measure(warmup)

    def measure(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            self.forward()
            out.append(time.perf_counter() - t0)
        return out


def _inputs(cfg):
    from scalablemap.bench.model_bench import rig_ego2img

    hp, wp = cfg.padded_size
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 6, 3, hp, wp, generator=g), rig_ego2img(cfg, 1)


def _torch_forward(model, post, images, ego2img, compiled: bool):
    net = torch.compile(model) if compiled else model

    def forward():
        with torch.inference_mode():
            return post(net(images, ego2img))

    return forward


def _engine_forward(name: str, onnx_path, post, images, ego2img, threads: int, streams: int = 1):
    from scalablemap.model.engines import GRAPH_ENGINES

    engine_name, precision, ov_precision = ENGINE_VARIANTS[name]
    path = onnx_path[precision] if isinstance(onnx_path, dict) else onnx_path
    extra = (ov_precision,) if engine_name == "openvino" else ()
    engine = GRAPH_ENGINES[engine_name](path, threads, streams, *extra)

    def forward():
        return post(engine.forward(images, ego2img))

    return forward, f"{engine.version} ({engine_precision(engine)})"


def engine_precision(engine) -> str:
    """The compute precision an engine runs at: OpenVINO picks bf16 by itself on CPUs with AVX-512 BF16 or AMX
    (AMD Zen 4 included) unless told INFERENCE_PRECISION_HINT f32, so its own property is read back."""
    compiled = getattr(engine, "compiled", None)
    if compiled is not None and hasattr(compiled, "get_property"):
        hint = compiled.get_property("INFERENCE_PRECISION_HINT")  # an openvino Type: 'f32', 'bf16'
        hint = hint.get_type_name() if hasattr(hint, "get_type_name") else hint
        return f"{getattr(engine, 'precision', 'fp32')} graph, inference precision {hint}"
    return f"{getattr(engine, 'precision', 'fp32')} graph"


def build_timer(name: str, preset: str, checkpoint: str | None, onnx_path: Path | None, threads: int, warmup=2):
    """The BackendTimer of `name` (the model loaded as `bench model` loads it; engines read `onnx_path`)."""
    from scalablemap.bench.model_bench import load_model

    model, post, cfg = load_model(preset, checkpoint)
    model.eval()
    images, ego2img = _inputs(cfg)
    if name in ENGINE_BACKENDS:
        forward, version = _engine_forward(name, onnx_path, post, images, ego2img, threads)
    else:
        forward = _torch_forward(model, post, images, ego2img, name == "torch-compile")
        version = f"{torch.__version__} (float32)"
    return BackendTimer(name, forward, cfg, version, warmup)


def export_for_engines(preset: str, checkpoint: str | None, workdir: Path) -> Path:
    """The ONNX file every engine backend reads (scalablemap.model.export, batch 1)."""
    from scalablemap.bench.model_bench import load_model
    from scalablemap.model.export import export_onnx

    model, _post, cfg = load_model(preset, checkpoint)
    return export_onnx(model, cfg, workdir / f"{cfg.name}.onnx")


def interleaved(timers: dict[str, BackendTimer], rounds: int, repeats: int, log=print) -> dict[str, list]:
    """`rounds` times, `repeats` forwards of each backend in turn -> per backend, per round, the seconds."""
    per_round: dict[str, list] = {n: [] for n in timers}
    for k in range(rounds):
        for name, timer in timers.items():
            per_round[name].append(timer.measure(repeats))
        log(f"round {k + 1}/{rounds}: " + ", ".join(f"{n} {np.median(per_round[n][-1]) * 1e3:.1f} ms" for n in timers))
    return per_round


def drain_rate(forward: Callable[[], object], streams: int, threads_each: int, seconds: float) -> float:
    """Samples/s of `streams` threads calling `forward` back to back for `seconds`, each with `threads_each`
    torch threads (`set_threads_here`)."""
    from scalablemap.model.engines import set_threads_here

    counts = [0] * streams
    stop = time.perf_counter() + seconds

    def loop(i: int) -> None:
        set_threads_here(threads_each)
        while time.perf_counter() < stop:
            forward()
            counts[i] += 1

    workers = [threading.Thread(target=loop, args=(i,), name=f"stream-{i}") for i in range(streams)]
    t0 = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    return sum(counts) / (time.perf_counter() - t0)


def stream_throughput(names, timers, preset, checkpoint, onnx_path, threads, streams, rounds, seconds, log) -> dict:
    """Per backend, the samples/s of `streams` forwards side by side (threads // streams threads each; the
    engines built for that many streams), in interleaved rounds of `seconds` each."""
    from scalablemap.bench.model_bench import load_model

    each = max(1, threads // streams)
    if any(n in ENGINE_BACKENDS for n in names):
        _model, post, cfg = load_model(preset, checkpoint)  # the engines' post-processing, loaded once
    forwards = {}
    for n in names:
        if n in ENGINE_BACKENDS:
            forwards[n] = _engine_forward(n, onnx_path, post, *_inputs(cfg), each, streams)[0]
        else:
            forwards[n] = timers[n].forward  # the module is read-only at inference: one serves every stream
        drain_rate(forwards[n], streams, each, 0.5)  # warm every stream
    rates: dict[str, list[float]] = {n: [] for n in names}
    for k in range(rounds):
        for n, forward in forwards.items():
            rates[n].append(drain_rate(forward, streams, each, seconds))
        log(f"streams round {k + 1}/{rounds}: " + ", ".join(f"{n} {rates[n][-1]:.2f}/s" for n in names))
    return {"streams": streams, "threads_each": each, "seconds_per_round": seconds, "backends": {
        n: {"samples_per_s": float(np.median(r)), "per_round": r} for n, r in rates.items()}}  # fmt: skip


def summarize_backends(per_round: dict[str, list], reference: str = "torch") -> dict:
    """Per backend: forward p50 (and the rest of summarize_ms), samples/s, the ratio to the reference (its p50
    over this one's, so 2.0 is twice as fast) over all rounds and per round."""
    ref_all = np.median([t for r in per_round[reference] for t in r])
    out = {}
    for name, rounds in per_round.items():
        flat = [t for r in rounds for t in r]
        p50 = float(np.median(flat))
        out[name] = {
            "forward_ms": summarize_ms(flat),
            "samples_per_s": 1.0 / p50,
            "speedup_vs_torch": float(ref_all / p50),
            "speedup_per_round": [
                float(np.median(a) / np.median(b)) for a, b in zip(per_round[reference], rounds, strict=True)
            ],
        }
    return out


def _status_kb(field: str) -> int:
    """VmRSS / VmHWM of this process in KiB. Not ru_maxrss: a child's starts at its parent's RSS at the fork."""
    from scalablemap.service.runtime import rss_bytes

    value = rss_bytes(field)
    if value is None:
        raise OSError("no /proc/self/status on this system: peak memory cannot be measured (use --no-memory)")
    return value // 1024


def peak_memory_child(spec: str) -> None:
    """In a child process: build the backend of `spec` (JSON: name, preset, checkpoint, onnx, threads), run its
    forwards, print {"before_kb", "peak_kb"} (VmRSS after the imports, VmHWM at the end) as JSON."""
    args = json.loads(spec)
    torch.set_num_threads(args["threads"])
    before = _status_kb("VmRSS")
    onnx = {k: Path(v) for k, v in args["onnx"].items()} if args["onnx"] else None
    timer = build_timer(args["name"], args["preset"], args["checkpoint"], onnx, args["threads"], warmup=1)
    timer.measure(args["repeats"])
    print(json.dumps({"before_kb": before, "peak_kb": _status_kb("VmHWM")}))


def peak_memory(name: str, preset: str, checkpoint, onnx_path, threads: int, repeats: int = 3) -> dict:
    """The backend's peak resident memory, measured in a child process of its own (MiB)."""
    spec = json.dumps(
        {"name": name, "preset": preset, "checkpoint": checkpoint, "threads": threads}
        | {"onnx": {k: str(v) for k, v in (onnx_path or {}).items() if v is not None}}
        | {"repeats": repeats}
    )
    code = "import sys; from scalablemap.bench.backend_bench import peak_memory_child; peak_memory_child(sys.argv[1])"
    proc = subprocess.run([sys.executable, "-c", code, spec], capture_output=True, text=True, timeout=900)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": (proc.stderr.strip().splitlines() or ["no output"])[-1]}
    r = json.loads(lines[-1])
    return {
        "peak_rss_mb": r["peak_kb"] / 1024,
        "after_imports_mb": r["before_kb"] / 1024,
        "backend_mb": (r["peak_kb"] - r["before_kb"]) / 1024,
        "kind": "a child process per backend: VmHWM after its forwards, VmRSS after the imports",
    }


def forward_flops(preset: str, checkpoint: str | None) -> float:
    """FLOPs of one batch-1 forward (torch.utils.flop_counter; a multiply-add counts 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    from scalablemap.bench.model_bench import load_model

    model, _post, cfg = load_model(preset, checkpoint)
    images, ego2img = _inputs(cfg)
    counter = FlopCounterMode(display=False)
    with counter:  # with autograd on: the counter's module tracker hooks need grad_fns (fails under no_grad)
        model.eval()(images, ego2img)
    return float(counter.get_total_flops())


def cpu_clock_ghz() -> float | None:
    """The clock /proc/cpuinfo states (its first `cpu MHz`), None where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    return float(line.split(":", 1)[1]) / 1e3
    except (OSError, ValueError):
        return None
    return None


def cpu_peak(flops: float, threads: int, results: dict, flop_per_cycle: int = FLOP_PER_CYCLE) -> dict:
    """The forward's FLOPs over each backend's p50, as a fraction of `threads` cores' fp32 peak."""
    ghz = cpu_clock_ghz()
    peak = threads * ghz * 1e9 * flop_per_cycle if ghz else None
    achieved = {n: flops / (r["forward_ms"]["p50"] / 1e3) for n, r in results.items()}
    return {
        "forward_gflop": flops / 1e9,
        "cores": threads,
        "clock_ghz": ghz,
        "flop_per_cycle_per_core": flop_per_cycle,
        "peak_gflops": peak / 1e9 if peak else None,
        "achieved_gflops": {n: v / 1e9 for n, v in achieved.items()},
        "fraction_of_peak": {n: (v / peak if peak else None) for n, v in achieved.items()},
        "forward_ms_at_peak": flops / peak * 1e3 if peak else None,
    }


def http_overhead(timer: BackendTimer, preset: str, checkpoint, rounds: int, repeats: int, workdir, log) -> dict:
    """bench serve's overhead_ratio for the server on `timer`'s backend with light uploads, against that backend's
    bare forward."""
    from scalablemap.bench.serve_bench import bench_serve

    extra = () if timer.name == "torch" else ("--backend", timer.name)
    out = bench_serve(
        preset,
        checkpoint,
        concurrency=(1,),
        batched_max_batch_size=None,
        model_repeats=repeats,
        rounds=rounds,
        workdir=workdir,
        extra_server_args=extra,
        timer=timer,
        light=True,
        log=log,
    )
    c1 = out["results"]["max_batch_size_1"]["1"]
    return {
        "backend": timer.name,
        "uploads": out["uploads"],
        "overhead_ratio": out["overhead_ratio"],
        "overhead_ratio_per_round": out["overhead_ratio_per_round"],
        "http_p50_ms": c1["latency_ms"]["p50"],
        "forward_p50_ms": out["model_forward_ms"]["p50"],
        "http_minus_forward_ms": c1["latency_ms"]["p50"] - out["model_forward_ms"]["p50"],
        "server_stages_ms": c1.get("server_stages_ms", {}),
        "decode_ms": out["decode_ms"],
    }


def bench_backends(
    preset: str = "nano",
    backends=("torch", "onnxruntime", "openvino"),
    checkpoint: str | None = None,
    rounds: int = 6,
    repeats: int = 5,
    warmup: int = 2,
    threads: int | None = None,
    workdir: str | None = None,
    memory: bool = True,
    http_rounds: int = 0,
    streams: int = 1,
    stream_seconds: float = 5.0,
    int8_onnx: str | None = None,
    log=print,
) -> dict:
    """The comparison's JSON-able result (module docstring); http_rounds 0: no HTTP figure; streams > 1: also each
    backend's samples/s with that many forwards side by side (`stream_throughput`), and the ratios to torch
    eager's one stream and own streams; -int8 backends run `int8_onnx`."""
    threads = threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    names = parse_backends(",".join(backends))
    tmp = Path(workdir or tempfile.mkdtemp(prefix="smbackends-"))
    tmp.mkdir(parents=True, exist_ok=True)
    onnx = _graphs(names, preset, checkpoint, tmp, int8_onnx)
    timers = {}
    for n in names:
        t0 = time.perf_counter()
        timers[n] = build_timer(n, preset, checkpoint, onnx, threads, warmup)
        log(f"{n} {timers[n].version}: ready in {time.perf_counter() - t0:.1f} s (build and {warmup} warm-up runs)")
    results = summarize_backends(interleaved(timers, rounds, repeats, log))
    for n, r in results.items():
        r["version"] = timers[n].version
        if memory:
            r["peak_memory"] = peak_memory(n, preset, checkpoint, onnx, threads)
    fastest = min(results, key=lambda n: results[n]["forward_ms"]["p50"])
    out = {
        "preset": timers["torch"].cfg.name,
        "checkpoint": checkpoint,
        "machine": machine_info("cpu"),
        "threads": threads,
        "rounds": rounds,
        "repeats": repeats,
        "forward": "batch 1: prepared tensors -> raw heads -> post-processing (ego frame, metres)",
        "backends": results,
        "fastest": fastest,
        "cpu_peak": cpu_peak(forward_flops(preset, checkpoint), threads, results),
    }
    if streams > 1:
        st = stream_throughput(names, timers, preset, checkpoint, onnx, threads, streams, rounds, stream_seconds, log)
        torch_streams = st["backends"]["torch"]["samples_per_s"]
        for r in st["backends"].values():
            r["vs_torch_one_stream"] = r["samples_per_s"] / results["torch"]["samples_per_s"]
            r["vs_torch_same_streams"] = r["samples_per_s"] / torch_streams
        out["streams"] = st
        torch.set_num_threads(threads)
    if http_rounds:
        out["http"] = http_overhead(timers[fastest], preset, checkpoint, http_rounds, repeats, tmp / "serve", log)
    return out


def _graphs(names, preset: str, checkpoint, workdir: Path, int8_onnx) -> dict:
    """{"fp32": the export every fp32 engine reads, "int8": the --int8-onnx file} (None where no backend needs it)."""
    fp32 = export_for_engines(preset, checkpoint, workdir) if any(n in ENGINE_BACKENDS for n in names) else None
    return {"fp32": fp32, "int8": int8_graph(int8_onnx, names, checkpoint)}


def int8_graph(int8_onnx, names, checkpoint) -> Path | None:
    """The --int8-onnx file when an -int8 backend is asked for: an int8 export of the benched --checkpoint."""
    if not any(ENGINE_VARIANTS.get(n, ("", ""))[1] == "int8" for n in names):
        return None
    from scalablemap.model import checkpoint as ckpt
    from scalablemap.model.export import graph_identity_problem, graph_precision, read_metadata

    if int8_onnx is None:
        raise ValueError("the -int8 backends need --int8-onnx FILE (scalablemap export --quantize int8)")
    if graph_precision(read_metadata(int8_onnx)) != "int8":
        raise ValueError(f"--int8-onnx {int8_onnx} is not an int8 graph (its metadata says another precision)")
    sha = ckpt.file_sha256(ckpt.checkpoint_argument(checkpoint)) if checkpoint else None  # none: untrained init
    problem = graph_identity_problem(int8_onnx, sha)
    if problem:
        raise ValueError(f"{problem} (give --checkpoint, the checkpoint the int8 file was calibrated for)")
    return Path(int8_onnx)


def format_backends(out: dict) -> str:
    """The table of `bench_backends`' result."""
    head = f"{'backend':14s} {'p50 ms':>8s} {'samples/s':>10s} {'x torch':>8s} {'% peak':>7s} {'peak MB':>8s} {'own MB':>7s}"
    lines = [head, "-" * len(head)]
    frac = out["cpu_peak"]["fraction_of_peak"]
    for n, r in out["backends"].items():
        mem = r.get("peak_memory") or {}
        pct = f"{frac[n] * 100:7.0f}" if frac.get(n) is not None else f"{'?':>7s}"
        lines.append(
            f"{n:14s} {r['forward_ms']['p50']:8.1f} {r['samples_per_s']:10.2f} {r['speedup_vs_torch']:8.2f} {pct} "
            f"{mem.get('peak_rss_mb', float('nan')):8.0f} {mem.get('backend_mb', float('nan')):7.0f}"
        )
    cp = out["cpu_peak"]
    lines.append(
        f"forward {cp['forward_gflop']:.2f} GFLOP; peak {cp['peak_gflops'] or float('nan'):.0f} GFLOP/s "
        f"({cp['cores']} cores x {cp['clock_ghz'] or float('nan'):.2f} GHz x {cp['flop_per_cycle_per_core']} FLOP/cycle)"
    )
    if "streams" in out:
        st = out["streams"]
        lines.append(f"{st['streams']} streams of {st['threads_each']} thread(s) side by side:")
        for n, r in st["backends"].items():
            lines.append(
                f"  {n:12s} {r['samples_per_s']:8.2f} samples/s  x{r['vs_torch_one_stream']:.2f} torch one stream  "
                f"x{r['vs_torch_same_streams']:.2f} torch same streams"
            )
    if "http" in out:
        h = out["http"]
        lines.append(
            f"HTTP with {h['backend']}: overhead_ratio {h['overhead_ratio']:.3f} "
            f"(p50 {h['http_p50_ms']:.1f} ms vs forward {h['forward_p50_ms']:.1f} ms)"
        )
    return "\n".join(lines)


__all__ = [
    "BACKENDS",
    "ENGINE_VARIANTS",
    "BackendTimer",
    "bench_backends",
    "build_timer",
    "cpu_peak",
    "format_backends",
    "forward_flops",
    "int8_graph",
    "interleaved",
    "parse_backends",
    "peak_memory",
    "summarize_backends",
]
