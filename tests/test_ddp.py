"""Data-parallel training under torchrun on CPU (gloo): two processes with per-process batch B follow the same
trajectory as one process with batch 2B over the same samples, and a resumed two-process run gets there too.

Both runs use `--precision fp64`. In float32 the two agree at step 1 (same loss to 1e-7) but then drift apart:
at initialisation many queries are near-tied in the Hungarian matching, and float32 differences in summation
order (gradients averaged over processes, BatchNorm sums over processes) flip some of those ties. In float64 the
forward outputs agree to ~1e-12, the matches do not flip, and the runs stay together.

Tolerance: max |w_2proc - w_1proc| <= 1e-4 over every saved weight and statistic after 4 AdamW steps (lr 1e-3),
observed ~1e-5 (weights are saved as float32). Two entries are left out, with reasons: `fusion.merge.0.bias` is
a conv bias followed by a training-mode BatchNorm, so its true gradient is exactly zero and AdamW turns the
rounding noise into steps of +-lr; `fusion.merge.1.running_mean` (that BatchNorm's statistic) follows that bias.
An error in sharding, augmentation seeding, BatchNorm statistics or loss normalisation moves weights by about
the learning rate (1e-3).
"""

import json
import os
import subprocess
import sys

import pytest
import torch
from synth_util import make_synth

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
    # a constant learning rate, so that a run stopped at step 2 and resumed to step 4 has the same schedule as
    # an uninterrupted 4-step run
    "optim.warmup_iters=0",
    "optim.min_lr_ratio=1.0",
]
TOL = 1e-4
ZERO_GRADIENT = {"fusion.merge.0.bias", "fusion.merge.1.running_mean"}  # see the module docstring


def _train_args(data, out, steps, batch, extra=()):
    args = ["train", "--preset", "nano", "--data", str(data), "--out", str(out), "--steps", str(steps)]
    args += ["--batch-size", str(batch), "--seed", "3", "--log-every", "1", "--ckpt-every", "2", "--no-progress"]
    args += ["--precision", "fp64"]
    for s in TINY:
        args += ["--set", s]
    return args + list(extra)


def _run(cmd):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _torchrun(nproc, args):
    return _run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
        + ["-m", "scalablemap.cli"]
        + args
    )


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp_synth")
    make_synth(out, 8, 11)
    return out


def test_two_processes_match_one_with_double_batch_and_resume(data, tmp_path):
    single, ddp = tmp_path / "single", tmp_path / "ddp"
    _run([sys.executable, "-m", "scalablemap.cli"] + _train_args(data, single, 4, 4))
    _torchrun(2, _train_args(data, ddp, 2, 2))  # stops at step 2 (epoch 0 of 2 steps) ...
    assert json.loads((ddp / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 2
    _torchrun(2, _train_args(data, ddp, 4, 2, ["--resume"]))  # ... and resumes into epoch 1
    a, b = _weights(single / "model_final.safetensors"), _weights(ddp / "model_final.safetensors")
    assert a.keys() == b.keys()
    diffs = {k: float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point()}
    assert ZERO_GRADIENT <= diffs.keys()
    worst = max((k for k in diffs if k not in ZERO_GRADIENT), key=diffs.get)
    assert diffs[worst] <= TOL, (worst, diffs[worst])
    # the weights moved by far more than the tolerance (from the seed's initialisation), so the check means something
    from scalablemap.model.checkpoint import load_checkpoint
    from scalablemap.model.network import build_model

    cfg = load_checkpoint(single / "model_final.safetensors")[1]
    torch.manual_seed(3)
    w0 = build_model(cfg)[0].state_dict()
    moved = sorted(float((a[k].double() - w0[k].double()).abs().max()) for k in diffs)
    assert moved[len(moved) // 2] > 10 * TOL  # the median tensor moved by more than 1e-3
    # BatchNorm statistics (backbone, SGFF merge) are global-batch statistics in both runs
    bn = [k for k in a if k.endswith("running_var")]
    assert bn and all(diffs[k] <= TOL for k in bn)
    # rank 0 alone wrote the log: one record per step, the resumed part appended
    recs = [json.loads(x) for x in (ddp / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3, 4] and all(r["processes"] == 2 for r in recs)
    ref = [json.loads(x) for x in (single / "metrics.jsonl").read_text().splitlines()]
    for r1, r2 in zip(ref, recs):
        assert r2["loss"] == pytest.approx(r1["loss"], rel=1e-4)
