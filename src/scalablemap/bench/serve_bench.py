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
    forward_share  = samples/s at concurrency 8 (per setting) / the bare forward's samples/s (1000 / its p50 ms)

`--light` (`bench_light`) instead compares light uploads (each image downscaled by the client to the served
model's input size, intrinsics scaled to match: `scalablemap.client.MapClient(light_uploads=True)`) with
full-resolution uploads, in one run against one server (max_batch_size 1): upload bytes per sample, the server's
decode time (its X-Timing `decode_ms`), the agreement of the two paths' predictions on held-out synthetic samples
(mean chamfer distance between matched elements, the mAP of each path against the ground truth), and
`overhead_ratio` of each path (interleaved with the bare model forward, as above).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from scalablemap.bench.stats import machine_info
from scalablemap.geometry import CAMERA_ORDER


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
        from scalablemap.service.testing import free_port

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.log = open(log_path, "w") if log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "scalablemap.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port), *args],
            env={**os.environ, **(env or {})},
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout: float = 600.0) -> None:
        from scalablemap.service.testing import wait_ready

        wait_ready(self.url, self.proc, timeout=timeout, log_path=self.log_path, poll_s=0.5)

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


@dataclass
class _Rounds:
    """The interleaved rounds' samples: bare forwards, decodes and HTTP latencies at concurrency 1 (seconds)."""

    fwd_s: list = field(default_factory=list)
    dec_s: list = field(default_factory=list)
    http_s: list = field(default_factory=list)
    per_round: list = field(default_factory=list)


def _interleaved_rounds(url, sample, timer, decoder, rounds: int, repeats: int, acc: _Rounds, log) -> dict:
    """`rounds` times: a block of bare forwards, of decodes, then of HTTP requests at concurrency 1, so a machine
    that slows down mid-run slows every side alike. -> the concurrency-1 result of the max_batch_size 1 server."""
    from scalablemap.bench.stats import summarize_ms

    for k in range(rounds):
        f = timer.measure(repeats)
        acc.dec_s += decoder.measure(repeats)
        r = drive(url, sample, "closed", concurrency=1, requests=repeats, warmup=2 if k == 0 else 1)
        acc.fwd_s += f
        acc.http_s += r["latencies_s"]
        acc.per_round.append(
            {
                "forward_p50_ms": float(np.median(f) * 1e3),
                "http_p50_ms": r["latency_ms"].get("p50"),
                "samples_per_s": r["samples_per_s"],
                "server_stages_ms": r.get("server_stages_ms", {}),
            }
        )
        log(
            f"round {k + 1}/{rounds}: model forward p50 {acc.per_round[-1]['forward_p50_ms']:.1f} ms, "
            f"HTTP concurrency 1 p50 {r['latency_ms'].get('p50', float('nan')):.1f} ms"
        )
    per_round = acc.per_round
    stage_names = sorted({k for x in per_round for k in x["server_stages_ms"]})
    res = {
        "mode": "closed",
        "concurrency": 1,
        "ok": len(acc.http_s),
        "latency_ms": summarize_ms(acc.http_s),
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
        + ", ".join(f"{k[:-3]} {v:.1f}" for k, v in res["server_stages_ms"].items())
    )
    return res


def _load_runs(url, name: str, sample, concurrency, requests_per_worker, min_requests, rates, duration, log) -> dict:
    """The closed-loop runs at each concurrency (1 is the rounds' on the max_batch_size 1 server) and, on the
    batched server, the open-loop runs at each rate."""
    res = {}
    for c in concurrency:
        if name == "max_batch_size_1" and c == 1:
            continue
        n = max(min_requests, requests_per_worker * c)
        r = drive(url, sample, "closed", concurrency=c, requests=n, warmup=max(2, c))
        r.pop("latencies_s", None)
        log(
            f"{name:18s} concurrency {c:3d}: p50 {r['latency_ms'].get('p50', float('nan')):8.1f} ms  "
            f"{r['samples_per_s']:6.2f} samples/s  status {r['status']}"
        )
        res[str(c)] = r
    for rate in rates if name == "batched" else ():
        r = drive(url, sample, "open", rate=rate, duration=duration)
        r.pop("latencies_s", None)
        log(
            f"{name:18s} open loop {rate:5.2f}/s: p50 {r['latency_ms'].get('p50', float('nan')):8.1f} "
            f"ms  p99 {r['latency_ms'].get('p99', float('nan')):8.1f} ms"
        )
        res[f"open@{rate}"] = r
    return res


def _serve_summary(results: dict, acc: _Rounds, fwd: dict, concurrency, decode_threads: int) -> dict:
    """overhead_ratio (HTTP p50 at concurrency 1 over the bare forward's), its floor (decoding alone) and the
    batching gain (samples/s of the batched server over the max_batch_size 1 one)."""
    from scalablemap.bench.stats import summarize_ms

    http_c1 = results["max_batch_size_1"].get("1", {}).get("latency_ms", {}).get("p50")
    c_hi = str(8 if 8 in concurrency else max(concurrency))
    sps_b = results.get("batched", {}).get(c_hi, {}).get("samples_per_s")
    sps_1 = results["max_batch_size_1"].get(c_hi, {}).get("samples_per_s")
    dec_s = acc.dec_s
    return {
        "overhead_ratio": (http_c1 / fwd["p50"]) if http_c1 else None,
        "overhead_ratio_per_round": [
            r["http_p50_ms"] / r["forward_p50_ms"] for r in acc.per_round if r.get("http_p50_ms")
        ],
        # decoding + resizing the six JPEGs alone (no HTTP), same rounds: the ratio no server can go below
        "decode_ms": {**summarize_ms(dec_s), "threads": decode_threads} if dec_s else None,
        "overhead_floor_ratio": (1.0 + float(np.median(dec_s)) * 1e3 / fwd["p50"]) if dec_s else None,
        "batching_gain": (sps_b / sps_1) if sps_b and sps_1 else None,
        "batching_gain_concurrency": int(c_hi),
        # samples/s at that concurrency over the bare forward's (1000 / its p50 ms): what the server keeps
        "forward_share": {
            k: (v / (1e3 / fwd["p50"])) if v else None for k, v in (("max_batch_size_1", sps_1), ("batched", sps_b))
        },
    }


def _server_args(preset, checkpoint, device: str, extra: tuple) -> tuple[list[str], str | None]:
    """(`scalablemap serve` arguments, the checkpoint the bare-forward baseline loads: the embedded one for nano)."""
    from scalablemap.model.checkpoint import default_checkpoint_path

    args = ["--device", device, *extra]
    args += ["--preset", preset] if preset else []
    args += ["--checkpoint", checkpoint] if checkpoint else []
    ckpt = checkpoint or (None if preset not in (None, "nano") else default_checkpoint_path())
    return args, str(ckpt) if ckpt else None


def _bench_sample(tmp: Path, cfg, light: bool) -> Path:
    """The request's sample: six 1600x900 JPEGs, or their light upload (the model's input size, JPEG 95)."""
    tmp.mkdir(parents=True, exist_ok=True)
    sample = make_sample(tmp / "sample")
    return write_light_sample(sample, tmp / "light-sample", tuple(cfg.image_size), "jpeg", 95) if light else sample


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
    timer=None,
    light: bool = False,
    log=print,
) -> dict:
    """Run the benchmark; returns the JSON-able result (see the module docstring).

    Args:
        batched_max_batch_size: the batched setting's max_batch_size; None: only the max_batch_size 1 server.
        model_repeats: bare forwards per interleaved round (and HTTP requests per round at concurrency 1).
        rounds: interleaved rounds of (bare forwards, HTTP requests at concurrency 1).
        timer: the bare forward (`cfg`, `measure(n)`; a BackendTimer for another backend); default ForwardTimer.
        light: light uploads (the model's input size, JPEG 95) instead of the six 1600x900 JPEGs.
    """
    from scalablemap.bench.model_bench import ForwardTimer
    from scalablemap.bench.stats import summarize_ms

    tmp = Path(workdir or tempfile.mkdtemp(prefix="smbench-"))
    server_args, ckpt = _server_args(preset, checkpoint, device, extra_server_args)
    timer = timer or ForwardTimer(preset or "nano", device, checkpoint=ckpt)
    sample = _bench_sample(tmp, timer.cfg, light)
    decoder = DecodeTimer(sample, timer.cfg)
    settings = {"max_batch_size_1": 1, **({"batched": batched_max_batch_size} if batched_max_batch_size else {})}
    results, acc = {}, _Rounds()
    for name, mbs in settings.items():
        args = server_args + ["--max-batch-size", str(mbs), "--max-wait-ms", str(max_wait_ms)]
        with Server(args, log_path=tmp / f"server-{name}.log") as srv:
            srv.wait_ready()
            res = {}
            if name == "max_batch_size_1" and 1 in concurrency:
                res["1"] = _interleaved_rounds(srv.url, sample, timer, decoder, rounds, model_repeats, acc, log)
            runs = (requests_per_worker, min_requests, open_loop_rates, open_loop_duration, log)
            res.update(_load_runs(srv.url, name, sample, concurrency, *runs))
        results[name] = res
    fwd = summarize_ms(acc.fwd_s) if acc.fwd_s else summarize_ms(timer.measure(model_repeats))
    return {
        "preset": preset or "nano",
        "checkpoint": ckpt,
        "uploads": "light (the model's input size, JPEG 95)" if light else "six 1600x900 JPEGs",
        "machine": machine_info(device),
        "model_forward_ms": {**fwd, "rounds": rounds, "per_round": model_repeats},
        "settings": {k: {"max_batch_size": v, "max_wait_ms": max_wait_ms} for k, v in settings.items()},
        "results": results,
        **_serve_summary(results, acc, fwd, concurrency, decoder.threads),
    }


# --- light uploads ----------------------------------------------------------------------------------------------
def make_dataset(out_dir: Path, samples: int, seed: int) -> Path:
    """`samples` synthetic long-range samples (1600x900 JPEGs) of `seed`, written by `scalablemap synth`."""
    if not (out_dir / "manifest.jsonl").exists():
        subprocess.run(
            [sys.executable, "-m", "scalablemap.cli", "synth", "--out", str(out_dir), "--samples", str(samples),
             "--seed", str(seed), "--workers", "1"],
            check=True,
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
    return out_dir


def write_light_sample(src: Path, out_dir: Path, upload_size, image_format: str, quality: int) -> Path:
    """The first sample of `src` as the client's light upload would send it (images downscaled to `upload_size`
    (H, W), intrinsics scaled), written as a one-sample dataset folder for the load generator."""
    from scalablemap.client import downscale_image, scaled_calibration
    from scalablemap.formats.manifest import read_manifest, write_manifest

    out_dir.mkdir(parents=True, exist_ok=True)
    _, sample = next(read_manifest(src / "manifest.jsonl"))
    images, scales = {}, {}
    for cam, rel in sample.images.items():
        light = downscale_image(src / rel, upload_size, image_format=image_format, quality=quality, name=cam)
        name = f"{cam}.{'png' if light.content_type == 'image/png' else 'jpg'}"
        (out_dir / name).write_bytes(light.data)
        images[cam], scales[cam] = name, light.scale
    calib = scaled_calibration(sample.calibration(), scales)
    doc = sample.model_dump(mode="json")
    doc.update(images=images, cameras=calib.model_dump(mode="json")["cameras"], vectors=None, drivable_mask=None)
    write_manifest(out_dir / "manifest.jsonl", [doc])
    return out_dir


def _chamfer_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(Ka, n, 2), (Kb, n, 2) resampled polylines -> (Ka, Kb) symmetric chamfer distances, metres: the mean of the
    two directed mean nearest-point distances (the evaluation's definition; the bench may not import it)."""
    d = np.linalg.norm(A[:, None, :, None, :] - B[None, :, None, :, :], axis=-1)  # (Ka, Kb, n, n)
    return 0.5 * (d.min(axis=3).mean(axis=2) + d.min(axis=2).mean(axis=2))


MATCH_MAX_M = 1.5
"""Two elements farther apart than this (chamfer, metres: the evaluation's loosest threshold) are not a match."""


def _match_distance(a: list, b: list, max_m: float = MATCH_MAX_M) -> tuple[list[float], int]:
    """Greedy one-to-one matching of two element lists, per class, by chamfer distance (metres, 100 points per
    element, resampled by arc length as the evaluation does), pairs at most `max_m` apart: the matched distances
    and the number of elements left unmatched (both sides)."""
    from scalablemap.geometry import resample_polylines

    dists: list[float] = []
    unmatched = 0
    for cat in {e.category for e in a} | {e.category for e in b}:
        pa = [np.asarray(e.points, dtype=np.float64) for e in a if e.category == cat]
        pb = [np.asarray(e.points, dtype=np.float64) for e in b if e.category == cat]
        if not pa or not pb:
            unmatched += len(pa) + len(pb)
            continue
        D = _chamfer_matrix(resample_polylines(pa, 100), resample_polylines(pb, 100))
        used_a, used_b = set(), set()
        for flat in np.argsort(D, axis=None):
            i, j = np.unravel_index(flat, D.shape)
            if D[i, j] > max_m:
                break
            if i in used_a or j in used_b:
                continue
            used_a.add(i)
            used_b.add(j)
            dists.append(float(D[i, j]))
        unmatched += len(pa) + len(pb) - 2 * len(used_a)
    return dists, unmatched


def _evaluate(data: Path, preds: dict, path: Path) -> dict:
    """The MapTR-protocol metrics of `preds` {sample_id: elements} on the dataset `data`, by `scalablemap eval
    --predictions` in a subprocess (the evaluation is a layer the benchmarks do not import)."""
    with path.open("w", encoding="utf-8") as f:
        for sid, els in preds.items():
            f.write(json.dumps({"sample_id": sid, "elements": [e.model_dump() for e in els]}) + "\n")
    out = path.with_suffix(".metrics.json")
    cmd = [sys.executable, "-m", "scalablemap.cli", "eval", "--data", str(data), "--predictions", str(path)]
    subprocess.run([*cmd, "--json", str(out)], check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def in_request_ratio(rounds: list[dict], name: str) -> float | None:
    """Median over the rounds of HTTP p50 / the server's own inference_ms (X-Timing) of the same requests: the
    overhead without the bare forward of another process, which a loaded machine slows by another amount."""
    r = [
        x[f"{name}_http_p50_ms"] / x[f"{name}_server_stages_ms"]["inference_ms"]
        for x in rounds
        if x.get(f"{name}_http_p50_ms") and x.get(f"{name}_server_stages_ms", {}).get("inference_ms")
    ]
    return float(np.median(r)) if r else None


def _predict_every_sample(url: str, data: Path, image_format: str, quality: int, per_path: dict):
    """Every sample of `data` through a full-resolution and a light-upload client (a warm-up call first each),
    recording upload bytes, server decode times and elements into `per_path`; -> the light upload size (H, W)."""
    from scalablemap.client import MapClient
    from scalablemap.formats.manifest import read_manifest

    sizes: list[int] = []

    def hook(request):
        if request.url.path.endswith("/v1/predict"):
            n = request.headers.get("content-length")
            sizes.append(int(n) if n else len(request.read()))

    with (
        httpx.Client(event_hooks={"request": [hook]}, timeout=120.0) as http,
        MapClient(url, http_client=http) as full,
        MapClient(url, http_client=http, light_uploads=True, light_image_format=image_format,
                  light_jpeg_quality=quality) as light,
    ):  # fmt: skip
        for _, sample in read_manifest(data / "manifest.jsonl"):
            imgs = {cam: data / rel for cam, rel in sample.images.items()}
            for name, client in (("full", full), ("light", light)):
                for _k in range(2 if not per_path[name]["preds"] else 1):  # a warm-up call first
                    sizes.clear()
                    pred = client.predict(imgs, sample.calibration())
                per_path[name]["bytes"].append(sizes[-1])
                per_path[name]["decode_ms"].append(pred.timings.get("decode_ms", float("nan")))
                per_path[name]["preds"][sample.sample_id] = pred.elements
        return light.upload_size


def _light_rounds(url: str, timer, dirs: dict, rounds: int, repeats: int, log):
    """Interleaved rounds of bare forwards and HTTP requests at concurrency 1 on one full and one light sample
    -> (forward seconds, {path: HTTP seconds}, per-round rows)."""
    fwd_s: list[float] = timer.measure(repeats) if rounds < 1 else []
    http_s: dict = {"full": [], "light": []}
    per_round = []
    for k in range(rounds):
        f = timer.measure(repeats)
        fwd_s += f
        row = {"forward_p50_ms": float(np.median(f) * 1e3)}
        for name, d in dirs.items():
            r = drive(url, d, "closed", concurrency=1, requests=repeats, warmup=2 if k == 0 else 1)
            http_s[name] += r["latencies_s"]
            row[f"{name}_http_p50_ms"] = r["latency_ms"].get("p50")
            row[f"{name}_server_stages_ms"] = r.get("server_stages_ms", {})
        per_round.append(row)
        log(
            f"round {k + 1}/{rounds}: forward p50 {row['forward_p50_ms']:.1f} ms, HTTP c1 p50 full "
            f"{row['full_http_p50_ms']:.1f} ms, light {row['light_http_p50_ms']:.1f} ms"
        )
    return fwd_s, http_s, per_round


def _agreement(per_path: dict, thr: float) -> dict:
    """How close the light path's elements are to the full path's (chamfer metres), at a score threshold."""
    dists, unmatched, total = [], 0, 0
    for sid, full_els in per_path["full"]["preds"].items():
        fe = [e for e in full_els if e.score >= thr]
        le = [e for e in per_path["light"]["preds"][sid] if e.score >= thr]
        dd, un = _match_distance(fe, le)
        dists += dd
        unmatched += un
        total += len(fe) + len(le)
    return {
        "score_threshold": thr,
        "matched_elements": len(dists),
        "mean_chamfer_m": float(np.mean(dists)) if dists else None,
        "median_chamfer_m": float(np.median(dists)) if dists else None,
        "p90_chamfer_m": float(np.percentile(dists, 90)) if dists else None,
        "unmatched_fraction": unmatched / total if total else None,
    }


def _path_result(data: Path, d: dict, http_s: list, fwd: dict, per_round: list, name: str, tmp: Path) -> dict:
    """One path's figures: upload bytes, server decode, HTTP latency and overhead ratio, held-out mAP."""
    from scalablemap.bench.stats import summarize_ms

    lat = summarize_ms(http_s) if http_s else {"p50": float("nan")}
    ev = _evaluate(data, d["preds"], tmp / f"predictions-{name}.jsonl")
    return {
        "upload_bytes_per_sample": float(np.median(d["bytes"])),
        "decode_ms_p50": float(np.nanmedian(d["decode_ms"])),
        "http_c1_ms": lat,
        "overhead_ratio": lat["p50"] / fwd["p50"],
        "http_over_server_inference": in_request_ratio(per_round, name),
        "mAP": ev["mAP"],
        "AP": {c: v["mean"] for c, v in ev["AP"].items()},
    }


def bench_light(
    preset: str | None = None,
    checkpoint: str | None = None,
    samples: int = 20,
    seed: int = 515151,
    image_format: str = "jpeg",
    quality: int = 95,
    model_repeats: int = 8,
    rounds: int = 6,
    workdir: str | None = None,
    device: str = "cpu",
    extra_server_args: tuple = (),
    log=print,
) -> dict:
    """Light uploads against full-resolution ones, in one run (see the module docstring)."""
    from scalablemap.bench.model_bench import ForwardTimer
    from scalablemap.bench.stats import summarize_ms

    tmp = Path(workdir or tempfile.mkdtemp(prefix="smbench-light-"))
    tmp.mkdir(parents=True, exist_ok=True)
    data = make_dataset(tmp / f"heldout-{seed}-{samples}", samples, seed)
    server_args, ckpt = _server_args(preset, checkpoint, device, (*extra_server_args, "--max-batch-size", "1"))
    timer = ForwardTimer(preset or "nano", device, checkpoint=ckpt)
    per_path: dict = {k: {"bytes": [], "decode_ms": [], "preds": {}} for k in ("full", "light")}
    with Server(server_args, log_path=tmp / "server-light.log") as srv:
        srv.wait_ready()
        upload_size = _predict_every_sample(srv.url, data, image_format, quality, per_path)
        if upload_size is None:
            raise RuntimeError("the server's GET /v1/model has no input_size: light uploads cannot be measured")
        log(f"light uploads at {upload_size[1]}x{upload_size[0]} ({image_format}, quality {quality})")
        # overhead ratio of each path: the load generator on one sample of each, interleaved with the bare forward
        dirs = {
            "full": make_sample(tmp / "sample"),
            "light": write_light_sample(data, tmp / "light-sample", upload_size, image_format, quality),
        }
        fwd_s, http_s, per_round = _light_rounds(srv.url, timer, dirs, rounds, model_repeats, log)
    fwd = summarize_ms(fwd_s)
    out: dict = {
        "preset": preset or "nano",
        "checkpoint": ckpt,
        "machine": machine_info(device),
        "samples": samples,
        "seed": seed,
        "upload_size": {"height": upload_size[0], "width": upload_size[1]},
        "image_format": image_format,
        "jpeg_quality": quality if image_format == "jpeg" else None,
        "model_forward_ms": fwd,
        "rounds": per_round,
    }
    for name in ("full", "light"):
        out[name] = _path_result(data, per_path[name], http_s[name], fwd, per_round, name, tmp)
    out["agreement"], out["agreement_score_0.3"] = _agreement(per_path, 0.0), _agreement(per_path, 0.3)
    full, light = out["full"], out["light"]
    out["ratios"] = {
        "upload_bytes_light_over_full": light["upload_bytes_per_sample"] / full["upload_bytes_per_sample"],
        "decode_ms_light_over_full": light["decode_ms_p50"] / full["decode_ms_p50"],
        "http_c1_p50_light_over_full": light["http_c1_ms"]["p50"] / full["http_c1_ms"]["p50"],
    }
    out["overhead_ratio"] = light["overhead_ratio"]
    return out
