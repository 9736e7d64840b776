"""Side-by-side costs behind the `lite` preset's choices (issue 32), interleaved so that a shared machine's load
falls on every candidate alike:

    python bench/lite_costs.py --data DIR [--threads 1] [--rounds 3] [--json OUT]

- eager PyTorch fp32 training step (forward, loss, backward, AdamW; batch 4 real samples of DIR) and inference
  forward (batch 1, no grad) for nano and lite candidates: output stride 8 / 16 / 32, input 128x384 (nano's) or
  96x288, frozen stages 0 (everything trains) / 2 (stem, stages 1-2) / 3 (to stride 8);
- the fp32 forward of nano and lite on OpenVINO (the fastest CPU backend) and ONNX Runtime, batch 1.

Medians over rounds, in milliseconds; the ratios to nano are what docs/benchmarks.md quotes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


def candidates() -> dict:
    from scalablemap.model.config import get_preset

    lite = get_preset("lite")
    small = {"image_size": (162, 288), "crop_top": 66}  # 96 x 288 after the crop: 0.18 x 1600x900
    return {
        "nano": (get_preset("nano"), None),
        "lite s16 128x384 frozen0": (lite, 0),
        "lite s16 128x384 frozen2": (lite, 2),
        "lite s16 128x384 frozen3": (lite, 3),
        "lite s8 128x384 frozen2": (lite.replace(backbone_out_stage=2), 2),
        "lite s32 128x384 frozen2": (lite.replace(backbone_out_stage=4), 2),
        "lite s16 96x288 frozen2": (lite.replace(**small), 2),
    }


def _batch(cfg, data: str, n: int):
    from scalablemap.data.dataset import MapDataset
    from scalablemap.training.loop import _Collate

    ds = MapDataset(data, cfg)
    return _Collate(cfg)([ds[i] for i in range(n)])


class Subject:
    """One candidate: model, criterion, optimiser and a real batch."""

    def __init__(self, cfg, frozen: int | None, data: str):
        from scalablemap.model.network import build_model
        from scalablemap.training.loop import param_groups

        torch.manual_seed(0)
        self.cfg = cfg
        self.model, self.criterion, _ = build_model(cfg)
        if frozen is not None:
            self.model.backbone.set_freeze(frozen, False)
        self.optimizer = torch.optim.AdamW(param_groups(self.model, cfg), lr=1e-4)
        self.batch = _batch(cfg, data, 4)

    def train_step(self) -> float:
        images, ego2img, targets, drivable, _ = self.batch
        self.model.train()
        t = time.perf_counter()
        loss, _terms = self.criterion(self.model(images, ego2img), targets, drivable)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return time.perf_counter() - t

    def forward(self) -> float:
        images, ego2img = self.batch[0][:1], self.batch[1][:1]
        self.model.eval()
        with torch.inference_mode():
            t = time.perf_counter()
            self.model(images, ego2img)
            return time.perf_counter() - t


def eager(data: str, rounds: int) -> dict:
    subjects = {name: Subject(cfg, frozen, data) for name, (cfg, frozen) in candidates().items()}
    times: dict = {name: {"train_step": [], "forward": []} for name in subjects}
    for s in subjects.values():  # warm-up
        s.train_step()
        s.forward()
    for _ in range(rounds):
        for name, s in subjects.items():
            times[name]["train_step"].append(s.train_step())
            times[name]["forward"].append(min(s.forward() for _ in range(2)))
    return {n: {k: round(1e3 * statistics.median(v), 1) for k, v in d.items()} for n, d in times.items()}


def graphs(rounds: int, threads: int) -> dict:
    from scalablemap.model.engines import OnnxRuntimeEngine, OpenVinoEngine, installed_backends
    from scalablemap.model.export import example_inputs, export_onnx, load_for_export

    out, engines = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("nano", "lite"):
            model, cfg, sha = load_for_export("random", preset)
            path = export_onnx(model, cfg, Path(tmp) / f"{preset}.onnx", sha, "1")
            x, e = example_inputs(cfg, 1, seed=3)
            engines[f"{preset} onnxruntime"] = (OnnxRuntimeEngine(path, threads=threads), x, e)
            if "openvino" in installed_backends():
                engines[f"{preset} openvino"] = (OpenVinoEngine(path, threads=threads), x, e)
        times: dict = {name: [] for name in engines}
        for engine, x, e in engines.values():
            engine.forward(x, e)
        for _ in range(rounds):
            for name, (engine, x, e) in engines.items():
                t = time.perf_counter()
                for _ in range(5):
                    engine.forward(x, e)
                times[name].append((time.perf_counter() - t) / 5)
        for name, v in times.items():
            out[name] = round(1e3 * statistics.median(v), 1)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a dataset folder (4 samples are used)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", type=Path)
    p.add_argument("--skip-eager", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    res = {"threads": a.threads, "rounds": a.rounds, "graphs_ms": graphs(a.rounds * 2, a.threads)}
    print(json.dumps(res["graphs_ms"]), flush=True)
    if not a.skip_eager:
        res["eager_ms"] = eager(a.data, a.rounds)
    print(json.dumps(res, indent=1))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
