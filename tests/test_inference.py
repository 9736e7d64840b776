"""Predictor fast paths against their references: batched == sequential execution, reduced-precision autocast
close to float32, thresholds and caps applied per request."""

import numpy as np
import pytest
import torch

from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig
from scalablemap.schema import Calibration


def tiny_predictor(batch_mode="sequential", dtype="float32"):
    from scalablemap.model.config import get_preset
    from scalablemap.model.inference import Predictor
    from scalablemap.model.network import build_model

    cfg = get_preset("nano").replace(
        name="tiny-infer",
        image_size=(64, 128),
        crop_top=16,
        bev_size=(16, 8),
        embed_dims=32,
        ffn_dims=64,
        mlp_topview=16,
        num_instances=6,
        backbone_width=8,
    )
    torch.manual_seed(0)
    model, _, post = build_model(cfg)
    return Predictor(cfg, model, "cpu", None, post, batch_mode=batch_mode, dtype=dtype)


def samples(n):
    rig = nuscenes_rig()
    calib = Calibration.model_validate({"cameras": rig["cameras"]})
    rng = np.random.default_rng(0)
    return [
        (
            [rng.integers(0, 255, (90, 160, 3), dtype=np.uint8) for _ in CAMERA_ORDER],
            calib,
            [tuple(rig["image_size"])] * 6,
        )
        for _ in range(n)
    ]


def _flat(elements):
    return [(e["category"], e["query_id"], e["score"], np.asarray(e["points"])) for e in elements]


def test_batched_equals_sequential():
    seq = tiny_predictor("sequential")
    bat = tiny_predictor("batched")
    bat.model.load_state_dict(seq.model.state_dict())
    batch = samples(3)
    a = seq.predict(batch, score_threshold=0.0, max_elements=10)
    b = bat.predict(batch, score_threshold=0.0, max_elements=10)
    assert len(a) == len(b) == 3
    for ea, eb in zip(a, b):
        assert len(ea) == len(eb) == 10
        for (ca, qa, sa, pa), (cb, qb, sb, pb) in zip(_flat(ea), _flat(eb)):
            assert (ca, qa) == (cb, qb)
            assert sa == pytest.approx(sb, abs=1e-5)
            np.testing.assert_allclose(pa, pb, atol=1e-4)


def test_per_request_threshold_and_cap():
    p = tiny_predictor()
    batch = samples(2)
    full = p.predict(batch, score_threshold=0.0, max_elements=18)
    capped = p.predict(batch, score_threshold=[0.0, None], max_elements=[3, 18])
    assert _flat(capped[0])[0][:3] == _flat(full[0])[0][:3]
    assert len(capped[0]) == 3
    thr = p.cfg.score_threshold
    assert [e["query_id"] for e in capped[1]] == [e["query_id"] for e in full[1] if e["score"] > thr]
    scores = [e["score"] for e in full[0]]
    assert scores == sorted(scores, reverse=True)


def test_bfloat16_autocast_close_to_float32():
    ref = tiny_predictor(dtype="float32")
    low = tiny_predictor(dtype="bfloat16")
    low.model.load_state_dict(ref.model.state_dict())
    batch = samples(1)
    a = ref.predict(batch, score_threshold=0.0, max_elements=18)[0]
    b = low.predict(batch, score_threshold=0.0, max_elements=18)[0]
    sa = {(e["category"], e["query_id"]): e for e in a}
    sb = {(e["category"], e["query_id"]): e for e in b}
    common = set(sa) & set(sb)
    assert len(common) >= 12  # the ranking may swap a few near-ties
    for k in common:
        assert isinstance(sb[k]["score"], float)
        assert sb[k]["score"] == pytest.approx(sa[k]["score"], abs=0.05)
        np.testing.assert_allclose(np.asarray(sb[k]["points"]), np.asarray(sa[k]["points"]), atol=1.5)
    assert low.info()["dtype"] == "bfloat16"


def test_unknown_dtype_rejected():
    with pytest.raises(ValueError, match="dtype"):
        tiny_predictor(dtype="int8")


def test_service_input_path_gives_the_reference_predictions():
    """begin_prepare (the service's per-camera NumPy path) vs prepare (the PyTorch reference): same elements,
    scores and points up to float rounding."""
    p = tiny_predictor()
    for images, calib, sizes in samples(2):
        b = p.begin_prepare()
        for i in reversed(range(len(images))):
            b.add(i, images[i], sizes[i])
        fast = p.run([b.finish(calib)], score_threshold=0.0, max_elements=100)[0]
        ref = p.run([p.prepare(images, calib, sizes)], score_threshold=0.0, max_elements=100)[0]
        assert len(fast) == len(ref) > 0
        for (c1, q1, s1, p1), (c2, q2, s2, p2) in zip(_flat(fast), _flat(ref)):
            assert (c1, q1) == (c2, q2)
            assert abs(s1 - s2) < 1e-4
            np.testing.assert_allclose(p1, p2, atol=1e-3)


class _ThreadsSeen:
    """A torch engine that records this thread's torch threads at each forward; `gate` makes two forwards meet."""

    name = "torch"

    def __init__(self, engine, gate=None):
        self.engine, self.gate, self.seen = engine, gate, []
        self.version = engine.version

    def forward(self, imgs, ego2img):
        self.seen.append(torch.get_num_threads())
        if self.gate is not None:
            self.gate.wait()
        return self.engine.forward(imgs, ego2img)


def test_elastic_streams_give_a_lone_forward_every_thread_and_two_forwards_half_each():
    import threading
    from concurrent.futures import ThreadPoolExecutor

    p = tiny_predictor()
    prepared = [p.prepare(*s) for s in samples(2)]
    ref = p.run(prepared)
    p.set_streams(2, shared_threads=2)
    p.engine = _ThreadsSeen(p.engine)
    assert p.run(prepared[:1]) == ref[:1] and p.engine.seen == [2]  # alone: both threads
    p.engine = _ThreadsSeen(p.engine.engine, gate=threading.Barrier(2, timeout=10))
    with ThreadPoolExecutor(2) as pool:
        both = list(pool.map(lambda x: p.run([x])[0], prepared))
    assert both == ref and sorted(p.engine.seen) == [1, 2]  # the one that started beside the other: one thread
    info = p.info()
    assert info["inference_streams"] == 2 and info["inference_threads"] == "elastic, 2 shared"
    p.engine = _ThreadsSeen(p.engine.engine, gate=threading.Barrier(2, timeout=10))
    assert p.warmup(1) == (1,) and len(p.engine.seen) == 2  # both streams warmed at once (the barrier passed)


def test_streams_before_or_after_use_backend_build_the_graph_engine_for_that_many(monkeypatch, tmp_path):
    """set_streams and use_backend in either order: the graph engine ends up built for the streams asked."""
    from scalablemap.model import engines

    class FakeGraphEngine:
        name, version = "onnxruntime", "fake"

        def __init__(self, path, threads=None, streams=1):
            self.path, self.threads, self.streams = path, threads, streams

    monkeypatch.setitem(engines.GRAPH_ENGINES, "onnxruntime", FakeGraphEngine)
    monkeypatch.setattr(engines, "backend_problem", lambda backend: None)
    graph = tmp_path / "model.onnx"
    for streams_first in (True, False):
        p = tiny_predictor()
        monkeypatch.setattr(p, "_graph_file", lambda onnx, cache_dir: graph)
        if streams_first:
            p.set_streams(3)
        p.use_backend("onnxruntime", threads=2)
        if not streams_first:
            assert p.engine.streams == 1
            p.set_streams(3)
        assert (p.engine.path, p.engine.threads, p.engine.streams) == (graph, 2, 3), streams_first
        assert p.info()["inference_streams"] == 3
    torch_p = tiny_predictor()
    engine = torch_p.engine
    torch_p.set_streams(2)  # the torch engine serves any number of streams as it is
    assert torch_p.engine is engine and torch_p.info()["inference_streams"] == 2
