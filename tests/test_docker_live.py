"""Real containers: docker/smoke.sh builds the CPU image (without a registry), runs it and checks it, then runs
docker/compose.yaml (replicas behind nginx). Needs a Docker daemon; skips with the reason otherwise.

.ci/run starts the daemon first where it can (docker/ensure-dockerd.sh). Cold (no base image, no layer cache)
the script takes a few minutes on two cores; see docker/smoke.sh for what each step checks.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "docker" / "smoke.sh"
LOCAL_BASE = "scalablemap-base:bookworm"
TIMEOUT_S = 3600  # generous: a cold build on a slow machine; the script bounds each of its own steps


def _docker_ok(*args: str, timeout: float = 30) -> bool:
    try:
        return subprocess.run(["docker", *args], capture_output=True, timeout=timeout).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _skip_reason() -> str | None:
    if shutil.which("docker") is None:
        return "no docker client on PATH (Debian: apt-get install docker.io; docker/ensure-dockerd.sh does it as root)"
    if not _docker_ok("info"):
        return "no Docker daemon answers `docker info` (start one: docker/ensure-dockerd.sh)"
    if shutil.which("python3") is None:
        return "docker/smoke.sh needs python3 on PATH"
    base = os.environ.get("SMOKE_BASE_IMAGE", LOCAL_BASE)
    if base == LOCAL_BASE and not _docker_ok("image", "inspect", LOCAL_BASE):
        if shutil.which("debootstrap") is None:
            return f"no {LOCAL_BASE} image and no debootstrap to make it (apt-get install debootstrap)"
        if os.geteuid() != 0:
            return f"no {LOCAL_BASE} image, and docker/local-base.sh (debootstrap) needs root"
    if not (_docker_ok("compose", "version") or shutil.which("docker-compose")):
        return "neither `docker compose` nor docker-compose is installed (Debian: apt-get install docker-compose)"
    return None


@pytest.mark.slow
def test_smoke_script_builds_runs_and_load_balances_the_cpu_image():
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    # own session: on a timeout the whole tree gets SIGTERM, and the script's exit trap removes its containers
    proc = subprocess.Popen(
        ["bash", str(SMOKE)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            stdout, stderr = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            stdout, stderr = proc.communicate()
        pytest.fail(f"docker/smoke.sh ran past {TIMEOUT_S} s:\n{(stdout + stderr)[-4000:]}")
    out = stdout + stderr
    assert proc.returncode == 0, f"docker/smoke.sh exited {proc.returncode}:\n{out[-6000:]}"
    lines = [ln for ln in stdout.splitlines() if ln.startswith("smoke-summary: ")]
    assert lines, f"no summary line:\n{out[-3000:]}"
    s = json.loads(lines[-1].removeprefix("smoke-summary: "))
    print(json.dumps(s, indent=1))  # image size and build times in the test log (pytest -s / on failure)
    assert s["image_bytes"] > 0 and s["cpu_build_s"] >= 0
    # HEALTHCHECK healthy, a real prediction with features, from the embedded checkpoint
    assert s["healthy_after_s"] >= 0
    assert s["predict"]["ok"] and s["predict"]["features"] >= 1 and s["predict"]["model"]["weights"] == "checkpoint"
    # PID 1 is the server, non-root
    assert s["pid1"].startswith("uid 1000 1000 1000 1000") and "scalablemap serve" in s["pid1"]
    # SIGTERM under load: every request sent before the signal answered, exit 0 within the grace period
    d = s["drain"]
    assert d["ok"] and d["exit_code"] == 0 and d["unfinished_at_sigterm"] >= 1
    assert d["answered_200_before"] == d["sent_before_sigterm"] and d["stop_s"] < d["grace_s"]
    # compose: more than one replica answered, each request exactly once; replicas exit 0 on stop
    assert s["spread"]["ok"] and s["spread"]["replicas_that_answered"] >= 2
    assert s["compose_stop_exit_codes"] == "0"
