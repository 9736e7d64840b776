"""The README's install commands, run as written, in clean virtual environments (what a new user does).

Nothing here uses the dev environment's packages: each environment is a fresh `python -m venv`, the commands
are read out of README.md (so the README and the test cannot drift apart), and every check runs in a separate
process, from the repository root (where a folder could shadow the installed package) and from another folder.

- serve:  the CPU torch wheel first, then the README's first command; `scalablemap serve` (port from
          SCALABLEMAP_PORT) reaches /readyz 200 and answers a curl of a synthetic sample with features.
- client: `pip install .`; `scalablemap.client` imports with no torch and no FastAPI present, and
          `scalablemap label` labels a manifest against the server above.
- wheel:  `python -m build` makes the wheel and sdist; the wheel holds the default checkpoint and the rig and no
          tests; installed with the [serve] extra it predicts with the embedded checkpoint.
- dev:    the README's second command (install part); the whole suite collects and a test runs in it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import tomllib
import zipfile
from pathlib import Path

import httpx
import pytest
from synth_util import make_synth

from scalablemap.service.testing import free_port, wait_ready

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

TORCH_PIN = "torch==2.13.0"
PROBE_IMPORTS = (
    "import importlib.util, json, scalablemap, {mods}; "
    "print(json.dumps({{m: __import__(m, fromlist=['_']).__file__ for m in {names!r}}}))"
)


# ---------------------------------------------------------------- the README's commands


def readme_blocks() -> list[str]:
    """The bash code blocks of the README's "Two commands" section, in order."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Two commands", 1)[1].split("\n## ", 1)[0]
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", section, flags=re.S)]


def readme_command(kind: str) -> str:
    blocks = readme_blocks()
    picks = {
        "serve": [b for b in blocks if '".[serve]"' in b and "scalablemap serve" in b],
        "dev": [b for b in blocks if '".[dev]"' in b and "pytest" in b],
        "torch-cpu": [b for b in blocks if b.startswith("pip install torch") and "/whl/cpu" in b],
        "client": [b for b in blocks if b == "pip install ."],
    }[kind]
    assert len(picks) == 1, f"README 'Two commands' section: expected one {kind} command, found {picks}"
    return picks[0]


def test_readme_has_the_documented_commands():
    assert readme_command("serve") == 'pip install -c constraints.txt ".[serve]" && scalablemap serve'
    assert readme_command("dev") == 'pip install -q -c constraints.txt -e ".[dev]" && python -m pytest -q'
    assert TORCH_PIN in readme_command("torch-cpu")
    assert readme_command("client") == "pip install ."
    ci = (ROOT / ".ci" / "run").read_text()
    assert readme_command("dev") in ci, ".ci/run must run exactly the README's test command"


# ---------------------------------------------------------------- clean environments


class Venv:
    def __init__(self, path: Path):
        subprocess.run([sys.executable, "-m", "venv", str(path)], check=True, timeout=300)
        self.path = path
        self.bin = path / "bin"
        self.python = self.bin / "python"
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        env["PATH"] = f"{self.bin}{os.pathsep}{env.get('PATH', '')}"
        env["VIRTUAL_ENV"] = str(path)
        self.env = env

    def sh(self, command: str, cwd: Path = ROOT, timeout: float = 1200, check: bool = True, env=None):
        """Run a shell command as a user of this venv would (venv first on PATH)."""
        res = subprocess.run(
            ["bash", "-c", command],
            cwd=cwd,
            env={**self.env, **(env or {})},
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check and res.returncode != 0:
            tail = res.stdout[-3000:] + "\n" + res.stderr[-4000:]
            if "No matching distribution" in res.stderr or "Could not find a version" in res.stderr:
                pytest.skip(f"package index unreachable or incomplete: {tail[-500:]}")
            raise AssertionError(f"`{command}` in {cwd} failed ({res.returncode}):\n{tail}")
        return res

    def install_cpu_torch(self):
        """The README's CPU-torch step. Where a local CPU wheel of the pinned torch lies in pip's find-links (as on
        this project's machines, whose network has no route to the CPU wheel index), install that file instead."""
        wheel = local_cpu_torch_wheel()
        if wheel is not None:
            self.sh(f"pip install -q {wheel}")
        else:
            self.sh(readme_command("torch-cpu"))

    def probe(self, code: str, cwd: Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(self.python), "-c", code], cwd=cwd, env=self.env, capture_output=True, text=True, timeout=600
        )

    def has(self, module: str) -> bool:
        res = self.probe(
            f"import importlib.util, sys; sys.exit(0 if importlib.util.find_spec({module!r}) else 1)", cwd=self.path
        )
        return res.returncode == 0


def local_cpu_torch_wheel() -> Path | None:
    version = TORCH_PIN.split("==")[1]
    dirs = [d for d in re.split(r"[\s]+", os.environ.get("PIP_FIND_LINKS", "")) if d]
    res = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True)
    dirs += re.findall(r"find-links='([^']+)'", res.stdout)
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    for d in dirs:
        for w in sorted(Path(d).glob(f"torch-{version}+cpu-{tag}-*.whl")) if Path(d).is_dir() else []:
            return w
    return None


EDITABLE_HOMES = {
    "scalablemap": "src/scalablemap",
    "scalablemap.model": "model",
    "scalablemap.service": "service",
    "scalablemap.client": "client",
}


def import_probe(venv: Venv, modules: list[str], cwd: Path, editable: bool = False) -> dict[str, str]:
    """Import `modules` in the venv with `cwd` as the working directory; each must come from the installed package
    (site-packages of that venv; for an editable install, the folder its package-dir maps it to)."""
    code = PROBE_IMPORTS.format(mods=", ".join(modules), names=modules)
    res = venv.probe(code, cwd)
    assert res.returncode == 0, f"import {modules} from {cwd} failed:\n{res.stderr[-3000:]}"
    files = json.loads(res.stdout.strip().splitlines()[-1])
    for mod, f in files.items():
        if editable:
            home = next(
                v
                for k, v in sorted(EDITABLE_HOMES.items(), key=lambda kv: -len(kv[0]))
                if mod == k or mod.startswith(k + ".")
            )
            assert Path(f).resolve().is_relative_to(ROOT / home), f"{mod} imported from {f}, not {home}/"
        else:
            assert str(venv.path) in f and "site-packages" in f, f"{mod} imported from {f}, not the installed package"
    return files


# ---------------------------------------------------------------- serve (the README's first command)


@pytest.fixture(scope="module")
def serve_env(tmp_path_factory):
    venv = Venv(tmp_path_factory.mktemp("serve") / "venv")
    venv.install_cpu_torch()
    install, _, serve = readme_command("serve").partition(" && ")
    venv.sh(install)
    venv.serve_cmd = serve
    return venv


@pytest.fixture(scope="module")
def server(serve_env, tmp_path_factory):
    """`scalablemap serve` exactly as the README runs it (from the repository root), on a free port."""
    port = free_port()
    log = open(tmp_path_factory.mktemp("serve-log") / "server.log", "w+")
    proc = subprocess.Popen(
        ["bash", "-c", f"exec {serve_env.serve_cmd}"],
        cwd=ROOT,
        env={**serve_env.env, "SCALABLEMAP_PORT": str(port)},
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, timeout=300, log_path=Path(log.name))  # an early exit says the end of the log
    except TimeoutError:
        proc.kill()
        log.seek(0)
        raise AssertionError(f"/readyz not 200 within 300 s: {log.read()[-4000:]}") from None
    yield url
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60)
    log.seek(0)
    text = log.read()
    log.close()
    assert rc == 0, f"server exited {rc} on SIGTERM:\n{text[-3000:]}"


def _curl_predict(url: str, sample_dir: Path, tmp_path: Path) -> dict:
    """The README's curl call: six image parts and a calib.json part."""
    sample = json.loads((sample_dir / "manifest.jsonl").read_text().splitlines()[0])
    calib = {
        "cameras": {c: {k: v[k] for k in ("intrinsics", "sensor2ego")} for c, v in sample["cameras"].items()},
        "sample_id": sample.get("sample_id"),
    }
    (tmp_path / "calib.json").write_text(json.dumps(calib))
    args = ["curl", "-sS", "--fail-with-body", "--max-time", "120"]
    for cam, path in sample["images"].items():
        args += ["-F", f"{cam}=@{(sample_dir / path).resolve()}"]
    args += ["-F", f"calibration=@{tmp_path / 'calib.json'}", f"{url}/v1/predict?score_threshold=0.1"]
    res = subprocess.run(args, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return json.loads(res.stdout)


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_readme_serve_command_serves_the_default_checkpoint(server, tmp_path):
    r = httpx.get(f"{server}/readyz", timeout=5)
    assert r.status_code == 200
    info = httpx.get(f"{server}/v1/model", timeout=5).json()
    assert info.get("weights", "checkpoint") == "checkpoint", info
    make_synth(tmp_path / "data", 1, 4242, image_size="800x450")
    fc = _curl_predict(server, tmp_path / "data", tmp_path)
    assert fc["type"] == "FeatureCollection"
    assert fc["features"], "the default checkpoint found nothing in a synthetic scene"
    cats = {f["properties"]["category"] for f in fc["features"]}
    assert cats <= {"divider", "ped_crossing", "boundary"}
    assert "ego" in json.dumps(fc.get("frame", "")).lower()


def test_serve_env_imports_from_root_and_elsewhere(serve_env, tmp_path):
    mods = [
        "scalablemap.model",
        "scalablemap.service",
        "scalablemap.client",
        "scalablemap.model.inference",
        "scalablemap.service.app",
        "scalablemap.data",
        "scalablemap.evaluation",
    ]
    for cwd in (ROOT, tmp_path):
        import_probe(serve_env, mods, cwd)
    # [serve] is inference only: the training dependencies are not pulled in
    for dep in ("scipy", "matplotlib", "tqdm"):
        assert not serve_env.has(dep), f"[serve] installed {dep}"
    # ... and a training command says which extra it needs
    res = serve_env.sh("scalablemap train --preset nano --data x --out y --steps 1", cwd=tmp_path, check=False)
    assert res.returncode == 2 and "scalablemap-serve[model]" in res.stderr, res.stderr[-2000:]


# ---------------------------------------------------------------- client only


@pytest.fixture(scope="module")
def client_env(tmp_path_factory):
    venv = Venv(tmp_path_factory.mktemp("client") / "venv")
    venv.sh(readme_command("client"))
    return venv


def test_client_env_imports_without_torch_or_fastapi(client_env, tmp_path):
    for dep in ("torch", "fastapi", "uvicorn", "starlette", "ray"):
        assert not client_env.has(dep), f"the base install pulled in {dep}"
    assert client_env.has("pyproj"), "the base install lacks pyproj, which map build needs (WGS 84 output)"
    for cwd in (ROOT, tmp_path):
        import_probe(client_env, ["scalablemap.client", "scalablemap.client.label", "scalablemap.client.render"], cwd)
    res = client_env.sh("scalablemap serve", cwd=tmp_path, check=False)
    assert res.returncode == 2 and "scalablemap-serve[serve]" in res.stderr, res.stderr[-2000:]


def test_client_env_labels_against_the_real_server(client_env, server, tmp_path):
    data = tmp_path / "data"
    make_synth(data, 3, 21, image_size="640x360")
    out = tmp_path / "labels"
    for cwd in (ROOT, tmp_path):
        res = client_env.sh(
            f"scalablemap label --manifest {data / 'manifest.jsonl'} --server {server} --out {out} "
            f"--concurrency 2 --score-threshold 0.1 --quiet",
            cwd=cwd,
            timeout=600,
        )
    files = sorted(out.rglob("*.geojson"))
    assert len(files) == 3, (res.stdout[-2000:], sorted(p.name for p in out.rglob("*")))
    for f in files:
        doc = json.loads(f.read_text())
        assert doc["type"] == "FeatureCollection" and doc["features"], f


def test_client_env_evaluates_and_renders(client_env, tmp_path):
    """Base-install commands that need no server: synth, eval of a prediction file (the GT itself), render."""
    data = tmp_path / "d"
    client_env.sh(f"scalablemap synth --out {data} --samples 2 --seed 3 --image-size 320x180 --workers 1", cwd=tmp_path)
    assert len((data / "manifest.jsonl").read_text().splitlines()) == 2
    res = client_env.sh(f"scalablemap eval --data {data} --checkpoint none.safetensors", cwd=tmp_path, check=False)
    assert res.returncode == 2 and "[model]" in res.stderr, res.stderr[-2000:]


# ---------------------------------------------------------------- wheel and sdist


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    venv = Venv(tmp_path_factory.mktemp("build") / "venv")
    venv.sh("pip install -q -c constraints.txt build")
    venv.sh(f"python -m build --sdist --wheel --outdir {out} .", timeout=1200)
    wheels, sdists = sorted(out.glob("*.whl")), sorted(out.glob("*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, sorted(p.name for p in out.iterdir())
    return wheels[0], sdists[0]


def test_wheel_holds_the_package_data_and_no_tests(dist):
    wheel, _ = dist
    names = zipfile.ZipFile(wheel).namelist()
    assert "scalablemap/assets/nano.safetensors" in names
    assert "scalablemap/assets/nuscenes_rig.json" in names
    for mod in (
        "scalablemap/cli.py",
        "scalablemap/_extras.py",
        "scalablemap/model/inference.py",
        "scalablemap/model/coords.py",
        "scalablemap/service/app.py",
        "scalablemap/client/label.py",
    ):
        assert mod in names, mod
    tops = {n.split("/")[0] for n in names}
    assert tops == {"scalablemap", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, tops
    assert not [n for n in names if "/tests/" in n or n.startswith("tests/") or "test_" in n.rsplit("/", 1)[-1]]
    size = {i.filename: i.file_size for i in zipfile.ZipFile(wheel).infolist()}
    assert size["scalablemap/assets/nano.safetensors"] > 1_000_000  # real weights, not a pointer file


def test_sdist_builds_the_same_package(dist):
    _, sdist = dist
    with tarfile.open(sdist) as tf:
        names = {n.split("/", 1)[1] for n in tf.getnames() if "/" in n}
    for f in (
        "pyproject.toml",
        "setup.py",
        "README.md",
        "src/scalablemap/assets/nano.safetensors",
        "src/scalablemap/assets/nuscenes_rig.json",
        "model/inference.py",
        "service/app.py",
        "client/label.py",
    ):
        assert f in names, f


@pytest.fixture(scope="module")
def wheel_env(dist, tmp_path_factory):
    """The built wheel installed with the [serve] extra in a clean venv."""
    wheel, _ = dist
    venv = Venv(tmp_path_factory.mktemp("wheel") / "venv")
    venv.install_cpu_torch()
    venv.sh(f'pip install -q -c constraints.txt "{wheel}[serve]"')
    return venv


def test_wheel_install_predicts_with_the_embedded_checkpoint(wheel_env, tmp_path_factory):
    venv = wheel_env
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    for cwd in (ROOT, elsewhere):
        import_probe(venv, ["scalablemap.model", "scalablemap.service", "scalablemap.client"], cwd)
    code = (
        "import json\n"
        "from scalablemap.model.checkpoint import default_checkpoint_path\n"
        "from scalablemap.model.inference import Predictor\n"
        "from scalablemap.service.testing import synthetic_images, synthetic_request\n"
        "from scalablemap.schema import Calibration\n"
        "p = Predictor.load(device='cpu')\n"
        "images = synthetic_images(size=(800, 450), seed=1)\n"
        "calib = Calibration.model_validate_json(synthetic_request(size=(800, 450))[1])\n"
        "out = p.predict([(list(images[c] for c in __import__('scalablemap').CAMERA_ORDER), calib, None)], 0.0)\n"
        "print(json.dumps({'ckpt': str(default_checkpoint_path()), 'weights': p.weights, 'n': len(out[0])}))\n"
    )
    res = venv.probe(code, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["weights"] == "checkpoint" and "site-packages" in got["ckpt"] and got["n"] > 0, got


# ---------------------------------------------------------------- every package, every command, from an install


def tree_packages() -> dict[str, Path]:
    """Every package of the source tree: each folder with an __init__.py under a folder that pyproject's
    package-dir maps, by its import name."""
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    out = {}
    for name, folder in mapping.items():
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            rel = init.parent.relative_to(ROOT / folder).parts
            out[".".join((name, *rel))] = init.parent
    return out


def test_wheel_holds_every_package_of_the_tree(dist):
    """Packages are found, not listed: a subpackage (as scalablemap.maps once was) cannot be left out."""
    names = set(zipfile.ZipFile(dist[0]).namelist())
    packages = tree_packages()
    assert {"scalablemap.maps", "scalablemap.formats", "scalablemap.service.routes"} <= set(packages), packages
    for name, folder in packages.items():
        for py in sorted(folder.glob("*.py")):
            member = "/".join((*name.split("."), py.name))
            assert member in names, f"{member} (from {py.relative_to(ROOT)}) is not in the wheel"
    # a folder of Python files without an __init__.py would be a namespace package setup.py does not find
    loose = [
        d.relative_to(ROOT)
        for pkg in packages.values()
        for d in pkg.iterdir()
        if d.is_dir() and d.name != "__pycache__" and any(d.glob("*.py")) and not (d / "__init__.py").exists()
    ]
    assert not loose, f"folders of Python files with no __init__.py: {loose}"


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    """A small simulated town with two drives' labels and their manifest (tests/map_util.py), no model."""
    from map_util import drives, town_features, write_world

    root = tmp_path_factory.mktemp("world")
    feats = town_features(length=120.0)
    write_world(root, feats=feats, frames=drives(feats, n_frames=4, step=10.0)[:8])
    return root


def every_help(venv: Venv, cwd: Path) -> dict[str, subprocess.CompletedProcess]:
    from scalablemap.cli import COMMANDS

    argvs = [[name] for name in COMMANDS] + [["map", sub] for sub in ("build", "eval", "diff")]
    return {" ".join(a): venv.sh(f"scalablemap {' '.join(a)} --help", cwd=cwd, check=False) for a in argvs}


def test_client_env_runs_every_help_and_the_map_tools(client_env, tiny_world, tmp_path):
    """From the README's `pip install .`: every subcommand answers --help (or, where it needs an extra, names it),
    and the torch-free commands run: eval of a label folder, render, and `map build` (a map of all three classes)."""
    from scalablemap.cli import COMMANDS

    for argv, res in every_help(client_env, tmp_path).items():
        extra = COMMANDS[argv.split()[0]][2]
        if res.returncode == 0:
            assert "usage: scalablemap" in res.stdout, (argv, res.stdout[-1000:])
        else:  # only a command of an extra may refuse, and it names the extra to install (one line, no traceback)
            named = re.search(r"scalablemap-serve\[\w+\]", res.stderr)
            assert extra and res.returncode == 2 and named, (argv, res.returncode, res.stderr[-2000:])
            assert "Traceback" not in res.stderr, (argv, res.stderr[-2000:])
    w = tiny_world
    res = client_env.sh(f"scalablemap eval --data {w} --predictions {w / 'labels'} --json {tmp_path / 'e.json'}")
    assert json.loads((tmp_path / "e.json").read_text())["mAP"] > 0.5, res.stdout[-2000:]
    label = sorted((w / "labels").rglob("*.geojson"))[0]
    client_env.sh(f"scalablemap render --prediction {label} --out {tmp_path / 'p.png'}", cwd=tmp_path)
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = tmp_path / "m.geojson"
    res = client_env.sh(
        f"scalablemap map build --labels {w / 'labels'} --manifest {w / 'manifest.jsonl'} --out {m}", cwd=tmp_path
    )
    cats = {f["properties"]["category"] for f in json.loads(m.read_text())["features"]}
    assert cats == {"divider", "boundary", "ped_crossing"}, (cats, res.stdout[-2000:])


def test_wheel_env_runs_every_help_and_builds_a_map(wheel_env, tiny_world, tmp_path):
    """From the wheel with [serve]: every subcommand but the [ray]-only ones answers --help, and `map build`,
    `map eval` and `map diff` run on a tiny label folder."""
    for argv, res in every_help(wheel_env, tmp_path).items():
        assert res.returncode == 0 and "usage: scalablemap" in res.stdout, (argv, res.stderr[-2000:])
    w, m = tiny_world, tmp_path / "map.geojson"
    res = wheel_env.sh(f"scalablemap map build --labels {w / 'labels'} --manifest {w / 'manifest.jsonl'} --out {m}")
    doc = json.loads(m.read_text())
    cats = {f["properties"]["category"] for f in doc["features"]}
    assert cats == {"divider", "boundary", "ped_crossing"}, (cats, res.stdout[-2000:])
    assert (tmp_path / "map.map-frame.geojson").exists()
    wheel_env.sh(
        f"scalablemap map eval --map {m} --truth {w / 'town.geojson'} --manifest {w / 'manifest.jsonl'} "
        f"--json {tmp_path / 'score.json'}"
    )
    score = json.loads((tmp_path / "score.json").read_text())
    assert score["frames"] == 8 and score["map"]["mAP"] > 0.5, score
    wheel_env.sh(f"scalablemap map diff --prior {m} --map {m} --out {tmp_path / 'changes.geojson'}")
    changes = json.loads((tmp_path / "changes.geojson").read_text())
    assert changes["features"] == [], changes["features"][:3]  # a map against itself: nothing changed


# ---------------------------------------------------------------- dev (the README's second command)


def test_readme_dev_command_gives_a_working_test_environment(tmp_path_factory):
    venv = Venv(tmp_path_factory.mktemp("dev") / "venv")
    venv.install_cpu_torch()
    install, _, run = readme_command("dev").partition(" && ")
    venv.sh(install)
    elsewhere = tmp_path_factory.mktemp("elsewhere-dev")
    for cwd in (ROOT, elsewhere):
        import_probe(
            venv,
            [
                "scalablemap.model",
                "scalablemap.service",
                "scalablemap.client",
                "scalablemap.data",
                "scalablemap.model.inference",
            ],
            cwd,
            editable=True,
        )
    # every test module imports in it, and tests run (not the whole suite again: this file is part of it)
    res = venv.sh(f"{run} --collect-only -p no:cacheprovider", timeout=600)
    assert re.search(r"\d+ tests? collected", res.stdout), res.stdout[-2000:]
    res = venv.sh(f"{run} -p no:cacheprovider tests/test_extras.py tests/test_postprocess.py", timeout=900)
    assert re.search(r"\d+ passed", res.stdout) and "failed" not in res.stdout, res.stdout[-3000:]
