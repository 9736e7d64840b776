"""Install steps in clean virtual environments (what the Dockerfiles and the README do), not the dev env.

1. `pip install .` alone (the client's base dependencies): `scalablemap.client` imports without torch or FastAPI
   being installed at all, and `scalablemap label` runs against a live (stand-in) server.
2. The Dockerfiles' `pip install -c constraints.txt ".[serve]"` (a regular, non-editable install): the service
   and the model import, and the embedded default checkpoint is inside the installed package.
"""

import os
import subprocess
import sys
import json
from pathlib import Path

import pytest
from synth_util import make_synth

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _venv(path: Path) -> Path:
    subprocess.run([sys.executable, "-m", "venv", str(path)], check=True)
    return path / "bin"


def _pip(bindir: Path, *args, timeout=900):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    res = subprocess.run([str(bindir / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    if res.returncode != 0 and ("Could not find a version" in res.stderr or "No matching distribution" in res.stderr):
        pytest.skip(f"package index unreachable: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def test_client_only_install_labels_against_a_live_server(tmp_path):
    from scalablemap.client.testing import StandInServer

    bindir = _venv(tmp_path / "venv")
    _pip(bindir, "-c", "constraints.txt", str(ROOT))
    probe = ("import importlib.util, sys; import scalablemap.client, scalablemap.client.label; "
             "assert importlib.util.find_spec('torch') is None, 'torch is installed'; "
             "assert importlib.util.find_spec('fastapi') is None, 'fastapi is installed'; "
             "print(scalablemap.client.__file__)")
    out = subprocess.run([str(bindir / "python"), "-c", probe], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "site-packages" in out.stdout  # the installed copy, not the checkout

    data = tmp_path / "data"
    make_synth(data, 3, 21)
    with StandInServer() as srv:
        res = subprocess.run([str(bindir / "scalablemap"), "label", "--manifest", str(data / "manifest.jsonl"),
                              "--server", srv.url, "--out", str(tmp_path / "labels"), "--concurrency", "2"],
                             capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    files = sorted((tmp_path / "labels").rglob("*.geojson"))
    assert len(files) == 3
    for f in files:
        doc = json.loads(f.read_text())
        assert doc["type"] == "FeatureCollection" and doc["features"]


def test_serve_install_as_in_the_dockerfile(tmp_path):
    bindir = _venv(tmp_path / "venv")
    _pip(bindir, "-c", "constraints.txt", f"{ROOT}[serve]")
    probe = ("import scalablemap.service.app, scalablemap.model.inference\n"
             "from scalablemap.model.checkpoint import default_checkpoint_path, load_checkpoint\n"
             "p = default_checkpoint_path()\n"
             "assert p is not None and p.exists(), 'the default checkpoint is not installed'\n"
             "assert 'site-packages' in str(p), p\n"
             "model, cfg, meta = load_checkpoint(p)\n"
             "assert cfg.name == 'nano'\n"
             "print('ok', p)\n")
    out = subprocess.run([str(bindir / "python"), "-c", probe], capture_output=True, text=True, cwd=tmp_path,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    res = subprocess.run([str(bindir / "scalablemap"), "serve", "--help"], capture_output=True, text=True,
                         cwd=tmp_path)
    assert res.returncode == 0 and "--max-batch-size" in res.stdout
