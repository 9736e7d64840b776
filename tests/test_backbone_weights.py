"""`train --backbone-weights`: torchvision-format ImageNet weights load with a strict key and shape check; with
them the paper preset's frozen parts (stem, layer1, every backbone BatchNorm) stay bit-identical through
optimiser steps, without them every parameter and BatchNorm trains.

torchvision is not a dependency: the tests write a torchvision-shaped state dict themselves (our ResNet has
torchvision's names and shapes, plus the `fc` head a torchvision checkpoint carries).
"""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from synth_util import make_synth

from scalablemap.cli import main as cli_main
from scalablemap.model.backbone import BackboneWeightsError, ResNet, load_torchvision_weights, read_backbone_weights

SMALL = [  # paper-r50-long's backbone (ResNet-50, width 64, C5) and freezing, everything else shrunk
    "image_size=64,128",
    "bev_size=8,4",
    "embed_dims=32",
    "ffn_dims=64",
    "num_heads=4",
    "mlp_topview=8",
    "num_instances=6",
]


def torchvision_state_dict(arch: str, seed: int = 0) -> dict:
    """Random weights under torchvision's keys and shapes (fc included), as torch.load returns them."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, v in ResNet(arch, 64, 4, frozen_stages=0, freeze_bn=False).state_dict().items():
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(0)
        elif k.endswith("running_var"):
            sd[k] = torch.rand(v.shape, generator=g) + 0.5
        else:
            sd[k] = torch.randn(v.shape, generator=g) * 0.05
    width = 2048 if arch == "resnet50" else 512
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, width, generator=g) * 0.01, torch.zeros(1000)
    return sd


@pytest.fixture(scope="module")
def r50_pth(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "resnet50.pth"
    torch.save(torchvision_state_dict("resnet50"), path)
    return path


@pytest.fixture(scope="module")
def long_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("bw_synth")
    make_synth(out, 2, 21)
    return out


def _train(data, out, *extra):
    argv = ["train", "--preset", "paper-r50-long", "--data", str(data), "--out", str(out), "--steps", "2"]
    argv += ["--batch-size", "1", "--no-augment", "--no-progress", "--log-every", "1", "--seed", "1"]
    argv += ["--set", "optim.warmup_iters=0", "--set", "optim.lr=1e-3", "--set", "optim.backbone_lr_mult=1.0"]
    for s in SMALL:
        argv += ["--set", s]
    return cli_main(argv + list(extra))


def _is_frozen(key: str) -> bool:
    k = key[len("backbone.") :]
    return k.startswith(("conv1.", "bn1.", "layer1.")) or (".bn" in k or ".downsample.1." in k)


def test_pretrained_paper_preset_keeps_frozen_parts_bit_identical(long_data, r50_pth, tmp_path):
    assert _train(long_data, tmp_path / "run", "--backbone-weights", str(r50_pth)) == 0
    sd = torch.load(r50_pth, weights_only=True)
    final = load_file(str(tmp_path / "run" / "model_final.safetensors"))
    frozen = [k for k in final if k.startswith("backbone.") and _is_frozen(k)]
    assert "backbone.conv1.weight" in frozen and "backbone.layer1.2.conv3.weight" in frozen
    assert "backbone.layer3.5.bn3.running_var" in frozen  # freeze_bn: every BatchNorm, running stats too
    for k in frozen:
        assert torch.equal(final[k], sd[k[len("backbone.") :]].to(final[k].dtype)), k
    trained = ["backbone.layer2.0.conv1.weight", "backbone.layer4.2.conv3.weight"]
    for k in trained:  # loaded from the file, then trained
        assert not torch.equal(final[k], sd[k[len("backbone.") :]]), k
    meta = json.loads((tmp_path / "run" / "model_final.json").read_text())  # the config beside the weights
    assert meta["frozen_stages"] == 1 and meta["freeze_bn"] is True


def test_from_scratch_paper_preset_trains_every_stage_and_batchnorm(long_data, tmp_path):
    from scalablemap.model.config import apply_overrides, get_preset
    from scalablemap.model.network import build_model

    cfg = apply_overrides(get_preset("paper-r50-long"), SMALL)
    assert cfg.frozen_stages == 1 and cfg.freeze_bn  # the preset asks for freezing, with weights only
    model = build_model(cfg)[0].train()
    assert all(p.requires_grad for p in model.parameters())
    assert all(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))

    assert _train(long_data, tmp_path / "scratch") == 0
    torch.manual_seed(1)
    init = build_model(cfg)[0].state_dict()
    final = load_file(str(tmp_path / "scratch" / "model_final.safetensors"))
    for k in (
        "backbone.conv1.weight",
        "backbone.bn1.weight",
        "backbone.bn1.running_mean",
        "backbone.layer1.0.bn2.bias",
    ):
        assert not torch.equal(final[k], init[k]), k  # stem, layer1 and BatchNorms trained


def test_info_states_both_cases(capsys):
    assert cli_main(["info", "--preset", "paper-r50-long", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    init = info["backbone_init"]
    assert init["from_scratch"] == {"frozen": [], "trainable_parameters": info["parameters"]}
    assert init["with_backbone_weights"]["frozen"][:2] == ["stem", "layer1"]
    frozen_count = info["parameters"] - init["with_backbone_weights"]["trainable_parameters"]
    stem_layer1 = sum(
        p.numel() for n, p in ResNet("resnet50").named_parameters() if n.startswith(("conv1", "bn1", "layer1"))
    )
    assert frozen_count > stem_layer1  # the stem, layer1 and the other BatchNorms' affine parameters


def test_safetensors_and_wrapped_pth(tmp_path):
    sd = torchvision_state_dict("resnet18", seed=4)
    st = tmp_path / "r18.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(st))
    wrapped = tmp_path / "r18.pth"
    torch.save({"state_dict": sd}, wrapped)
    for path in (st, wrapped):
        net = ResNet("resnet18", 64, 3, frozen_stages=0, freeze_bn=False)
        load_torchvision_weights(net, read_backbone_weights(path))
        assert torch.equal(net.layer3[1].conv2.weight, sd["layer3.1.conv2.weight"])  # layer4 dropped: C4


def test_mismatches_are_named(tmp_path, r50_pth, long_data, capsys):
    sd = torchvision_state_dict("resnet18")
    net = ResNet("resnet18", 64, 4)
    missing = dict(sd)
    del missing["layer2.1.bn2.running_mean"]
    with pytest.raises(BackboneWeightsError, match=r"missing keys: layer2\.1\.bn2\.running_mean"):
        load_torchvision_weights(net, missing)
    extra = {**sd, "layer2.9.conv1.weight": torch.zeros(1)}
    with pytest.raises(BackboneWeightsError, match=r"unexpected keys: layer2\.9\.conv1\.weight"):
        load_torchvision_weights(net, extra)
    with pytest.raises(
        BackboneWeightsError, match=r"shape mismatches: conv1\.weight \(64, 3, 7, 7\) != expected \(32, 3, 7, 7\)"
    ):
        load_torchvision_weights(ResNet("resnet18", 32, 4), sd)
    with pytest.raises(BackboneWeightsError, match="not tensors"):
        load_torchvision_weights(net, {**sd, "layer1.0.conv1.weight": [1.0]})
    with pytest.raises(BackboneWeightsError, match="no such file"):
        read_backbone_weights(tmp_path / "absent.pth")
    bad = tmp_path / "w.bin"
    bad.write_bytes(b"x")
    with pytest.raises(BackboneWeightsError, match=r"\.pth, \.pt or \.safetensors"):
        read_backbone_weights(bad)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a pickle")
    with pytest.raises(BackboneWeightsError, match="cannot read"):
        read_backbone_weights(junk)
    # the CLI: ResNet-18 weights for the ResNet-50 preset -> exit 2, the first mismatches named
    r18 = tmp_path / "resnet18.pth"
    torch.save(sd, r18)
    assert _train(long_data, tmp_path / "bad", "--backbone-weights", str(r18)) == 2
    err = capsys.readouterr().err
    assert "--backbone-weights" in err and "resnet18.pth" in err
    assert "missing keys: layer1.0.conv3.weight" in err
    assert "shape mismatches: layer1.0.conv1.weight (64, 64, 3, 3) != expected (64, 64, 1, 1)" in err


def test_nano_backbone_exported_from_the_embedded_checkpoint_loads(tmp_path):
    """The Table 3 reproduction (docs/training.md) starts every row from the embedded checkpoint's image backbone
    written as a torchvision-format file: nano's ResNet-18 at width 32 loads strictly and bit for bit."""
    from scalablemap.model.checkpoint import default_checkpoint_path, load_checkpoint

    model, cfg, _ = load_checkpoint(default_checkpoint_path())
    exported = model.backbone.state_dict()
    path = tmp_path / "nano-backbone.safetensors"
    save_file(exported, str(path))
    weights = read_backbone_weights(path)
    backbone = ResNet(cfg.backbone, cfg.backbone_width, cfg.backbone_out_stage, frozen_stages=0, freeze_bn=False)
    load_torchvision_weights(backbone, weights, source=str(path))
    for k, v in backbone.state_dict().items():
        assert torch.equal(v, exported[k]), k
    wide = ResNet(cfg.backbone, 64, cfg.backbone_out_stage, frozen_stages=0, freeze_bn=False)
    with pytest.raises(BackboneWeightsError, match="shape mismatches: conv1.weight"):
        load_torchvision_weights(wide, weights, source=str(path))
