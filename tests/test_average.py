"""`python -m scalablemap.training.average`: the weight-space average of a tuned checkpoint and its start."""

from __future__ import annotations

import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from test_checkpoint import small_cfg  # noqa: E402

from scalablemap.model import card as mc  # noqa: E402
from scalablemap.model.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from scalablemap.model.network import ScalableMap  # noqa: E402
from scalablemap.training.average import average  # noqa: E402


def _saved(path, seed, cfg, card=None):
    torch.manual_seed(seed)
    model = ScalableMap(cfg)
    with torch.no_grad():
        model.fusion.merge[1].running_mean.uniform_()
    return save_checkpoint(path, model, cfg, meta={"step": seed}, card=card), model


def _card():
    runs = [{"steps": 10, "seed": 0}, {"steps": 5, "seed": 1}]
    card = mc.new_card("nano", {"kind": "synthetic", "samples": 8, "seeds": [3]}, runs)
    heldout = {"mAP": 0.5, "AP": {"divider": {"mean": 0.5}}, "bands": {}, "samples": 2}
    entry = mc.heldout_entry(
        {**heldout, "thresholds": [1.0], "x_range": [-1, 1], "y_range": [-1, 1]},
        {"kind": "synthetic", "samples": 2},
        "t",
    )
    return mc.with_heldout(card, entry)


def test_every_float_tensor_is_on_the_line_and_the_card_says_how(tmp_path):
    cfg = small_cfg()
    tuned, mt = _saved(tmp_path / "tuned.safetensors", 1, cfg, card=_card())
    start, ms = _saved(tmp_path / "start.safetensors", 2, cfg)
    out = average(str(tuned), str(start), 0.25, str(tmp_path / "avg.safetensors"), dtype=torch.float32)
    model, _, meta = load_checkpoint(out)
    a, b, got = mt.state_dict(), ms.state_dict(), model.state_dict()
    floats = [k for k, v in a.items() if v.is_floating_point()]
    assert floats and any(not torch.equal(a[k], b[k]) for k in floats)
    for k, v in got.items():
        want = 0.25 * a[k] + 0.75 * b[k] if a[k].is_floating_point() else a[k]
        torch.testing.assert_close(v, want, rtol=0, atol=1e-6, msg=k)
    assert meta["average_alpha"] == "0.25"
    card = mc.read_card(out)
    note = card["training"]["runs"][-1]["note"]  # names the start actually averaged with, by file and sha256
    assert "0.25 x this run's result + 0.75 x start.safetensors (sha256 " in note
    assert card["heldout"] == [] and len(card["training"]["runs"]) == 2  # old results measured other weights


def test_the_average_names_the_data_of_both_checkpoints(tmp_path):
    cfg = small_cfg()
    tuned, _ = _saved(tmp_path / "tuned.safetensors", 1, cfg, card=_card())
    first = {"kind": "synthetic", "samples": 100, "seeds": [1000], "style": "clean", "path": "train-a"}
    start_card = mc.new_card("nano", first, [{"steps": 10, "seed": 0}])
    start, _ = _saved(tmp_path / "start.safetensors", 2, cfg, card=start_card)
    data = mc.read_card(average(str(tuned), str(start), 0.5, str(tmp_path / "avg.safetensors")))["training_data"]
    assert data["samples"] == 108 and data["seeds"] == [3, 1000] and data["parts"][0] == first


def test_checkpoints_of_two_configs_or_a_bad_alpha_are_refused(tmp_path):
    tuned, _ = _saved(tmp_path / "a.safetensors", 1, small_cfg())
    other, _ = _saved(tmp_path / "b.safetensors", 2, small_cfg(num_instances=6))
    cmd = [sys.executable, "-m", "scalablemap.training.average", "--tuned", tuned, "--start", other]
    r = subprocess.run([*cmd, "--alpha", "0.5", "--out", tmp_path / "c.safetensors"], capture_output=True, text=True)
    assert r.returncode == 2 and "network differs" in r.stderr and not (tmp_path / "c.safetensors").exists()
    r = subprocess.run([*cmd, "--alpha", "1.5", "--out", tmp_path / "c.safetensors"], capture_output=True, text=True)
    assert r.returncode == 2 and "must be in [0, 1]" in r.stderr
