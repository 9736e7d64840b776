"""Shared by tests: a small synthetic dataset written by the real `scalablemap synth` command."""

import subprocess
import sys


def make_synth(out, samples: int, seed: int, image_size: str = "320x180") -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "scalablemap.cli",
            "synth",
            "--out",
            str(out),
            "--samples",
            str(samples),
            "--seed",
            str(seed),
            "--image-size",
            image_size,
            "--workers",
            "1",
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
