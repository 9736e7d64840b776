"""`scalablemap bench serve`: the real server, driven over HTTP from a separate process.

One run measures, in this order and on the same machine:
  1. the server with max_batch_size 1 at concurrency 1, in `rounds` interleaved with the bare model forward
     at batch 1 (preprocessed tensors -> post-processed elements, in this process, while the server idles):
     a shared machine's speed drifts by tens of percent over minutes, and interleaving puts the same drift
     into both medians;
  2. the same server, closed loop at the other concurrencies;
  3. the server with the batched setting, closed loop at each concurrency (and open loop, if asked).
Requests are six 1600x900 JPEGs of a synthetic sample plus its calibration.

    overhead_ratio = median HTTP latency at concurrency 1 (max_batch_size 1) / median model forward at batch 1
                     (both medians over all interleaved rounds)
    batching_gain  = samples/s at concurrency 8 batched / samples/s at concurrency 8 with max_batch_size 1
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from scalablemap.bench.stats import machine_info
from scalablemap.geometry import CAMERA_ORDER


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_sample(out_dir: Path, seed: int = 0) -> Path:
    """One synthetic long-range sample with 1600x900 JPEGs, written by `scalablemap synth`."""
    if not (out_dir / "manifest.jsonl").exists():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "scalablemap.cli",
                "synth",
                "--out",
                str(out_dir),
                "--samples",
                "1",
                "--seed",
                str(seed),
                "--workers",
                "1",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    return out_dir


class Server:
    """A `scalablemap serve` subprocess on a free loopback port."""

    def __init__(self, args: list[str], env: dict | None = None, log_path: Path | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log_path, "w") if log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "scalablemap.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port), *args],
            env={**os.environ, **(env or {})},
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout: float = 600.0) -> None:
        t_end = time.time() + timeout
        while time.time() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode} before it was ready")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise TimeoutError("server did not become ready")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        if self.log is not subprocess.DEVNULL:
            self.log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def drive(
    url: str,
    sample: Path,
    mode: str,
    concurrency: int = 1,
    requests: int = 20,
    duration: float = 60.0,
    rate: float = 1.0,
    warmup: int = 2,
) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "scalablemap.bench.loadgen",
        "--url",
        url + "/v1/predict",
        "--sample",
        str(sample),
        "--mode",
        mode,
        "--concurrency",
        str(concurrency),
        "--requests",
        str(requests),
        "--duration",
        str(duration),
        "--rate",
        str(rate),
        "--warmup",
        str(warmup),
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


class DecodeTimer:
    """The server's image work for one request, outside any server: decode the six JPEGs at reduced scale and
    resize/normalise them into the input buffer, on a pool of the server's default decode thread count.
    It is the floor under the HTTP overhead at concurrency 1 (nothing else can overlap it there)."""

    def __init__(self, sample: Path, cfg, threads: int | None = None):
        from concurrent.futures import ThreadPoolExecutor

        from scalablemap.bench.loadgen import load_sample
        from scalablemap.model.preprocess import InputBuilder
        from scalablemap.service.config import Settings
        from scalablemap.service.parsing import Limits, decode_into

        images, _ = load_sample(str(sample))
        self.items = [(cam, images[cam]) for cam in CAMERA_ORDER]
        self.cfg = cfg
        self.threads = threads or Settings().effective_decode_threads()
        self.pool = ThreadPoolExecutor(self.threads)
        self._builder, self._limits, self._decode_into = InputBuilder, Limits(), decode_into
        self.measure(2)

    def _one(self, builder, i: int) -> None:
        """What the server's decode thread does for camera i (scalablemap.service.parsing.decode_into)."""
        cam, data = self.items[i]
        self._decode_into(builder, cam, data, self._limits, tuple(self.cfg.image_size))

    def measure(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            b = self._builder(self.cfg)
            t0 = time.perf_counter()
            list(self.pool.map(lambda i, b=b: self._one(b, i), range(len(self.items))))
            out.append(time.perf_counter() - t0)
        return out


def bench_serve(
    preset: str | None = None,
    checkpoint: str | None = None,
    concurrency=(1, 8),
    batched_max_batch_size: int = 8,
    max_wait_ms: float = 10.0,
    requests_per_worker: int = 6,
    min_requests: int = 12,
    open_loop_rates=(),
    open_loop_duration: float = 20.0,
    model_repeats: int = 10,
    rounds: int = 6,
    workdir: str | None = None,
    device: str = "cpu",
    extra_server_args: tuple = (),
    log=print,
) -> dict:
    """Run the benchmark; returns the JSON-able result (see the module docstring).

    Args:
        model_repeats: bare forwards per interleaved round (and HTTP requests per round at concurrency 1).
        rounds: interleaved rounds of (bare forwards, HTTP requests at concurrency 1).
    """
    from scalablemap.bench.model_bench import ForwardTimer
    from scalablemap.bench.stats import summarize_ms
    from scalablemap.model.checkpoint import default_checkpoint_path

    tmp = Path(workdir or tempfile.mkdtemp(prefix="smbench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    sample = make_sample(tmp / "sample")
    server_args: list[str] = ["--device", device, *extra_server_args]
    if preset:
        server_args += ["--preset", preset]
    if checkpoint:
        server_args += ["--checkpoint", checkpoint]
    ckpt = checkpoint or (None if preset not in (None, "nano") else default_checkpoint_path())
    ckpt = str(ckpt) if ckpt else None
    timer = ForwardTimer(preset or "nano", device, checkpoint=ckpt)
    decoder = DecodeTimer(sample, timer.cfg)
    dec_s: list[float] = []

    settings = {"max_batch_size_1": 1, "batched": batched_max_batch_size}
    results: dict = {}
    fwd_s: list[float] = []
    http_s: list[float] = []
    per_round: list[dict] = []
    for name, mbs in settings.items():
        res = {}
        with Server(
            server_args + ["--max-batch-size", str(mbs), "--max-wait-ms", str(max_wait_ms)],
            log_path=tmp / f"server-{name}.log",
        ) as srv:
            srv.wait_ready()
            if name == "max_batch_size_1" and 1 in concurrency:
                for k in range(rounds):
                    f = timer.measure(model_repeats)
                    dec_s += decoder.measure(model_repeats)
                    r = drive(
                        srv.url, sample, "closed", concurrency=1, requests=model_repeats, warmup=2 if k == 0 else 1
                    )
                    fwd_s += f
                    http_s += r["latencies_s"]
                    per_round.append(
                        {
                            "forward_p50_ms": float(np.median(f) * 1e3),
                            "http_p50_ms": r["latency_ms"].get("p50"),
                            "samples_per_s": r["samples_per_s"],
                            "server_stages_ms": r.get("server_stages_ms", {}),
                        }
                    )
                    log(
                        f"round {k + 1}/{rounds}: model forward p50 {per_round[-1]['forward_p50_ms']:.1f} ms, "
                        f"HTTP concurrency 1 p50 {r['latency_ms'].get('p50', float('nan')):.1f} ms"
                    )
                lat = summarize_ms(http_s)
                stage_names = sorted({k for x in per_round for k in x["server_stages_ms"]})
                res["1"] = {
                    "mode": "closed",
                    "concurrency": 1,
                    "ok": len(http_s),
                    "latency_ms": lat,
                    "samples_per_s": float(np.median([x["samples_per_s"] for x in per_round])),
                    # where the time goes, by the server's X-Timing: median over the rounds
                    "server_stages_ms": {
                        k: float(np.median([x["server_stages_ms"][k] for x in per_round if k in x["server_stages_ms"]]))
                        for k in stage_names
                    },
                    "rounds": per_round,
                }
                log(
                    "server stages at concurrency 1 (ms): "
                    + ", ".join(f"{k[:-3]} {v:.1f}" for k, v in res["1"]["server_stages_ms"].items())
                )
            for c in concurrency:
                if name == "max_batch_size_1" and c == 1:
                    continue
                n = max(min_requests, requests_per_worker * c)
                r = drive(srv.url, sample, "closed", concurrency=c, requests=n, warmup=max(2, c))
                r.pop("latencies_s", None)
                log(
                    f"{name:18s} concurrency {c:3d}: p50 {r['latency_ms'].get('p50', float('nan')):8.1f} ms  "
                    f"{r['samples_per_s']:6.2f} samples/s  status {r['status']}"
                )
                res[str(c)] = r
            if name == "batched":
                for rate in open_loop_rates:
                    r = drive(srv.url, sample, "open", rate=rate, duration=open_loop_duration)
                    r.pop("latencies_s", None)
                    log(
                        f"{name:18s} open loop {rate:5.2f}/s: p50 {r['latency_ms'].get('p50', float('nan')):8.1f} "
                        f"ms  p99 {r['latency_ms'].get('p99', float('nan')):8.1f} ms"
                    )
                    res[f"open@{rate}"] = r
        results[name] = res

    fwd = summarize_ms(fwd_s) if fwd_s else summarize_ms(timer.measure(model_repeats))
    http_c1 = results["max_batch_size_1"].get("1", {}).get("latency_ms", {}).get("p50")
    c_hi = str(8 if 8 in concurrency else max(concurrency))
    sps_b = results["batched"].get(c_hi, {}).get("samples_per_s")
    sps_1 = results["max_batch_size_1"].get(c_hi, {}).get("samples_per_s")
    ratios = [r["http_p50_ms"] / r["forward_p50_ms"] for r in per_round if r.get("http_p50_ms")]
    return {
        "preset": preset or "nano",
        "checkpoint": ckpt,
        "machine": machine_info(device),
        "model_forward_ms": {**fwd, "rounds": rounds, "per_round": model_repeats},
        "settings": {k: {"max_batch_size": v, "max_wait_ms": max_wait_ms} for k, v in settings.items()},
        "results": results,
        "overhead_ratio": (http_c1 / fwd["p50"]) if http_c1 else None,
        "overhead_ratio_per_round": ratios,
        # decoding + resizing the six JPEGs alone (no HTTP), same rounds: the ratio no server can go below
        "decode_ms": {**summarize_ms(dec_s), "threads": decoder.threads} if dec_s else None,
        "overhead_floor_ratio": (1.0 + float(np.median(dec_s)) * 1e3 / fwd["p50"]) if dec_s else None,
        "batching_gain": (sps_b / sps_1) if sps_b and sps_1 else None,
        "batching_gain_concurrency": int(c_hi),
    }
