"""No command prints a traceback for a user's mistake (issue 22, item 5).

For every command (serve, info, synth, convert-nuscenes, train, eval, label with both engines, render, bench):
a missing path, a mistyped option and an invalid value each exit with status 2 and a short sentence on stderr
that names the option, with no traceback and no output folder left behind. Each case runs the real
`scalablemap` entry point in a fresh folder, the way a user types it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

DATA = "data"  # a one-sample synthetic dataset, made once in the shared folder
PRED = "pred.geojson"  # a valid one-sample prediction file there


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli-errors")
    res = _cli(root, "synth", "--out", DATA, "--samples", "1", "--seed", "3", "--image-size", "160x90")
    assert res.returncode == 0, res.stderr
    sid = json.loads((root / DATA / "manifest.jsonl").read_text().splitlines()[0])["sample_id"]
    (root / PRED).write_text(json.dumps({"type": "FeatureCollection", "sample_id": sid, "features": []}))
    (root / "afile").write_text("not a folder")
    return root


def _cli(cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "scalablemap.cli", *argv]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)


M = f"{DATA}/manifest.jsonl"
SRV = "http://127.0.0.1:9"
TRAIN = ["train", "--preset", "nano", "--out", "run"]
# (command, kind) -> (argv, what stderr must name, a path that must not exist afterwards, the suggested option)
CASES = {
    ("serve", "missing"): (["serve", "--checkpoint", "nope.safetensors", "--port", "8799"], "--checkpoint", None, None),
    ("serve", "mistyped"): (["serve", "--prot", "8000"], "--prot", None, "--port"),
    ("serve", "invalid"): (["serve", "--port", "99999"], "--port", None, None),
    ("export", "missing"): (
        ["export", "--checkpoint", "nope.safetensors", "--format", "onnx", "--out", "x.onnx"],
        "--checkpoint",
        "x.onnx",
        None,
    ),
    ("export", "mistyped"): (
        ["export", "--checkpoint", "embedded", "--fromat", "onnx", "--out", "x.onnx"],
        "--fromat",
        "x.onnx",
        "--format",
    ),
    ("export", "invalid"): (
        ["export", "--checkpoint", "embedded", "--format", "onnx", "--out", "x.onnx", "--opset", "3"],
        "--opset",
        "x.onnx",
        None,
    ),
    ("info", "missing"): (["info", "--checkpoint", "nope.safetensors"], "--checkpoint", None, None),
    ("info", "mistyped"): (["info", "--prset", "nano"], "--prset", None, "--preset"),
    ("info", "invalid"): (["info", "--preset", "bogus"], "--preset", None, None),
    ("synth", "missing"): (["synth", "--out", "afile/ds", "--samples", "1"], "--out", None, None),
    ("synth", "mistyped"): (["synth", "--out", "s", "--smaples", "2"], "--smaples", "s", "--samples"),
    ("synth", "invalid"): (["synth", "--out", "s", "--image-size", "10x10"], "--image-size", "s", None),
    ("convert-nuscenes", "missing"): (
        ["convert-nuscenes", "--dataroot", "nope", "--out", "o"],
        "--dataroot",
        "o",
        None,
    ),
    ("convert-nuscenes", "mistyped"): (
        ["convert-nuscenes", "--dataroot", DATA, "--out", "o", "--splt", "val"],
        "--splt",
        "o",
        "--split",
    ),
    ("convert-nuscenes", "invalid"): (
        ["convert-nuscenes", "--dataroot", DATA, "--out", "o", "--version", "v2"],
        "--version",
        "o",
        None,
    ),
    ("train", "missing"): ([*TRAIN, "--data", "nodata", "--steps", "1"], "--data", "run", None),
    ("train", "mistyped"): ([*TRAIN, "--data", DATA, "--stesp", "1"], "--stesp", "run", "--steps"),
    ("train", "invalid"): ([*TRAIN, "--data", DATA, "--steps", "0"], "--steps", "run", None),
    ("eval", "missing"): (["eval", "--data", DATA, "--predictions", "nope.jsonl"], "--predictions", None, None),
    ("eval", "mistyped"): (["eval", "--data", DATA, "--predictons", PRED], "--predictons", None, "--predictions"),
    ("eval", "invalid"): (["eval", "--data", DATA, "--predictions", PRED, "--range", "abc"], "--range", None, None),
    ("label", "missing"): (
        ["label", "--manifest", "nope.jsonl", "--server", SRV, "--out", "l"],
        "--manifest",
        "l",
        None,
    ),
    ("label", "mistyped"): (
        ["label", "--manifest", M, "--server", SRV, "--out", "l", "--concurency", "2"],
        "--concurency",
        "l",
        "--concurrency",
    ),
    ("label", "invalid"): (
        ["label", "--manifest", M, "--server", SRV, "--out", "l", "--concurrency", "0"],
        "--concurrency",
        "l",
        None,
    ),
    ("label --engine ray", "missing"): (
        ["label", "--engine", "ray", "--manifest", "nope.jsonl", "--out", "l"],
        "--manifest",
        "l",
        None,
    ),
    ("label --engine ray", "mistyped"): (
        ["label", "--engine", "ray", "--manifest", M, "--out", "l", "--num-actros", "1"],
        "--num-actros",
        "l",
        "--num-actors",
    ),
    ("label --engine ray", "invalid"): (
        ["label", "--engine", "ray", "--manifest", M, "--out", "l", "--server", "notaurl"],
        "--server",
        "l",
        None,
    ),
    ("render", "missing"): (
        ["render", "--prediction", "nope.geojson", "--out", "x.png"],
        "--prediction",
        "x.png",
        None,
    ),
    ("render", "mistyped"): (
        ["render", "--prediction", PRED, "--out", "x.png", "--sze", "90"],
        "--sze",
        "x.png",
        "--size",
    ),
    ("render", "invalid"): (
        ["render", "--prediction", PRED, "--out", "x.png", "--size", "-3"],
        "--size",
        "x.png",
        None,
    ),
    ("bench", "missing"): (["bench", "model", "--checkpoint", "nope.safetensors"], "--checkpoint", None, None),
    ("bench", "mistyped"): (["bench", "model", "--repeets", "1"], "--repeets", None, None),
    ("bench", "invalid"): (["bench", "model", "--repeats", "0"], "--repeats", None, None),
}
ENGINES = {
    "label --engine ray": "ray",
    "serve": "fastapi",
    "train": "torch",
    "info": "torch",
    "bench": "torch",
    "export": "torch",
}


@pytest.mark.parametrize("case", list(CASES), ids=[f"{c}-{k}" for c, k in CASES])
def test_a_mistake_is_a_sentence_with_status_2(workdir, case):
    command, _kind = case
    if command in ENGINES:
        pytest.importorskip(ENGINES[command])
    argv, named, absent, suggested = CASES[case]
    res = _cli(workdir, *argv)
    err = res.stderr.strip()
    assert res.returncode == 2, (res.returncode, res.stdout[-2000:], err[-2000:])
    assert "Traceback" not in res.stderr + res.stdout
    assert named in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert 1 <= len(lines) <= 2, err  # a sentence, not a usage block or a log
    assert len(err) < 600, err
    word = command.split()[0]  # one form for every command, argparse's: `scalablemap CMD[ SUB]: error: ...`
    assert any(ln.startswith(f"scalablemap {word}") and ": error: " in ln for ln in lines), err
    if suggested is not None:
        assert f"did you mean {suggested}?" in err, err
    if absent is not None:
        assert not (workdir / absent).exists(), f"{absent} was left behind"


def test_the_cases_cover_every_command():
    from scalablemap.cli import COMMANDS

    covered = {c.split()[0] for c, _ in CASES}
    assert covered >= set(COMMANDS) - {"map"}  # `map` belongs to the maps package's own tests
    for command in {c for c, _ in CASES}:
        assert {k for c, k in CASES if c == command} == {"missing", "mistyped", "invalid"}


def test_a_dataset_with_a_repeated_sample_id_is_refused_by_train_and_eval(workdir, tmp_path):
    """What a duplicating `synth --start` used to leave behind: train died with a traceback, eval refused it."""
    pytest.importorskip("torch")
    dup = tmp_path / "dup"
    dup.mkdir()
    line = (workdir / DATA / "manifest.jsonl").read_text().splitlines()[0]
    (dup / "manifest.jsonl").write_text(f"{line}\n{line}\n")
    for argv in (
        ["train", "--preset", "nano", "--data", str(dup), "--out", str(tmp_path / "run"), "--steps", "1"],
        ["eval", "--data", str(dup), "--predictions", str(workdir / PRED)],
    ):
        res = _cli(workdir, *argv)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
        assert "line 2" in res.stderr and "duplicate sample_id" in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


def test_train_never_writes_over_an_earlier_run(workdir, tmp_path):
    pytest.importorskip("torch")
    from scalablemap.cli import command_parser
    from scalablemap.training.cli import check_args

    run = tmp_path / "run"
    run.mkdir()
    for name in ("metrics.jsonl", "model_last.safetensors", "train_state.safetensors"):
        (run / name).write_text("an earlier run")
    (run / "notes.txt").write_text("mine")
    base = ["--preset", "nano", "--data", str(workdir / DATA), "--out", str(run), "--steps", "1"]
    res = _cli(workdir, "train", *base)
    assert res.returncode == 2 and "already holds a training run" in res.stderr and "--resume" in res.stderr
    assert "--overwrite" in res.stderr and (run / "metrics.jsonl").read_text() == "an earlier run"
    res = _cli(workdir, "train", *base, "--resume", "--overwrite")
    assert res.returncode == 2 and "exclude each other" in res.stderr
    _module, parser = command_parser("train")
    check_args(parser.parse_args([*base, "--overwrite"]))  # --overwrite clears the old run's files, only those
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]
