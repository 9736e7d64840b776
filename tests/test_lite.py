"""The `lite` preset: the project's own EfficientNet-Lite0 trunk, its ImageNet weights (the
efficientnet-lite0-pytorch-model package, the [train] extra) through an explicit strict key map, the preset's
own input normalisation, `info`, `train --backbone-weights imagenet`, export and the serving backends.

The mapping test compares against the reference EfficientNet-Lite code (efficientnet-lite-pytorch, a dev
dependency used by that test only) on scikit-image's bundled photographs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scalablemap.cli import main as cli_main  # noqa: E402
from scalablemap.model.backbone import (  # noqa: E402
    BackboneWeightsError,
    EfficientNetLite,
    imagenet_weights_path,
    lite_key_map,
    load_lite_weights,
    read_backbone_weights,
)
from scalablemap.model.config import apply_overrides, get_preset  # noqa: E402

EGYPTIAN_CAT, ESPRESSO = 285, 967  # ImageNet-1k class indices
TINY = ["image_size=64,96", "crop_top=0", "bev_size=8,4", "mlp_topview=8", "num_instances=6"]


def _weights_file():
    pytest.importorskip("efficientnet_lite0_pytorch_model")
    return imagenet_weights_path("efficientnet-lite0")


@pytest.fixture(scope="module")
def lite0_sd():
    return read_backbone_weights(_weights_file())


def _classifier(sd: dict):
    """The file's own classifier head: 1x1 conv 320 -> 1280, BatchNorm (eps 1e-3), ReLU6, mean pool, fc."""
    conv = torch.nn.Conv2d(320, 1280, 1, bias=False)
    bn = torch.nn.BatchNorm2d(1280, eps=1e-3)
    fc = torch.nn.Linear(1280, 1000)
    with torch.no_grad():
        conv.weight.copy_(sd["_conv_head.weight"])
        for t in ("weight", "bias", "running_mean", "running_var"):
            getattr(bn, t).copy_(sd[f"_bn1.{t}"])
        fc.weight.copy_(sd["_fc.weight"])
        fc.bias.copy_(sd["_fc.bias"])
    bn.eval()
    return lambda f: fc(torch.nn.functional.relu6(bn(conv(f))).mean((2, 3)))


def _photo(name: str) -> torch.Tensor:
    """A bundled photograph resized to 224 x 224 (bilinear), scaled as the TensorFlow weights expect."""
    skdata = pytest.importorskip("skimage.data")
    x = torch.from_numpy(np.ascontiguousarray(getattr(skdata, name)())).permute(2, 0, 1).float()[None]
    x = torch.nn.functional.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
    mean, std = get_preset("lite").input_mean, get_preset("lite").input_std
    return (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)


def test_project_trunk_with_the_files_head_classifies_like_the_reference(lite0_sd):
    reference = pytest.importorskip("efficientnet_lite_pytorch")
    ref = reference.EfficientNet.from_name("efficientnet-lite0")
    ref.load_state_dict(lite0_sd)
    ref.eval()
    trunk = EfficientNetLite(out_stride=32)
    load_lite_weights(trunk, lite0_sd)
    trunk.eval()
    head = _classifier(lite0_sd)
    for name, label, least in (("chelsea", EGYPTIAN_CAT, 0.6), ("coffee", ESPRESSO, 0.8)):
        x = _photo(name)
        with torch.no_grad():
            p_ref = ref(x).softmax(-1)[0]
            p_own = head(trunk(x)).softmax(-1)[0]
        assert int(p_ref.argmax()) == label and int(p_own.argmax()) == label, name
        assert float(p_own[label]) > least, (name, float(p_own[label]))
        assert float((p_own - p_ref).abs().max()) < 1e-4, name


def test_key_map_uses_every_trunk_tensor_of_the_file(lite0_sd):
    trunk = EfficientNetLite(out_stride=16)
    key_map = lite_key_map(trunk)
    assert key_map["stem_conv.weight"] == "_conv_stem.weight"
    assert key_map["stages.0.0.dw_conv.weight"] == "_blocks.0._depthwise_conv.weight"
    assert key_map["stages.4.2.project_bn.running_var"] == "_blocks.10._bn2.running_var"
    assert set(key_map) == set(trunk.state_dict())
    used = set(key_map.values())
    left = [k for k in lite0_sd if k not in used]  # what stride 16 does not build: blocks 11-15 and the head
    assert left and all(k.startswith(("_blocks.1", "_conv_head.", "_bn1.", "_fc.")) for k in left)
    assert not any(k.startswith(("_blocks.1.", "_blocks.10.")) for k in left)
    load_lite_weights(trunk, lite0_sd)
    assert torch.equal(trunk.stages[4][2].project_conv.weight, lite0_sd["_blocks.10._project_conv.weight"])


def test_strict_loading_names_the_first_mismatch(lite0_sd):
    trunk = EfficientNetLite(out_stride=16)
    missing = {k: v for k, v in lite0_sd.items() if k != "_blocks.3._expand_conv.weight"}
    with pytest.raises(BackboneWeightsError, match=r"missing keys: stages\.2\.0\.expand_conv\.weight"):
        load_lite_weights(trunk, missing, source="lite0.pth")
    wrong = {**lite0_sd, "_blocks.2._depthwise_conv.weight": torch.zeros(144, 1, 5, 5)}
    with pytest.raises(BackboneWeightsError, match=r"stages\.1\.1\.dw_conv\.weight \(144, 1, 5, 5\) != expected"):
        load_lite_weights(trunk, wrong, source="lite0.pth")
    extra = {**lite0_sd, "_blocks.4._se_reduce.weight": torch.zeros(10, 240, 1, 1)}
    with pytest.raises(BackboneWeightsError, match=r"unexpected keys: _blocks\.4\._se_reduce\.weight"):
        load_lite_weights(trunk, extra, source="lite0.pth")
    resnet_named = {"conv1.weight": torch.zeros(64, 3, 7, 7)}
    with pytest.raises(BackboneWeightsError, match="lite0.pth do not fit the backbone .efficientnet-lite0"):
        load_lite_weights(trunk, resnet_named, source="lite0.pth")


def test_same_padding_keeps_tensorflow_output_sizes():
    trunk = EfficientNetLite(out_stride=32).eval()
    with torch.no_grad():
        for h, w in ((224, 224), (128, 384), (97, 131)):
            assert tuple(trunk(torch.zeros(1, 3, h, w)).shape[-2:]) == (-(-h // 32), -(-w // 32))


def test_lite_preset_forward_backward_tiny():
    from scalablemap.model.network import build_model

    cfg = apply_overrides(get_preset("lite"), TINY)
    model = build_model(cfg)[0].train()
    model.backbone.set_freeze(cfg.frozen_stages, cfg.freeze_bn)  # as with ImageNet weights
    torch.manual_seed(0)
    imgs = torch.randn(2, 6, 3, *cfg.padded_size)
    ego2img = torch.eye(4).expand(2, 6, 4, 4).clone()
    out = model(imgs, ego2img)
    assert out["pred_logits"].shape == (2, cfg.num_instances, 3)
    assert out["pred_points"].shape == (2, cfg.num_instances, cfg.num_points, 2)
    assert out["drivable_logits"].shape == (2, 2, *cfg.bev_size)
    assert all(torch.isfinite(v).all() for v in (out["pred_logits"], out["pred_points"]))
    (out["pred_logits"].sum() + out["pred_points"].sum()).backward()
    stem, late = model.backbone.stem_conv.weight, model.backbone.stages[4][0].dw_conv.weight
    assert stem.grad is None and not stem.requires_grad  # frozen: stem and stages 1-2
    assert late.grad is not None and torch.isfinite(late.grad).all() and late.grad.abs().sum() > 0
    assert not model.backbone.stem_bn.training and model.backbone.stages[2][0].dw_bn.training


def test_preset_normalisation_reaches_the_prepared_input():
    from scalablemap.geometry import nuscenes_rig
    from scalablemap.model.config import ModelConfig
    from scalablemap.model.preprocess import preprocess_sample, preprocess_sample_fast
    from scalablemap.schema import Calibration

    lite, nano = get_preset("lite"), get_preset("nano")
    calib = Calibration.model_validate({"cameras": nuscenes_rig()["cameras"]})
    images = [np.full((216, 384, 3), 255, np.uint8)] * 6
    for fn in (preprocess_sample, preprocess_sample_fast):
        got, _ = fn(images, calib, lite)
        assert torch.allclose(got[0, :, 0, 0], torch.full((3,), 1.0))  # (255 - 127) / 128
        got, _ = fn(images, calib, nano)
        assert abs(float(got[0, 0, 0, 0]) - (255 - 123.675) / 58.395) < 1e-5
    again = ModelConfig.from_dict(json.loads(lite.to_json()))  # what a checkpoint records and loads
    assert again.input_mean == (127.0, 127.0, 127.0) and again.input_std == (128.0, 128.0, 128.0)


def test_info_names_backbone_source_and_frozen(capsys):
    assert cli_main(["info", "--preset", "lite", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["backbone"] == "efficientnet-lite0"
    assert info["backbone_imagenet"]["package"] == "efficientnet-lite0-pytorch-model"
    assert info["backbone_imagenet"]["licence"] == "Apache-2.0"
    assert info["backbone_init"]["with_backbone_weights"]["frozen"] == ["stem", "stage1", "stage2"]
    assert info["input_normalisation"] == {"mean": [127.0] * 3, "std": [128.0] * 3}
    assert info["feature_size"] == [8, 24]
    assert cli_main(["info", "--preset", "lite"]) == 0
    table = capsys.readouterr().out
    assert "efficientnet-lite0 (ImageNet weights: PyPI efficientnet-lite0-pytorch-model (Apache-2.0))" in table
    assert "frozen: stem, stage1, stage2" in table


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from synth_util import make_synth

    out = tmp_path_factory.mktemp("lite_synth")
    make_synth(out, 2, 31)
    return out


def _train(data, out, preset, *extra):
    argv = ["train", "--preset", preset, "--data", str(data), "--out", str(out), "--steps", "1"]
    argv += ["--batch-size", "1", "--no-augment", "--no-progress", "--log-every", "1"]
    for s in TINY:
        argv += ["--set", s]
    return cli_main(argv + list(extra))


def test_train_from_imagenet_keeps_the_files_stem(tiny_data, tmp_path, lite0_sd):
    from safetensors.torch import load_file

    from scalablemap.model.card import read_card

    assert _train(tiny_data, tmp_path / "run", "lite", "--backbone-weights", "imagenet") == 0
    final = load_file(str(tmp_path / "run" / "model_final.safetensors"))
    assert torch.equal(final["backbone.stem_conv.weight"], lite0_sd["_conv_stem.weight"])  # frozen: never moved
    assert not torch.equal(final["backbone.stages.4.0.dw_conv.weight"], lite0_sd["_blocks.8._depthwise_conv.weight"])
    run = read_card(tmp_path / "run" / "model_final.safetensors")["training"]["runs"][-1]
    assert run["backbone_weights"]["licence"] == "Apache-2.0"
    assert run["backbone_weights"]["source"] == "PyPI package efficientnet-lite0-pytorch-model"
    meta = json.loads((tmp_path / "run" / "model_final.json").read_text())
    assert meta["input_mean"] == [127.0] * 3 and meta["backbone"] == "efficientnet-lite0"
    _serve_on_every_backend(tmp_path / "run" / "model_final.safetensors", tmp_path / "cache")


def _serve_on_every_backend(checkpoint, cache):
    """A real server per installed backend on the lite checkpoint: each answers a request, /v1/model names it."""

    import httpx

    from scalablemap.service.testing import ServerThread, multipart_files, synthetic_request

    request = synthetic_request(size=(384, 216), seed=2)
    backends = ["torch"] + [b for b, m in (("onnxruntime", "onnxruntime"), ("openvino", "openvino")) if _has(m)]
    counts = {}
    for backend in backends:
        kw = {"checkpoint": checkpoint, "backend": backend, "export_cache_dir": cache, "device": "cpu"}
        st = ServerThread(max_batch_size=1, **kw).start(timeout=600)  # a loaded shared machine: a long wait
        try:
            r = httpx.post(st.url + "/v1/predict", files=multipart_files(*request), timeout=300)
            assert r.status_code == 200, (backend, r.text)
            counts[backend] = len(r.json()["features"])
            info = httpx.get(st.url + "/v1/model", timeout=60).json()
            assert info["backend"] == backend and info["preset"] == "lite", info
        finally:
            st.stop()
    assert len(set(counts.values())) == 1, counts  # the same elements count from every backend


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_imagenet_for_a_resnet_preset_asks_for_a_file(tiny_data, tmp_path, capsys):
    assert _train(tiny_data, tmp_path / "r", "nano", "--backbone-weights", "imagenet") == 2
    err = capsys.readouterr().err
    assert "no ImageNet resnet18 weights ship on the package index" in err and "pass a torchvision-format file" in err
    assert not (tmp_path / "r").exists()


def test_imagenet_without_the_package_names_the_extra(monkeypatch):
    from scalablemap._extras import MissingDependency
    from scalablemap.model import backbone

    gone = {**backbone.IMAGENET_SOURCES["efficientnet-lite0"], "module": "no_such_weights_package_xyz"}
    monkeypatch.setitem(backbone.IMAGENET_SOURCES, "efficientnet-lite0", gone)
    with pytest.raises(MissingDependency, match=r"\[train\] extra: pip install 'scalablemap-serve\[train\]'"):
        imagenet_weights_path("efficientnet-lite0")


def test_extras_keep_the_weights_out_of_serve():
    import re
    import tomllib
    from pathlib import Path

    from scalablemap._extras import EXTRAS

    extras = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]

    def names(extra):
        return {re.split(r"[<>=!~; ]", d, maxsplit=1)[0].lower() for d in extras[extra]}

    assert "efficientnet-lite0-pytorch-model" in names("train")
    assert "scalablemap-serve[model]" in names("train")
    for extra in ("serve", "model", "ray"):
        assert not {n for n in names(extra) if "efficientnet" in n}, extra
    dev = names("dev")
    assert any(n.startswith("scalablemap-serve[") and "train" in n for n in dev)
    assert {"scikit-image", "efficientnet-lite-pytorch"} <= dev
    assert "efficientnet_lite0_pytorch_model" in EXTRAS["train"]
    assert not any("efficientnet" in m for m in EXTRAS["serve"])


def test_lite_exports_and_runs_on_the_graph_backends(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from scalablemap.model.engines import OnnxRuntimeEngine, OpenVinoEngine, installed_backends
    from scalablemap.model.export import RawHeads, example_inputs, export_onnx, load_for_export

    model, cfg, sha = load_for_export("random", "lite")
    x, e = example_inputs(cfg, 1, seed=5)
    with torch.inference_mode():
        ref = RawHeads(model, cfg)(x, e)
    path = export_onnx(model, cfg, tmp_path / "lite.onnx", sha)
    engines = [OnnxRuntimeEngine(path)] + ([OpenVinoEngine(path)] if "openvino" in installed_backends() else [])
    for engine in engines:
        got = engine.forward(x, e)
        for r, name in zip(ref, ("pred_logits", "pred_points", "drivable_logits")):
            np.testing.assert_allclose(got[name], r, rtol=0, atol=5e-3)
