"""The model card (scalablemap.model.card): the validator names what is wrong and where; `scalablemap train`
writes the card into every checkpoint; `eval --record` adds a held-out result without changing a tensor byte;
`info` and /v1/model show it; a hostile card (wrong type, huge, not JSON) gives a clear message and the weights
still load; the shipped checkpoint's card agrees with the README."""

from __future__ import annotations

import copy
import json
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import torch
from synth_util import make_synth
from test_training import tiny_cfg

from scalablemap.model import card as mc
from scalablemap.model.checkpoint import (
    default_checkpoint_path,
    file_sha256,
    load_checkpoint,
    replace_metadata,
    tensor_digest,
)

ROOT = Path(__file__).resolve().parents[1]


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scalablemap.cli", *map(str, args)], capture_output=True, text=True)


def _tensors(path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(path))


def _same_tensors(a, b) -> bool:
    ta, tb = _tensors(a), _tensors(b)
    return ta.keys() == tb.keys() and all(ta[k].dtype == tb[k].dtype and torch.equal(ta[k], tb[k]) for k in ta)


# ------------------------------------------------------------------------------------------------ the validator


def _valid_card() -> dict:
    data = {"kind": "synthetic", "samples": 4, "seeds": [3], "path": "data"}
    run = {"steps": 5, "seed": 0, "precision": "fp32", "batch_size": 2, "lr": 1e-3, "init": None, "ema": None}
    entry = mc.heldout_entry(
        {"mAP": 0.5, "AP": {"divider": {"0.5": 0.25, "mean": 0.5}}, "thresholds": [0.5], "x_range": [-60, 60],
         "y_range": [-15, 15], "bands": {"0-30": float("nan")}},
        data, evaluator="test", date="2026-01-02",
    )  # fmt: skip
    return mc.new_card("nano", data, [run], [entry])


def test_a_valid_card_passes_and_round_trips():
    card = _valid_card()
    assert mc.card_problems(card) == []
    assert mc.parse_card(mc.card_json(card)) == card
    assert card["steps"] == 5 and card["heldout"][0]["bands"]["0-30"] is None  # NaN is stored as null
    assert "not for real camera images" in card["limitations"]


@pytest.mark.parametrize(
    "edit, named",
    [
        (lambda c: c["training_data"].update(kind="lidar"), "model_card.training_data.kind: must be one of"),
        (lambda c: c["training_data"].pop("samples"), "model_card.training_data.samples: missing"),
        (lambda c: c.update(steps=-1), "model_card.steps: expected a whole number >= 0"),
        (lambda c: c.update(steps=True), "model_card.steps: expected a whole number >= 0"),
        (lambda c: c["heldout"][0].update(mAP=42.0), "model_card.heldout[0].mAP: an AP is a fraction in [0, 1]"),
        (lambda c: c["heldout"][0]["AP"].update(divider=0.3), "model_card.heldout[0].AP.divider: expected an object"),
        (lambda c: c["heldout"][0]["AP"]["divider"].pop("mean"), "model_card.heldout[0].AP.divider.mean: missing"),
        (
            lambda c: c["heldout"][0]["protocol"].update(x_range=[1]),
            "model_card.heldout[0].protocol.x_range: expected 2",
        ),
        (lambda c: c["training"]["runs"][0].update(lr="fast"), "model_card.training.runs[0].lr: expected a finite"),
        (lambda c: c.update(schema="v0"), "model_card.schema: must be one of"),
        (lambda c: c.update(intended_use="x" * (mc.MAX_TEXT + 1)), "model_card.intended_use: 8001 characters"),
        (lambda c: c.update(heldout={}), "model_card.heldout: expected a list, got an object"),
    ],
)
def test_the_validator_names_the_wrong_field(edit, named):
    card = copy.deepcopy(_valid_card())
    edit(card)
    problems = mc.card_problems(card)
    assert any(p.startswith(named) for p in problems), problems
    with pytest.raises(mc.CardError, match=re.escape(named)):
        mc.check_card(card)


def test_unknown_members_are_kept():
    card = {**_valid_card(), "notes": {"anything": [1, 2]}}
    assert mc.parse_card(mc.card_json(card))["notes"] == {"anything": [1, 2]}


@pytest.mark.parametrize(
    "text, says",
    [
        ("[1, 2]", "expected an object, got a list"),
        ('{"schema": ', "not JSON"),
        ("x" * (mc.MAX_CARD_BYTES + 1), f"more than the {mc.MAX_CARD_BYTES} a model card may hold"),
        ('{"steps": NaN}', "NaN is not a JSON number"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ],
)
def test_hostile_card_text_gets_a_clear_message(text, says):
    with pytest.raises(mc.CardError, match=re.escape(says)):
        mc.parse_card(text, where="x.safetensors: model_card")


def test_heldout_merge_replaces_the_same_measurement_and_keeps_others():
    card = _valid_card()
    first = card["heldout"][0]
    again = {**first, "mAP": 0.75, "date": "2026-02-03"}
    other = {**first, "data": {**first["data"], "seeds": [9]}}
    merged = mc.with_heldout(mc.with_heldout(card, again), other)
    assert [e["mAP"] for e in merged["heldout"]] == [0.75, 0.5]
    assert card["heldout"] == [first]  # the input card is not changed


def test_data_description_from_dataset_json():
    synth = mc.data_description({"generator": "scalablemap.synth", "seed": 7, "image_size": [384, 216]}, 10, "/a/b")
    assert synth == {"kind": "synthetic", "samples": 10, "path": "b", "seeds": [7], "generator": "scalablemap.synth",
                     "style": "clean", "image_size": [384, 216]}  # fmt: skip
    rich = {"generator": "scalablemap.synth", "scene_style": "rich", "effects": ["glare", "rain"]}
    assert (mc.data_description(rich, 1)["style"], mc.data_description(rich, 1)["effects"]) == (
        "rich",
        ["glare", "rain"],
    )
    nus = {"generator": "scalablemap.convert-nuscenes", "version": "v1.0-mini", "split": "val", "dataroot": "/x"}
    assert mc.data_description(nus, 81)["kind"] == "nuscenes"
    assert (mc.data_description(nus, 81)["version"], mc.data_description(nus, 81)["split"]) == ("v1.0-mini", "val")
    assert "dataroot" not in mc.data_description(nus, 81)  # no absolute paths of the training machine
    assert mc.data_description(None, 3)["kind"] == "other"


def test_lineage_data_lists_every_distinct_folder_once():
    a = {"kind": "synthetic", "samples": 100, "path": "train-a", "seeds": [1000], "style": "clean"}
    b = {"kind": "synthetic", "samples": 20, "path": "rich", "seeds": [7], "style": "rich"}
    weighted = mc.mixed_description([a, b, b])  # a run that named the rich folder twice
    assert weighted["samples"] == 140
    both = mc.lineage_data(a, weighted)
    assert both["parts"] == [a, b] and both["samples"] == 120 and both["seeds"] == [7, 1000]
    assert both["style"] == "clean+rich" and both["path"] == "train-a+rich"
    assert mc.lineage_data(None, b) == b and mc.lineage_data(a, a) == a


# ------------------------------------------------------------------------------------------------ train and record


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A two-step tiny run with a weight EMA, then a one-step warm start from its final weights."""
    from scalablemap.training.loop import TrainOptions, train

    root = tmp_path_factory.mktemp("card")
    make_synth(root / "data", 4, 3)
    common = dict(data=str(root / "data"), batch_size=2, progress=False, log_every=1)
    train(tiny_cfg(), TrainOptions(out=str(root / "a"), steps=2, ckpt_every=1, ema_decay=0.9, seed=4, **common))
    init = root / "a" / "model_final.safetensors"
    train(tiny_cfg(), TrainOptions(out=str(root / "b"), steps=1, init=str(init), seed=6, **common))
    return root


def test_train_writes_the_card_into_every_checkpoint(trained):
    for name in ("model_last", "model_final", "model_ema_last", "model_ema_final"):
        card = mc.read_card(trained / "a" / f"{name}.safetensors")
        assert card is not None, name
        assert card["training_data"] == {"kind": "synthetic", "samples": 4, "path": "data", "seeds": [3],
                                         "generator": "scalablemap.synth", "style": "clean", "image_size": [320, 180], "range": "long"}  # fmt: skip
        (run,) = card["training"]["runs"]
        assert (card["preset"], card["steps"], run["steps"], run["seed"], run["batch_size"]) == ("tiny", 2, 2, 4, 2)
        assert run["ema"] == (0.9 if "ema" in name else None)
        assert run["precision"] == "fp32" and run["torch"] == torch.__version__ and run["init"] is None
        assert run["machine"].startswith("cpu: ") and run["wall_time_s"] >= 0
        cfg = tiny_cfg()  # the recipe the run used, recorded with it
        assert (run["lr"], run["warmup_iters"]) == (cfg.optim.lr, cfg.optim.warmup_iters)
        assert (run["photometric"], run["grid_mask"]) == (cfg.augment.photometric, cfg.augment.grid_mask)
        assert card["heldout"] == []


def test_a_warm_start_keeps_the_history(trained):
    card = mc.read_card(trained / "b" / "model_final.safetensors")
    first, second = card["training"]["runs"]
    assert (first["steps"], second["steps"], card["steps"]) == (2, 1, 3)
    sha = file_sha256(trained / "a" / "model_final.safetensors")[:16]
    assert second["init"] == f"model_final.safetensors (sha256 {sha})" and second["seed"] == 6
    assert card["training_data"] == mc.read_card(trained / "a" / "model_final.safetensors")["training_data"]


def test_eval_record_adds_the_result_and_keeps_every_tensor_byte(trained, tmp_path):
    ckpt = tmp_path / "m.safetensors"
    ckpt.write_bytes((trained / "a" / "model_final.safetensors").read_bytes())
    before, digest = tmp_path / "before.safetensors", tensor_digest(ckpt)
    before.write_bytes(ckpt.read_bytes())
    out = tmp_path / "metrics.json"
    r = cli("eval", "--data", trained / "data", "--checkpoint", ckpt, "--record", "--json", out)
    assert r.returncode == 0, r.stderr
    assert "recorded in the model card" in r.stderr and "mAP (fraction)" in r.stdout
    (entry,) = mc.read_card(ckpt)["heldout"]
    metrics = json.loads(out.read_text())
    assert entry["mAP"] == round(metrics["mAP"], 4) and entry["data"]["seeds"] == [3]
    assert entry["AP"]["boundary"]["mean"] == round(metrics["AP"]["boundary"]["mean"], 4)
    assert entry["protocol"]["thresholds"] == [0.5, 1.0, 1.5] and entry["protocol"]["x_range"] == [-60.0, 60.0]
    assert tensor_digest(ckpt) == digest and _same_tensors(ckpt, before)
    assert load_checkpoint(ckpt)[2] == load_checkpoint(before)[2]  # the free-form meta is kept
    assert cli("eval", "--data", trained / "data", "--checkpoint", ckpt, "--record").returncode == 0
    assert len(mc.read_card(ckpt)["heldout"]) == 1  # the same data and protocol: replaced, not repeated
    assert not list(tmp_path.glob(".*.tmp"))


def test_record_into_a_copy_leaves_the_original(trained, tmp_path):
    src = trained / "a" / "model_ema_final.safetensors"
    sha = file_sha256(src)
    copy_path = tmp_path / "copy.safetensors"
    r = cli("eval", "--data", trained / "data", "--checkpoint", src, "--record", "--out", copy_path)
    assert r.returncode == 0, r.stderr
    assert file_sha256(src) == sha and mc.read_card(src)["heldout"] == []
    assert len(mc.read_card(copy_path)["heldout"]) == 1 and _same_tensors(src, copy_path)


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--checkpoint", "embedded", "--record"], "the checkpoint inside the installed package"),
        (["--checkpoint", "embedded", "--out", "x.safetensors"], "--out needs --record"),
        (["--predictions", "labels.jsonl", "--record"], "--record needs --checkpoint"),
    ],
)
def test_record_usage_errors(trained, tmp_path, extra, says):
    (tmp_path / "labels.jsonl").write_text("")
    sha = file_sha256(default_checkpoint_path())
    r = subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", "eval", "--data", str(trained / "data"), *extra],
        capture_output=True, text=True, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert file_sha256(default_checkpoint_path()) == sha


# ------------------------------------------------------------------------------------------------ hostile cards


HOSTILE = {
    "wrong type": json.dumps({**_valid_card(), "steps": "many"}),
    "huge": json.dumps({**_valid_card(), "padding": "x" * (mc.MAX_CARD_BYTES + 10)}),
    "not JSON": "{model card",
}
SAYS = {
    "wrong type": "model_card.steps: expected a whole number >= 0, got 'many'",
    "huge": f"more than the {mc.MAX_CARD_BYTES} a model card may hold",
    "not JSON": "not JSON",
}


@pytest.fixture(scope="module", params=sorted(HOSTILE))
def hostile(request, trained, tmp_path_factory):
    return _hostile_file(request.param, trained, tmp_path_factory)


def _hostile_file(kind: str, trained, tmp_path_factory):
    path = tmp_path_factory.mktemp("hostile") / "bad.safetensors"
    replace_metadata(trained / "a" / "model_final.safetensors", {mc.METADATA_KEY: HOSTILE[kind]}, out=path)
    return path, SAYS[kind]


def test_a_hostile_card_is_named_and_the_weights_still_load(hostile, trained):
    path, says = hostile
    with pytest.raises(mc.CardError, match=re.escape(says)):
        mc.read_card(path)
    assert mc.card_for_display(path)[0] is None and says in mc.card_for_display(path)[1]
    model = load_checkpoint(path)[0]
    good = load_checkpoint(trained / "a" / "model_final.safetensors")[0]
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), good.state_dict().values()))


@pytest.mark.parametrize("kind", ["wrong type", "not JSON"])  # each command costs seconds: two of the three
def test_info_and_record_on_a_hostile_card(kind, trained, tmp_path_factory):
    path, says = _hostile_file(kind, trained, tmp_path_factory)
    r = cli("info", "--checkpoint", path)
    assert r.returncode == 0 and says in r.stderr and "warning" in r.stderr
    assert "model card" in r.stdout and "not shown" in r.stdout
    sha = file_sha256(path)
    r = cli("eval", "--data", trained / "data", "--checkpoint", path, "--record")
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert file_sha256(path) == sha


# ------------------------------------------------------------------------------------------------ where a user looks


def test_the_shipped_card_agrees_with_the_readme():
    card = mc.read_card(default_checkpoint_path())
    assert card["training_data"]["kind"] == "synthetic" and card["training_data"]["seeds"] == [1000]
    assert card["training_data"]["samples"] == 11_500 and len(card["training"]["runs"]) == 6
    readme = (ROOT / "README.md").read_text()
    readme_section = readme[readme.index("## The default checkpoint") :].split("\n## ", 1)[0]
    training = (ROOT / "docs" / "training.md").read_text()
    log = training[training.index("## The default checkpoint: how it was made") :]
    steps = [f"--steps {run['steps']} " for run in card["training"]["runs"]]
    assert all(s in log for s in steps), steps  # every run's command is in the training log
    assert "--steps 8800 " in log  # the fifth run's first command, cut at step 5,000 and resumed with 7700
    first = card["heldout"][0]
    assert first["data"]["seeds"] == [424242] and first["data"]["samples"] == 300
    second = card["heldout"][1]
    for section in (readme_section, log):  # the held-out table in the README and in the log agree with the card
        for cls, aps in first["AP"].items():
            row = f"| {cls} | {aps['0.5']:.3f} | {aps['1.0']:.3f} | {aps['1.5']:.3f} | {aps['mean']:.3f} |"
            assert row in section, row
        assert f"**{first['mAP']:.3f}**" in section
        assert second["data"]["seeds"] == [31337] and re.search(rf"mAP\s+{second['mAP']:.3f} ", section)
    assert "trained from scratch on clean synthetic scenes only" in readme_section
    assert "collapses on rich scenes" in readme_section and "0.054" in readme_section
    assert "not for real camera images" in card["limitations"] and "convert-nuscenes" in card["real_model"]


def test_info_shows_the_shipped_card():
    r = cli("info", "--checkpoint", "embedded", "--json")
    assert r.returncode == 0, r.stderr
    card = json.loads(r.stdout)["model_card"]
    assert card["training_data"]["kind"] == "synthetic" and card == mc.read_card(default_checkpoint_path())
    table = cli("info", "--checkpoint", "embedded").stdout
    assert "model card: training data" in table and "synthetic, 11,500 samples, seed 1000" in table


def test_info_shows_the_runs_that_trained_the_checkpoint_and_the_preset_recipe_under_its_name():
    card = mc.read_card(default_checkpoint_path())
    r = cli("info", "--checkpoint", "embedded", "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["trained_with"] == card["training"]["runs"] and "recipe" not in got
    assert {run["batch_size"] for run in got["trained_with"]} == {4}  # what trained it: batch 4, never 64
    assert got["preset_recipe"] == {"preset": "nano", "batch_size": 4, "lr": 1e-3, "epochs": 10.0,
                                    "warmup_iters": 100, "photometric": True, "grid_mask": False}  # fmt: skip
    table = cli("info", "--checkpoint", "embedded").stdout
    assert re.search(r"^recipe of preset nano +batch 4 \(global\), lr 0.001, .*GridMask off$", table, re.M), table
    last = re.search(r"^model card: trained: run 6 +(.*)$", table, re.M).group(1)
    assert last.startswith("7,200 steps, 11,500 samples, batch 4 (1 process), lr 0.0006, bf16 autocast, EMA 0.999")
    assert "batch_size 64" not in table and "GridMask on" not in table and "{" not in table
    preset_only = cli("info", "--preset", "paper-r50-long", "--json")
    recipe = json.loads(preset_only.stdout)["preset_recipe"]
    assert (recipe["preset"], recipe["batch_size"], recipe["grid_mask"]) == ("paper-r50-long", 64, True)
    assert "trained_with" not in json.loads(preset_only.stdout)  # a preset was trained by nothing yet


def test_info_of_a_new_checkpoint_shows_its_recorded_warmup_and_augmentation(trained):
    table = cli("info", "--checkpoint", trained / "b" / "model_final.safetensors").stdout
    runs = re.findall(r"^model card: trained: run (\d) +(.*)$", table, re.M)
    assert [n for n, _ in runs] == ["1", "2"], table
    assert "warm-up 100, photometric jitter on, GridMask off, fp32" in runs[1][1]
    assert runs[0][1].endswith("from scratch") and "from model_final.safetensors (sha256 " in runs[1][1]
    assert re.search(r"^recipe of preset tiny +none: 'tiny' is not a built-in preset$", table, re.M), table
    from scalablemap.model.checkpoint import save_checkpoint

    model, cfg, _ = load_checkpoint(trained / "a" / "model_final.safetensors")
    bare = save_checkpoint(trained / "bare.safetensors", model, cfg)  # no card
    table = cli("info", "--checkpoint", bare).stdout
    assert re.search(r"^model card: trained +not recorded", table, re.M), table


def test_v1_model_shows_the_shipped_card():
    pytest.importorskip("fastapi")
    from scalablemap.service.testing import ServerThread

    with ServerThread(max_batch_size=1, max_wait_ms=1) as st:
        info = httpx.get(st.url + "/v1/model", timeout=60).json()
    card = info["model_card"]
    assert card["training_data"]["kind"] == "synthetic" and "model_card_error" not in info
    assert "demos, tests" in card["intended_use"] and "not for real camera images" in card["limitations"]


def test_v1_model_names_a_malformed_card_and_keeps_serving(trained, tmp_path_factory):
    pytest.importorskip("fastapi")
    from scalablemap.model.inference import Predictor
    from scalablemap.service.testing import ServerThread

    path, says = _hostile_file("huge", trained, tmp_path_factory)  # one server: the card the most work to refuse
    with ServerThread(
        predictor_factory=lambda s: Predictor.load(checkpoint=path, device="cpu"), max_batch_size=1
    ) as st:
        info = httpx.get(st.url + "/v1/model", timeout=60).json()
        ready = httpx.get(st.url + "/readyz", timeout=60)
    assert info["model_card"] is None and says in info["model_card_error"]
    assert ready.status_code == 200
