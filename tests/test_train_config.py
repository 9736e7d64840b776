"""The training recipe from the command line: `--set KEY=VALUE` validated against the config dataclasses,
Table 3's ablation rows, the official defaults of the paper presets, and augmentation that changes per epoch
(photometric jitter, GridMask)."""

import numpy as np
import pytest
import torch
from synth_util import make_synth

from scalablemap.cli import main as cli_main
from scalablemap.model.config import (
    ABLATION_ROWS,
    ConfigOverrideError,
    ablation_row,
    apply_overrides,
    get_preset,
)
from scalablemap.training.augment import TrainDataset, augment_rng, grid_mask

TINY = [
    "image_size=64,128",
    "crop_top=16",
    "bev_size=16,8",
    "embed_dims=32",
    "ffn_dims=64",
    "num_heads=4",
    "mlp_topview=16",
    "num_instances=6",
    "backbone_width=8",
]


def test_set_parses_every_kind_of_field():
    cfg = apply_overrides(
        get_preset("nano"),
        ["use_sgff=false", "optim.lr=2e-4", "bev_size=40, 10", "augment.grid_mask=on", "points_schedule=3,5,5"]
        + ["loss_weights.pts=2.5", "backbone=resnet34", "optim.warmup_iters=7", "use_sgff=yes"],
    )
    assert cfg.use_sgff is True  # the later value wins
    assert cfg.optim.lr == 2e-4 and cfg.optim.warmup_iters == 7 and cfg.bev_size == (40, 10)
    assert cfg.augment.grid_mask is True and cfg.points_schedule == (3, 5, 5) and cfg.loss_weights.pts == 2.5
    assert cfg.backbone == "resnet34" and cfg.name == "nano"
    # fields that depend on each other may be set together, in any order
    small = apply_overrides(get_preset("nano"), ["image_size=64,128", "crop_top=16"])
    assert small.padded_size == (64, 128)


@pytest.mark.parametrize(
    "item,message",
    [
        ("use_sgf=false", "unknown key 'use_sgf' in the model config"),
        ("optim.rate=1", "unknown key 'rate' in optim"),
        ("use_sgff=maybe", "expected bool"),
        ("optim.lr=fast", "expected float"),
        ("num_heads=2.5", "expected int"),
        ("bev_size=10", r"expected 2 comma-separated values \(int, int\)"),
        ("optim=1", "'optim' is a group of settings"),
        ("use_sqg.x=1", "has no sub-keys"),
        ("num_heads=3", "embed_dims must be divisible by num_heads"),
        ("augment.grid_mask_prob=2", "grid_mask_prob must be in"),
        ("backbone=vgg", "unknown backbone"),
        ("optim.lr=nan", "expected float"),
        ("name=x", "cannot be set"),
        ("use_sgff", "expected KEY=VALUE"),
    ],
)
def test_set_errors_name_the_key_and_type(item, message):
    with pytest.raises(ConfigOverrideError, match=message) as e:
        apply_overrides(get_preset("nano"), [item])
    assert str(e.value).startswith(f"--set {item.partition('=')[0]}")


def test_cli_rejects_bad_set_with_exit_2(tmp_path, capsys):
    base = ["train", "--preset", "nano", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--steps", "1"]
    assert cli_main(base + ["--set", "optim.lr=x"]) == 2
    err = capsys.readouterr().err
    assert "--set optim.lr: expected float, got 'x'" in err
    assert cli_main(base + ["--set", "use_sgf=false"]) == 2
    assert "unknown key 'use_sgf'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing started


def test_ablation_rows_and_paper_defaults():
    nano = get_preset("nano")
    assert list(ABLATION_ROWS) == ["baseline", "hsmr", "hsmr-sqg", "full"]
    rows = {r: ablation_row(nano, r) for r in ABLATION_ROWS}
    assert [(c.use_hsmr, c.use_sqg, c.use_sgff) for c in rows.values()] == [
        (False, False, False),
        (True, False, False),
        (True, True, False),
        (True, True, True),
    ]
    same = apply_overrides(nano, ["use_hsmr=false", "use_sqg=false", "use_sgff=false"])
    assert same.replace(name="x") == rows["baseline"].replace(name="x")
    assert rows["baseline"].effective_schedule == (17,) * 6
    for name in ("paper-r50-long", "paper-r50-regular"):
        o, a = get_preset(name).optim, get_preset(name).augment
        assert (o.batch_size, o.lr, o.epochs, o.warmup_iters, o.backbone_lr_mult) == (64, 6e-4, 110.0, 500, 0.1)
        assert (
            a.grid_mask and a.photometric and (a.grid_mask_prob, a.grid_mask_ratio, a.grid_mask_mode) == (0.7, 0.5, 1)
        )
    assert nano.optim.batch_size == 4 and not nano.augment.grid_mask


def test_grid_mask_official_pattern():
    x = torch.ones(6, 3, 64, 96)
    assert grid_mask(x, np.random.default_rng(0), prob=0.0) is x
    rng = np.random.default_rng(5)
    y = grid_mask(x, rng, prob=1.0, ratio=0.5, mode=1)
    assert torch.equal(y[0], y[5])  # one mask for the six cameras of a sample
    assert set(torch.unique(y).tolist()) == {0.0, 1.0}
    dropped = float((y == 0).float().mean())
    assert 0.05 < dropped < 0.5  # mode 1 drops the squares: about (1 - ratio)^2 of the image
    z = grid_mask(x, np.random.default_rng(5), prob=1.0, ratio=0.5, mode=0)
    assert torch.equal(z, 1 - y)  # mode 0 drops the lines instead (same draws)
    assert torch.equal(grid_mask(x, np.random.default_rng(5), prob=1.0), y)  # a function of the generator
    hits = sum(grid_mask(x, np.random.default_rng(i), prob=0.7) is not x for i in range(200))
    assert 110 < hits < 170  # applied with probability 0.7


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("cfg_synth")
    make_synth(out, 4, 8)
    return out


def test_augmentation_changes_per_epoch_and_reproduces(tiny_data):
    cfg = apply_overrides(get_preset("nano"), TINY + ["augment.grid_mask=true", "augment.grid_mask_prob=1.0"])
    ds = TrainDataset(tiny_data, cfg, augment=True, seed=3)
    ds.set_epoch(0)
    e0 = ds[1]["images"]
    assert torch.equal(ds[1]["images"], e0)  # the same (seed, epoch, index) -> the same image
    ds.set_epoch(1)
    e1 = ds[1]["images"]
    assert not torch.equal(e0, e1)
    ds.set_epoch(0)
    assert torch.equal(ds[1]["images"], e0)  # back to epoch 0: reproduced
    # photometric jitter alone differs per epoch too
    photo = TrainDataset(tiny_data, apply_overrides(cfg, ["augment.grid_mask=false"]), augment=True, seed=3)
    photo.set_epoch(0)
    p0 = photo[2]["images"]
    photo.set_epoch(1)
    assert not torch.equal(p0, photo[2]["images"])
    plain = TrainDataset(tiny_data, cfg, augment=False, seed=3)
    plain.set_epoch(1)
    assert not torch.equal(plain[1]["images"], e1)  # --no-augment: neither is applied
    assert augment_rng(3, 1, 1, 0).random() != augment_rng(3, 0, 1, 0).random()


def test_set_use_sgff_false_trains_the_ablated_network(tiny_data, tmp_path):
    from safetensors.torch import load_file

    from scalablemap.model.checkpoint import load_checkpoint

    argv = ["train", "--preset", "nano", "--data", str(tiny_data), "--out", str(tmp_path / "r"), "--steps", "1"]
    argv += ["--batch-size", "2", "--no-progress", "--set", "use_sgff=false"]
    for s in TINY:
        argv += ["--set", s]
    assert cli_main(argv) == 0
    path = tmp_path / "r" / "model_final.safetensors"
    _, cfg, _ = load_checkpoint(path)
    assert cfg.use_sgff is False and cfg.use_hsmr and cfg.use_sqg
    keys = load_file(str(path)).keys()
    assert not any(k.startswith(("fusion.seg_head", "fusion.merge")) for k in keys)


def test_train_bench_ratios_and_batch_parsing():
    """`scalablemap bench train` helpers (no timing here): ratios within one run, PRESET=B parsing."""
    from scalablemap.bench.train_bench import _batches, format_table, ratios

    res = [
        {"preset": "nano", "precision": p, "processes": n, "samples_per_s": v}
        for p, n, v in [("fp32", 1, 2.0), ("bf16", 1, 3.0), ("fp32", 2, 3.0), ("bf16", 2, 4.5)]
    ]
    assert ratios(res) == {
        "nano x1: bf16 / fp32": 1.5,
        "nano fp32: 2 processes / 1": 1.5,
        "nano x2: bf16 / fp32": 1.5,
        "nano bf16: 2 processes / 1": 1.5,
    }
    table = format_table([{**r, "batch_per_process": 2, "threads_per_process": 1} for r in res])
    assert table.count("\n") == 5 and "| nano | bf16 | 2 | 2 | 1 | 4.500 |" in table
    assert _batches(["nano=8"])["nano"] == 8 and _batches([])["paper-r50-long"] == 1
    with pytest.raises(ValueError, match="PRESET=B"):
        _batches(["nano=0"])
