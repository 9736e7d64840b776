"""The A/B of issue 32: nano from scratch, lite from ImageNet (frozen as the preset says), lite from ImageNet with
every stage training, and the shipped default warm-started, on the same data with the same seed and steps.

    python bench/lite_ab.py start  --root /work/scratch/lite32    # (re)start every arm (resumes) + the evaluator
    python bench/lite_ab.py status --root /work/scratch/lite32    # the validation curves so far (table)
    python bench/lite_ab.py plot   --root /work/scratch/lite32 --out docs/images/lite_ab.png

ROOT/data holds the datasets (train-clean, train-rich, val-clean, val-rich; docs/benchmarks.md has the synth
commands). Every arm trains in ROOT/runs/ARM with `nice -n 19` and one thread, checkpointing every
--ckpt-every steps; `start` again continues each arm from its train state (`train --resume`). The evaluator
copies each new model_last (by its step) to ROOT/snapshots/ARM/step_N.safetensors, scores it with `scalablemap
eval` on val-clean and val-rich and appends {arm, step, hours, clean, rich} to ROOT/curves.jsonl.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

COMMON = ["--steps", "4000", "--batch-size", "4", "--seed", "0", "--no-progress", "--log-every", "25"]
ARMS: dict[str, list[str]] = {
    "nano-scratch": ["--preset", "nano"],
    "lite-frozen": ["--preset", "lite", "--backbone-weights", "imagenet"],
    "lite-all": ["--preset", "lite", "--backbone-weights", "imagenet", "--set", "frozen_stages=0"],
    "nano-warm": ["--preset", "nano", "--init", "embedded"],
}
TRAIN_SETS, VAL_SETS = ("train-clean", "train-rich"), ("val-clean", "val-rich")


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def start(root: Path, ckpt_every: int) -> None:
    data = root / "data"
    for arm, argv in ARMS.items():
        out = root / "runs" / arm
        out.mkdir(parents=True, exist_ok=True)
        cmd = ["nice", "-n", "19", sys.executable, "-m", "scalablemap.cli", "train", *argv, *COMMON]
        cmd += ["--ckpt-every", str(ckpt_every), "--out", str(out)]
        for name in TRAIN_SETS:
            cmd += ["--data", str(data / name)]
        if (out / "train_state.safetensors").exists():
            cmd.append("--resume")
        with open(out / "train.log", "a") as log:
            log.write(" ".join(cmd) + "\n")
            log.flush()
            subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)
    log = open(root / "evaluator.log", "a")
    cmd = ["nice", "-n", "19", sys.executable, __file__, "evaluate", "--root", str(root)]
    subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)


def _step_of(path: Path) -> int | None:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return int(json.loads((f.metadata() or {}).get("meta", "{}")).get("step", -1))  # the checkpoint's meta
    except Exception:  # being written
        return None


def _hours(path: Path) -> float | None:
    from scalablemap.model.card import read_card

    try:
        card = read_card(path)
        return round(card["training"]["runs"][-1]["wall_time_s"] / 3600.0, 3)
    except Exception:
        return None


def _done(root: Path) -> set[tuple[str, int]]:
    path = root / "curves.jsonl"
    if not path.exists():
        return set()
    return {(r["arm"], r["step"]) for r in map(json.loads, path.read_text().splitlines()) if r}


def evaluate_once(root: Path) -> bool:
    """Score every arm's newest checkpoint not yet scored; True when something was scored."""
    scored = False
    for arm in ARMS:
        last = root / "runs" / arm / "model_last.safetensors"
        step = _step_of(last) if last.exists() else None
        if step is None or step < 0 or (arm, step) in _done(root):
            continue
        snap = root / "snapshots" / arm / f"step_{step}.safetensors"
        snap.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(last, snap)
        if _step_of(snap) != step:
            snap.unlink()
            continue
        out = snap.with_suffix(".eval.json")
        cmd = [sys.executable, "-m", "scalablemap.cli", "eval", "--checkpoint", str(snap), "--json", str(out)]
        cmd += ["--data", *(str(root / "data" / v) for v in VAL_SETS)]
        if subprocess.run(cmd, capture_output=True, text=True, env=_env()).returncode != 0:
            continue
        res = json.loads(out.read_text())
        rec = {"arm": arm, "step": step, "hours": _hours(snap), **_maps(res)}
        with open(root / "curves.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        scored = True
    return scored


def _maps(res: dict) -> dict:
    """{clean, rich} mAP from `eval --json` over the two validation folders ({"sets": [...], ...})."""
    sets = res.get("sets", [])
    return {name: (sets[i].get("mAP") if i < len(sets) else None) for i, name in enumerate(("clean", "rich"))}


def evaluate_loop(root: Path, poll_s: float) -> None:
    while True:
        if not evaluate_once(root):
            time.sleep(poll_s)


def _curves(root: Path) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = {arm: [] for arm in ARMS}
    path = root / "curves.jsonl"
    for r in map(json.loads, path.read_text().splitlines() if path.exists() else []):
        rows.setdefault(r["arm"], []).append(r)
    return {a: sorted(v, key=lambda r: r["step"]) for a, v in rows.items()}


def status(root: Path) -> None:
    def f(v):
        return "-" if v is None else f"{v:.3f}"

    print(f"{'arm':14} {'step':>5} {'hours':>6} {'clean':>6} {'rich':>6}")
    for arm, rows in _curves(root).items():
        for r in rows:
            print(f"{arm:14} {r['step']:>5} {f(r.get('hours')):>6} {f(r.get('clean')):>6} {f(r.get('rich')):>6}")


def plot(root: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey="row")
    for arm, rows in _curves(root).items():
        if not rows:
            continue
        for i, which in enumerate(("clean", "rich")):
            pts = [(r["step"], r.get("hours"), r.get(which)) for r in rows if r.get(which) is not None]
            axes[i, 0].plot([p[0] for p in pts], [p[2] for p in pts], marker="o", label=arm)
            hp = [p for p in pts if p[1] is not None]
            axes[i, 1].plot([p[1] for p in hp], [p[2] for p in hp], marker="o", label=arm)
            axes[i, 0].set_ylabel(f"{which} validation mAP")
    axes[1, 0].set_xlabel("training steps (batch 4)")
    axes[1, 1].set_xlabel("training hours (1 thread, nice 19, shared 2-core EPYC)")
    axes[0, 0].legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("command", choices=["start", "evaluate", "status", "plot"])
    p.add_argument("--root", type=Path, default=Path("/work/scratch/lite32"))
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--poll", type=float, default=60.0)
    p.add_argument("--out", type=Path, default=Path("docs/images/lite_ab.png"))
    a = p.parse_args(argv)
    if a.command == "start":
        start(a.root, a.ckpt_every)
    elif a.command == "evaluate":
        evaluate_loop(a.root, a.poll)
    elif a.command == "status":
        status(a.root)
    else:
        plot(a.root, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
