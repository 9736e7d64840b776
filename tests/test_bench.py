"""Benchmark tooling: per-stage model timing and the latency-vs-throughput plot (no timing assertions)."""

import json

import numpy as np
import pytest


def test_bench_model_reports_every_stage():
    from scalablemap.bench.model_bench import STAGES, bench_model, format_table

    r = bench_model("nano", batch_size=2, device="cpu", repeats=2, warmup=1)
    assert set(r["stages_ms"]) == set(STAGES)
    assert all(v > 0 for v in r["stages_ms"].values())
    assert r["batch_size"] == 2 and r["preset"] == "nano"
    assert r["samples_per_s"] == pytest.approx(2 / (r["latency_ms"]["p50"] / 1e3))
    # the stage medians add up to about the total (each repeat's total is the sum of its stages)
    assert sum(r["stages_ms"].values()) == pytest.approx(r["latency_ms"]["p50"], rel=0.5)
    assert r["peak_memory_mb"] > 0 and r["machine"]["cpu_count"] >= 1
    table = format_table([r])
    assert "nano" in table and "backbone" in table


def _fake_serve(path, scale):
    def run(c, sps, p50):
        return {
            "ok": 10,
            "errors": 0,
            "status": {"200": 10},
            "samples_per_s": sps,
            "latency_ms": {"p50": p50, "p95": p50 * 1.2, "p99": p50 * 1.5},
        }

    doc = {
        "preset": "nano",
        "machine": {"cpu": "test cpu", "device": "cpu"},
        "results": {
            "max_batch_size_1": {"1": run(1, 5 * scale, 200), "8": run(8, 6 * scale, 1300)},
            "batched": {"1": run(1, 5 * scale, 205), "8": run(8, 6.5 * scale, 1200), "open@3.0": run(0, 3.0, 260)},
        },
        "overhead_ratio": 1.05,
        "batching_gain": 1.08,
    }
    path.write_text(json.dumps(doc))
    return path


def test_plot_serve_draws_every_setting(tmp_path):
    from PIL import Image

    from scalablemap.bench.plot import plot_serve

    a = _fake_serve(tmp_path / "a.json", 1.0)
    b = _fake_serve(tmp_path / "b.json", 2.0)
    out = plot_serve([a, b], tmp_path / "p.png")
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape[0] > 300 and img.shape[1] > 500
    # four coloured series (2 files x 2 settings): the default cycle's blue, orange, green and red all appear
    for rgb in [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]:
        assert (np.abs(img - np.array(rgb)).sum(axis=2) < 40).sum() > 50, rgb


def test_bench_plot_cli(tmp_path):
    from scalablemap.cli import main

    a = _fake_serve(tmp_path / "a.json", 1.0)
    assert main(["bench", "plot", str(a), "--out", str(tmp_path / "x.png")]) == 0
    assert (tmp_path / "x.png").stat().st_size > 5000


def test_bench_serve_interleaves_forward_and_http_rounds(monkeypatch, tmp_path):
    """overhead_ratio pools the medians of interleaved rounds (forward block, then HTTP block, repeated), so a
    machine that slows down mid-run slows both sides; batching_gain compares concurrency 8 of the two servers."""
    from scalablemap.bench import model_bench, serve_bench

    calls = []
    speed = {"factor": 1.0}

    class FakeTimer:
        cfg = None

        def __init__(self, *a, **k):
            pass

        def measure(self, n):
            calls.append(("forward", n))
            speed["factor"] *= 1.5  # the machine gets slower as the run goes on
            return [0.100 * speed["factor"]] * n

    class FakeServer:
        def __init__(self, args, **kw):
            self.mbs = int(args[args.index("--max-batch-size") + 1])
            self.url = f"http://fake/{self.mbs}"

        def wait_ready(self):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

    def fake_drive(url, sample, mode, concurrency=1, requests=20, warmup=2, **kw):
        calls.append(("http", url, concurrency, requests))
        lat = 0.110 * speed["factor"]
        sps = {("1", 8): 7.0, ("8", 8): 7.7}.get((url.rsplit("/", 1)[1], concurrency), 1 / lat)
        return {
            "mode": mode,
            "concurrency": concurrency,
            "ok": requests,
            "errors": 0,
            "status": {"200": requests},
            "samples_per_s": sps,
            "latency_ms": {"p50": lat * 1e3},
            "latencies_s": [lat] * requests,
            "server_stages_ms": {"decode_ms": 10.0 * speed["factor"], "inference_ms": 95.0},
        }

    class FakeDecoder:
        threads = 2

        def __init__(self, *a, **k):
            pass

        def measure(self, n):
            calls.append(("decode", n))
            return [0.012 * speed["factor"]] * n

    monkeypatch.setattr(model_bench, "ForwardTimer", FakeTimer)
    monkeypatch.setattr(serve_bench, "DecodeTimer", FakeDecoder)
    monkeypatch.setattr(serve_bench, "Server", FakeServer)
    monkeypatch.setattr(serve_bench, "drive", fake_drive)
    monkeypatch.setattr(serve_bench, "make_sample", lambda d: d)
    out = serve_bench.bench_serve(
        "nano",
        checkpoint="x.safetensors",
        concurrency=(1, 8),
        model_repeats=4,
        rounds=3,
        workdir=str(tmp_path),
        log=lambda *a: None,
    )
    kinds = [c[0] for c in calls]
    assert kinds[:9] == ["forward", "decode", "http"] * 3
    assert all(c[2] == 1 and c[1].endswith("/1") for c in calls[:9] if c[0] == "http")
    # each HTTP block runs right after its forward block at the same machine speed: 110 / 100 in every round
    assert out["overhead_ratio"] == pytest.approx(1.1)
    assert out["overhead_ratio_per_round"] == pytest.approx([1.1] * 3)
    assert out["model_forward_ms"]["n"] == 12 and out["results"]["max_batch_size_1"]["1"]["ok"] == 12
    assert out["decode_ms"]["n"] == 12 and out["overhead_floor_ratio"] == pytest.approx(1.12)
    assert out["batching_gain"] == pytest.approx(7.7 / 7.0)
    assert "latencies_s" not in out["results"]["batched"]["8"]
    assert out["results"]["max_batch_size_1"]["1"]["server_stages_ms"] == pytest.approx(
        {"decode_ms": 22.5, "inference_ms": 95.0}
    )  # median of 15, 22.5, 33.75


def test_loadgen_reads_the_server_stage_timings():
    from scalablemap.bench.loadgen import _Recorder, _stages

    assert _stages('{"parse_ms": 1.5, "decode_ms": 9, "batch_size": 1}') == {"parse_ms": 1.5, "decode_ms": 9.0}
    assert _stages(None) == {} and _stages("not json") == {}
    rec = _Recorder()
    rec.add(0.1, 200, '{"decode_ms": 9}')
    rec.add(0.2, 503, '{"decode_ms": 99}')  # failures count as errors, their timings are not pooled
    assert rec.stages == {"decode_ms": [9.0]} and rec.errors == 1 and rec.lat == [0.1]


def test_decode_timer_does_the_servers_image_work(tmp_path):
    """The floor measurement decodes real 1600x900 JPEGs at reduced scale into a full network input."""
    from scalablemap.bench.serve_bench import DecodeTimer, make_sample
    from scalablemap.model.config import get_preset

    cfg = get_preset("nano")
    d = DecodeTimer(make_sample(tmp_path / "s"), cfg, threads=2)
    ts = d.measure(2)
    assert len(ts) == 2 and all(t > 0 for t in ts) and d.threads == 2
    b = d._builder(cfg)
    for i in range(6):
        d._one(b, i)
    assert b.source_sizes == [(1600, 900)] * 6 and b.image_sizes == [(400, 225)] * 6  # decoded at 1/4 scale
    assert float(np.abs(b.buffer).mean()) > 0.1  # real pixels landed in the input


def test_gpu_run_table_reads_the_runs_that_finished(tmp_path):
    """bench/gpu.sh's closing table (scalablemap.bench.summary): a line per model run and batch size, a line per
    HTTP setting and concurrency, the ratios; a run whose JSON is missing (failed, timed out) is left out."""
    import json

    from scalablemap.bench.summary import gpu_table

    rows = [{"batch_size": b, "latency_ms": {"p50": 10.0 * b}, "samples_per_s": 100.0 / b} for b in (1, 8)]
    (tmp_path / "model_fp32.json").write_text(json.dumps({"results": rows}))
    serve = {
        "results": {"batched": {"1": {"latency_ms": {"p50": 12.5}, "samples_per_s": 80.0}}},
        "overhead_ratio": 1.25,
        "batching_gain": 3.5,
    }
    (tmp_path / "serve_bf16.json").write_text(json.dumps(serve))
    lines = gpu_table(tmp_path).splitlines()
    assert lines[1].split() == ["model_fp32", "1", "10.00", "100.0"]
    assert lines[2].split() == ["model_fp32", "8", "80.00", "12.5"]
    assert lines[3].split() == ["http", "batched", "c=1", "12.50", "80.0"]
    assert lines[4] == "overhead_ratio 1.25 batching_gain 3.5" and len(lines) == 5
    assert not any("model_bf16" in line for line in lines)


def test_bench_light_puts_each_path_through_the_same_rounds(monkeypatch, tmp_path):
    """bench serve --light: both paths predict every sample, then interleaved rounds of bare forwards and HTTP
    requests on one full and one light sample; the ratios compare the light path with the full one."""
    from types import SimpleNamespace

    from scalablemap.bench import model_bench, serve_bench

    calls = []

    class FakeTimer:
        cfg = None

        def __init__(self, *a, **k):
            pass

        def measure(self, n):
            calls.append("forward")
            return [0.100] * n

    class FakeServer:
        url = "http://fake"

        def __init__(self, args, **kw):
            assert args[args.index("--max-batch-size") + 1] == "1"

        def wait_ready(self):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

    def fake_predict_every_sample(url, data, image_format, quality, per_path):
        for name, nbytes in (("full", 1000.0), ("light", 100.0)):
            el = SimpleNamespace(score=0.9, name=name)
            per_path[name].update(bytes=[nbytes], decode_ms=[nbytes / 100], preds={"s0": [el]})
        return (216, 384)

    def fake_drive(url, sample, mode, concurrency=1, requests=20, warmup=2, **kw):
        calls.append(f"http {sample.name}")
        lat = 0.150 if sample.name == "sample" else 0.120
        return {
            "latencies_s": [lat] * requests,
            "latency_ms": {"p50": lat * 1e3},
            "server_stages_ms": {"inference_ms": 100.0},
        }

    monkeypatch.setattr(model_bench, "ForwardTimer", FakeTimer)
    monkeypatch.setattr(serve_bench, "Server", FakeServer)
    monkeypatch.setattr(serve_bench, "drive", fake_drive)
    monkeypatch.setattr(serve_bench, "make_dataset", lambda d, n, s: d)
    monkeypatch.setattr(serve_bench, "make_sample", lambda d: d)
    monkeypatch.setattr(serve_bench, "write_light_sample", lambda src, d, size, fmt, q: d)
    monkeypatch.setattr(serve_bench, "_predict_every_sample", fake_predict_every_sample)
    monkeypatch.setattr(
        serve_bench, "_evaluate", lambda data, preds, path: {"mAP": 0.5, "AP": {"divider": {"mean": 0.4}}}
    )
    monkeypatch.setattr(serve_bench, "_match_distance", lambda a, b: ([0.25] * len(a), 0))
    out = serve_bench.bench_light(
        "nano", "x.safetensors", model_repeats=3, rounds=2, workdir=str(tmp_path), log=lambda *a: None
    )
    assert calls == ["forward", "http sample", "http light-sample"] * 2
    assert out["upload_size"] == {"height": 216, "width": 384} and len(out["rounds"]) == 2
    assert out["full"]["overhead_ratio"] == pytest.approx(1.5) and out["light"]["overhead_ratio"] == pytest.approx(1.2)
    assert out["overhead_ratio"] == out["light"]["overhead_ratio"]
    assert out["ratios"]["upload_bytes_light_over_full"] == pytest.approx(0.1)
    assert out["ratios"]["http_c1_p50_light_over_full"] == pytest.approx(0.8)
    assert out["light"]["http_over_server_inference"] == pytest.approx(1.2)
    assert out["agreement"]["matched_elements"] == 1 and out["agreement"]["mean_chamfer_m"] == pytest.approx(0.25)
    assert out["agreement_score_0.3"]["score_threshold"] == 0.3 and out["light"]["mAP"] == 0.5


def test_backend_summary_ratios_and_table():
    from scalablemap.bench.backend_bench import cpu_peak, format_backends, parse_backends, summarize_backends

    assert parse_backends("onnxruntime,torch,onnxruntime") == ["torch", "onnxruntime"]  # torch first, once
    with pytest.raises(ValueError, match="tensorflow"):
        parse_backends("torch,tensorflow")
    per_round = {"torch": [[0.2, 0.2], [0.4, 0.4]], "onnxruntime": [[0.1, 0.1], [0.1, 0.1]]}
    r = summarize_backends(per_round)
    assert r["torch"]["speedup_vs_torch"] == 1.0
    assert r["onnxruntime"]["speedup_vs_torch"] == pytest.approx(3.0)  # median 0.3 / 0.1
    assert r["onnxruntime"]["speedup_per_round"] == pytest.approx([2.0, 4.0])
    assert r["onnxruntime"]["samples_per_s"] == pytest.approx(10.0)
    peak = cpu_peak(5.3e9, 2, r, flop_per_cycle=32)
    if peak["peak_gflops"] is not None:  # a machine with /proc/cpuinfo
        assert peak["peak_gflops"] == pytest.approx(2 * peak["clock_ghz"] * 32)
        assert peak["fraction_of_peak"]["onnxruntime"] == pytest.approx(53.0 / peak["peak_gflops"])
    out = {"backends": r, "cpu_peak": peak}
    assert "onnxruntime" in format_backends(out) and "5.30 GFLOP" in format_backends(out)


def test_bench_backends_tiny_run(tmp_path):
    pytest.importorskip("onnxruntime")
    from scalablemap.bench.backend_bench import bench_backends, format_backends

    out = bench_backends(
        "nano", ["onnxruntime"], rounds=1, repeats=1, warmup=0, threads=1, workdir=str(tmp_path), log=lambda m: None
    )
    assert list(out["backends"]) == ["torch", "onnxruntime"] and out["fastest"] in out["backends"]
    t, o = out["backends"]["torch"], out["backends"]["onnxruntime"]
    assert t["speedup_vs_torch"] == 1.0 and t["speedup_per_round"] == [1.0]
    assert o["speedup_vs_torch"] == pytest.approx(t["forward_ms"]["p50"] / o["forward_ms"]["p50"])
    assert o["version"] and (tmp_path / "nano.onnx").is_file()
    for r in out["backends"].values():
        mem = r["peak_memory"]
        assert "error" not in mem, mem
        assert mem["peak_rss_mb"] >= mem["after_imports_mb"] > 0 and mem["backend_mb"] > 0
    assert out["cpu_peak"]["forward_gflop"] == pytest.approx(5.3, abs=0.1)  # issue 23's figure for nano
    assert out["threads"] == 1 and "onnxruntime" in format_backends(out)


def test_drain_rate_runs_the_streams_side_by_side_with_their_own_threads():
    import threading

    torch = pytest.importorskip("torch")
    from scalablemap.bench.backend_bench import drain_rate

    both = threading.Barrier(2, timeout=10)  # each stream's first call waits for the other's: they run at once
    seen: dict[str, list[int]] = {}

    def forward():
        name = threading.current_thread().name
        if name not in seen:
            seen[name] = []
            both.wait()
        seen[name].append(torch.get_num_threads())

    assert drain_rate(forward, streams=2, threads_each=1, seconds=0.2) > 0
    assert sorted(seen) == ["stream-0", "stream-1"] and {t for ts in seen.values() for t in ts} == {1}


def test_bench_backends_streams_ratios(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from scalablemap.bench.backend_bench import bench_backends, format_backends

    out = bench_backends(
        "nano", ["onnxruntime"], rounds=1, repeats=1, warmup=0, threads=2, workdir=str(tmp_path), memory=False,
        streams=2, stream_seconds=0.5, log=lambda m: None,
    )  # fmt: skip
    st = out["streams"]
    assert (st["streams"], st["threads_each"]) == (2, 1) and list(st["backends"]) == ["torch", "onnxruntime"]
    t, o = st["backends"]["torch"], st["backends"]["onnxruntime"]
    assert t["vs_torch_same_streams"] == 1.0 and o["samples_per_s"] > 0
    assert t["vs_torch_one_stream"] == pytest.approx(t["samples_per_s"] / out["backends"]["torch"]["samples_per_s"])
    assert "2 streams of 1 thread(s)" in format_backends(out) and torch.get_num_threads() == 2


def test_http_overhead_uses_the_backends_own_forward(monkeypatch):
    from scalablemap.bench import backend_bench, serve_bench

    seen = {}

    def fake_bench_serve(preset, checkpoint, **kw):
        seen.update(kw)
        c1 = {"latency_ms": {"p50": 60.0}, "server_stages_ms": {"decode_ms": 5.0}}
        return {
            "overhead_ratio": 1.2,
            "overhead_ratio_per_round": [1.2],
            "results": {"max_batch_size_1": {"1": c1}},
            "model_forward_ms": {"p50": 50.0},
            "decode_ms": {"p50": 4.0},
            "uploads": "light",
        }

    monkeypatch.setattr(serve_bench, "bench_serve", fake_bench_serve)
    timer = backend_bench.BackendTimer("openvino", lambda: None, cfg=None, version="x", warmup=0)
    h = backend_bench.http_overhead(timer, "nano", None, rounds=2, repeats=3, workdir=None, log=lambda m: None)
    assert seen["timer"] is timer and seen["extra_server_args"] == ("--backend", "openvino")
    assert seen["concurrency"] == (1,) and seen["batched_max_batch_size"] is None and seen["light"] is True
    assert h["overhead_ratio"] == 1.2 and h["http_minus_forward_ms"] == pytest.approx(10.0)


def test_bench_serve_cli_runs_servers_and_baseline_on_one_backend(monkeypatch, tmp_path):
    """`bench serve --backend openvino --uploads light`: the servers get --backend, the bare forward is that
    backend's (not torch eager), every request is a light upload; the default stays torch with full uploads."""
    import argparse

    from scalablemap.bench import backend_bench, serve_bench
    from scalablemap.bench.cli import add_arguments, main

    calls = []
    fake = {"preset": "nano", "overhead_ratio": 1.1, "batching_gain": 1.0, "forward_share": {}}
    monkeypatch.setattr(serve_bench, "bench_serve", lambda *a, **kw: calls.append(kw) or dict(fake))
    monkeypatch.setattr(backend_bench, "export_for_engines", lambda preset, ckpt, work: work / f"{preset}.onnx")
    built = []
    monkeypatch.setattr(backend_bench, "build_timer", lambda name, *a: built.append((name, a)) or f"timer-{name}")
    p = argparse.ArgumentParser()
    add_arguments(p)
    out = tmp_path / "o.json"
    argv = ["serve", "--backend", "openvino", "--uploads", "light", "--workdir", str(tmp_path), "--json", str(out)]
    assert main(p.parse_args(argv)) == 0
    kw = calls[-1]
    assert kw["timer"] == "timer-openvino" and kw["light"] is True
    assert kw["extra_server_args"][:2] == ("--backend", "openvino")
    assert built[0][0] == "openvino" and built[0][1][2] == tmp_path / "nano.onnx"
    assert json.loads(out.read_text())["backend"] == "openvino"
    assert main(p.parse_args(["serve"])) == 0
    assert calls[-1]["timer"] is None and calls[-1]["light"] is False and calls[-1]["extra_server_args"] == ()


def test_bench_model_backend_usage_errors(capsys):
    import argparse

    from scalablemap.bench.cli import add_arguments, main

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert main(p.parse_args(["model", "--backend", "torch,tpu"])) == 2
    assert "tpu" in capsys.readouterr().err
    assert main(p.parse_args(["model", "--backend", "torch", "--preset", "nano", "--preset", "paper-r50-long"])) == 2
    assert "one preset" in capsys.readouterr().err


def test_gpu_table_shows_exported_runs_and_their_skips(tmp_path):
    from scalablemap.bench.summary import gpu_table

    runs = {"ort_cuda_fp32": {"p50_ms": 20.0}, "trtexec_fp16": {"skipped": "trtexec is not on PATH"}}
    (tmp_path / "exported.json").write_text(json.dumps({"runs": runs}))
    lines = gpu_table(tmp_path).splitlines()
    assert lines[1].split() == ["exported", "ort_cuda_fp32", "1", "20.00", "50.0"]
    assert lines[2].endswith("skipped: trtexec is not on PATH") and len(lines) == 3
