"""Checkpoints (safetensors + config), fp16 storage, clear errors, and `scalablemap info`."""

import hashlib
import json
import pickle

import pytest
import torch
from safetensors.torch import save_file

from scalablemap.cli import main as cli_main
from scalablemap.model.checkpoint import (
    CheckpointError,
    default_checkpoint_path,
    file_sha256,
    load_checkpoint,
    read_header,
    save_checkpoint,
)
from scalablemap.model.config import get_preset
from scalablemap.model.network import ScalableMap


def small_cfg(**kw):
    base = dict(
        name="small",
        image_size=(96, 160),
        crop_top=0,
        bev_size=(16, 8),
        embed_dims=32,
        ffn_dims=64,
        num_heads=4,
        mlp_topview=24,
        num_instances=5,
        backbone_width=8,
    )
    base.update(kw)
    return get_preset("nano").replace(**base)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    cfg = small_cfg()
    model = ScalableMap(cfg)
    with torch.no_grad():  # make BN buffers non-trivial
        model.fusion.merge[1].running_mean.uniform_()
    path = save_checkpoint(tmp_path / "m.safetensors", model, cfg, meta={"step": 12, "note": "test"})
    return path, model, cfg


def test_round_trip(saved):
    path, model, cfg = saved
    assert path.with_suffix(".json").is_file()
    assert json.loads(path.with_suffix(".json").read_text())["name"] == "small"
    loaded, cfg2, meta = load_checkpoint(path)
    assert cfg2 == cfg and meta == {"step": 12, "note": "test"}
    assert not loaded.training
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    x, e2i = torch.randn(1, 6, 3, *cfg.padded_size), torch.eye(4).repeat(1, 6, 1, 1)
    e2i[..., 0, 3] = 10.0
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(x, e2i)["pred_points"], loaded(x, e2i)["pred_points"], rtol=0, atol=0)
    header = read_header(path)
    assert json.loads(header["__metadata__"]["config"])["embed_dims"] == 32


def test_fp16_storage(saved, tmp_path):
    path, model, cfg = saved
    half = save_checkpoint(tmp_path / "h.safetensors", model, cfg, dtype=torch.float16)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    assert read_header(half)["__metadata__"]["dtype"] == "float16"
    loaded, _, _ = load_checkpoint(half)
    for k, v in loaded.state_dict().items():
        ref = model.state_dict()[k]
        assert v.dtype == ref.dtype, k
        if v.is_floating_point():
            torch.testing.assert_close(v, ref.half().float(), rtol=0, atol=0)
        else:
            assert torch.equal(v, ref)


def test_mismatched_config_names_tensors(saved):
    path, _, cfg = saved
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path, cfg=cfg.replace(num_instances=7))
    msg = str(e.value)
    assert "shape mismatches" in msg and "decoder.instance_embedding.weight" in msg and "[5, 64]" in msg
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path, cfg=cfg.replace(use_sgff=False))
    assert "unexpected tensors" in str(e.value) and "instance.global_linear.weight" in str(e.value)
    assert "fusion.seg_head.weight" in str(e.value)


def test_missing_tensors_named(saved, tmp_path):
    path, model, cfg = saved
    sd = {k: v.contiguous() for k, v in model.state_dict().items() if not k.startswith("decoder.layers.3.")}
    bad = tmp_path / "partial.safetensors"
    save_file(sd, str(bad), metadata={"format": "scalablemap", "config": cfg.to_json(), "meta": "{}"})
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(bad)
    assert "missing tensors" in str(e.value) and "decoder.layers.3.cross_attn.value_proj.weight" in str(e.value)


def test_invalid_files_rejected(tmp_path):
    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('executed')",))

    pkl = tmp_path / "evil.safetensors"
    pkl.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(CheckpointError):
        load_checkpoint(pkl)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "absent.safetensors")
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(plain))
    with pytest.raises(CheckpointError, match="not a ScalableMap checkpoint"):
        load_checkpoint(plain)


def test_truncated_file_rejected(saved, tmp_path):
    path, _, _ = saved
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(path.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(cut)


def test_sha256_and_default_path(saved):
    path, _, _ = saved
    assert file_sha256(path) == hashlib.sha256(path.read_bytes()).hexdigest()
    default = default_checkpoint_path()
    if default is not None:
        assert default.name == "nano.safetensors" and default.is_file()
        assert default.stat().st_size <= 25 * 1024 * 1024
        _, cfg, _ = load_checkpoint(default)
        assert cfg.name == "nano"


def test_info_paper_json(capsys):
    assert cli_main(["info", "--preset", "paper-r50-long", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert 180e6 <= info["parameters"] <= 200e6
    assert info["bev_shape"] == [200, 100]
    assert info["vertex_schedule"] == [3, 5, 9, 17, 17, 17]
    assert info["num_instances"] == 50
    assert info["x_range"] == [-60, 60] and info["y_range"] == [-15, 15]
    cfg = get_preset("paper-r50-long")
    assert info["input_size"] == {"height": cfg.image_size[0], "width": cfg.image_size[1]}
    assert info["padded_size"] == {"height": 480, "width": 800} and info["crop_top"] == cfg.crop_top
    assert info["classes"] == ["divider", "ped_crossing", "boundary"]
    assert info["components"]["instance_global_linear"] == 7500 * 20000 + 20000


def test_info_table_and_checkpoint(saved, capsys):
    path, _, _ = saved
    assert cli_main(["info", "--preset", "nano"]) == 0
    assert "parameters" in capsys.readouterr().out
    assert cli_main(["info", "--checkpoint", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sha256"] == file_sha256(path) and info["preset"] == "small"
    assert info["checkpoint_meta"]["step"] == 12
    assert cli_main(["info", "--preset", "paper-r50-long", "--checkpoint", str(path)]) == 2  # a usage error
    assert "does not fit" in capsys.readouterr().err
