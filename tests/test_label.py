"""`scalablemap label`: file names, atomic writes, resume, exactly-once, failures, failover, SIGKILL midway."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from scalablemap.cli import main as cli_main
from scalablemap.client import MapPrediction
from scalablemap.client.label import label_manifest
from scalablemap.client.testing import StandInServer, write_synthetic_manifest
from scalablemap.labelfolder import (
    FAILURES_NAME,
    INDEX_NAME,
    load_index,
    output_path,
    remove_temp_files,
    safe_name,
    write_atomic,
)
from scalablemap.labeling import Progress

TRICKY = [
    "../../etc/passwd",
    "/abs/path",
    "a/b",
    "a\\b",
    "..",
    ".",
    "...",
    "",
    "CON",
    "con.txt",
    "nul",
    "LPT1.x",
    "x\x00y",
    "tab\there",
    "new\nline",
    " lead",
    "trail. ",
    "-rf",
    ".hidden",
    "a~b",
    "Scene-1",
    "scene-1",
    "ünïcødé",
    "日本",
    "a" * 600,
    "a" * 599 + "b",
    "ok_name-1.2",
    "a_b",
    "a/b/",
    "C:\\x",
    "~",
]


# --- names ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "sid, expected",
    [
        ("scene-0001_ab12", "scene-0001_ab12"),  # unchanged: no hash
        ("4f1c9e0a2b7d", "4f1c9e0a2b7d"),
        ("n015-2018-07-24.frame_07", "n015-2018-07-24.frame_07"),
    ],
)
def test_safe_name_keeps_clean_ids(sid, expected):
    assert safe_name(sid) == expected


@pytest.mark.parametrize("sid", [s for s in TRICKY if s])
def test_safe_name_cannot_escape(sid, tmp_path):
    name = safe_name(sid)
    assert name and "/" not in name and "\\" not in name and ".." not in name
    assert not name.startswith((".", "-")) and len(name) <= 140
    assert all(c.isascii() and (c.isalnum() or c in "._-~") for c in name)
    assert name.split(".")[0].upper() not in {"CON", "PRN", "AUX", "NUL", "LPT1", "COM1"}
    p = output_path(tmp_path, sid)
    assert p.parent == tmp_path and p.resolve().parent == tmp_path.resolve()
    if name != sid:
        assert "~" in name and len(name.rsplit("~", 1)[1]) == 12  # changed -> hashed


def test_safe_name_is_injective_and_readable():
    ids = [s for s in TRICKY if s] + ["a_b~" + "0" * 12, "a_b~c14cddc033f6"]
    names = [safe_name(s) for s in ids]
    assert len(set(names)) == len(names)
    assert len({n.lower() for n in names}) == len(names)  # also on case-insensitive file systems
    assert safe_name("../../etc/passwd").startswith("etc_passwd~")
    assert safe_name("ünïcødé").startswith("unic_de~")
    with pytest.raises(ValueError):
        safe_name("")


# --- files ---------------------------------------------------------------------------------------------------------
def test_write_atomic_leaves_no_temp(tmp_path):
    p = tmp_path / "x.geojson"
    write_atomic(p, b"{}")
    write_atomic(p, b'{"a": 1}')
    assert p.read_bytes() == b'{"a": 1}' and os.listdir(tmp_path) == ["x.geojson"]


def test_remove_temp_files_and_truncated_index(tmp_path):
    (tmp_path / ".s1.geojson.123.abcd.tmp").write_text("partial")
    (tmp_path / "s1.geojson").write_text("{}")
    (tmp_path / "notes.tmp").write_text("user file")  # not ours: kept
    assert remove_temp_files(tmp_path) == 1
    assert sorted(os.listdir(tmp_path)) == ["notes.tmp", "s1.geojson"]
    idx = tmp_path / INDEX_NAME
    idx.write_bytes(b'{"sample_id": "a", "status": "ok"}\n{"sample_id": "b", "status": "ok"}\n{"sample_id": "c", "st')
    assert load_index(idx) == {"a", "b"}
    assert idx.read_bytes().endswith(b'"b", "status": "ok"}\n')  # the cut line is gone


# --- runs ----------------------------------------------------------------------------------------------------------
def _check_exactly_once(out: Path, ids: list[str]):
    files = sorted(p.name for p in out.iterdir() if p.suffix == ".geojson")
    assert files == sorted(safe_name(s) + ".geojson" for s in ids)
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    lines = [json.loads(x) for x in (out / INDEX_NAME).read_text().splitlines()]
    assert sorted(d["sample_id"] for d in lines) == sorted(ids)  # one index line per sample
    for sid in ids:
        pred = MapPrediction.from_file(output_path(out, sid))
        assert pred.sample_id == sid and pred.frame["name"] == "ego" and pred.elements


def _run(manifest, servers, out, **kw):
    kw.setdefault("concurrency", 4)
    kw.setdefault("retries", 3)
    return asyncio.run(label_manifest(manifest, servers, out, **kw))


def test_label_two_servers_exactly_once(tmp_path):
    ids = [f"s{i}" for i in range(20)] + ["../evil", "a/b", "Upper"]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    out = tmp_path / "out"
    with StandInServer() as a, StandInServer() as b:
        s = _run(m, [a.url, b.url], out)
        assert s.success and s.ok == len(ids) and s.failed == 0
        assert a.state.predictions > 3 and b.state.predictions > 3  # both used
        assert a.state.predictions + b.state.predictions == len(ids)
        _check_exactly_once(out, ids)
        assert not (tmp_path / "evil.geojson").exists()
        again = _run(m, [a.url, b.url], out)
        assert again.success and again.ok == 0 and again.skipped == len(ids)
        assert a.state.predictions + b.state.predictions == len(ids)  # nothing re-sent
    _check_exactly_once(out, ids)
    idx = [json.loads(x) for x in (out / INDEX_NAME).read_text().splitlines()]
    assert {d["status"] for d in idx} == {"ok"} and all(d["server"] in (a.url, b.url) for d in idx)
    assert all(isinstance(d["ms"], float) for d in idx)


def test_resume_after_simulated_crash(tmp_path):
    ids = [f"s{i}" for i in range(8)]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    out = tmp_path / "out"
    out.mkdir()
    with StandInServer() as srv:
        # A previous run crashed: s0 done and indexed, s1 written but its index line lost, s2's line cut short,
        # s3 left only a temp file.
        _run(write_synthetic_manifest(tmp_path / "ds0", 3, ids=ids[:3]), [srv.url], out)
        lines = (out / INDEX_NAME).read_text().splitlines()
        by_id = {json.loads(x)["sample_id"]: x for x in lines}
        (out / INDEX_NAME).write_text(by_id["s0"] + "\n" + by_id["s2"][:25])
        (out / ".s3.geojson.999.dead.tmp").write_text('{"type": "Feat')
        before = srv.state.predictions
        s = _run(m, [srv.url], out)
        assert s.success and s.recovered == 2 and s.temp_removed == 1 and s.skipped == 3 and s.ok == 5
        assert srv.state.predictions - before == 5
    _check_exactly_once(out, ids)


def test_failures_are_logged_and_do_not_stop_the_run(tmp_path):
    ids = [f"s{i}" for i in range(6)]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    lines = m.read_text().splitlines()
    broken = json.loads(lines[2])
    broken["images"]["CAM_BACK"] = "images/missing.jpg"
    lines[2] = json.dumps(broken)
    lines.insert(4, '{"sample_id": "bad-line", "images": {}}')
    lines.insert(5, "not json")
    m.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    with StandInServer() as srv:
        srv.fail_next(422)  # the first request is refused by the server
        s = _run(m, [srv.url], out, concurrency=1)
    assert not s.success and s.failed == 4 and s.ok == 4
    fails = [json.loads(x) for x in (out / FAILURES_NAME).read_text().splitlines()]
    assert {f["sample_id"] for f in fails} == {"s0", "s2", "bad-line", None}
    f0 = next(f for f in fails if f["sample_id"] == "s0")
    assert f0["status"] == 422 and f0["error"] == "UnprocessableEntityError"
    assert "missing.jpg" in next(f for f in fails if f["sample_id"] == "s2")["reason"]
    assert any("invalid JSON" in f["reason"] for f in fails)
    bad = next(f for f in fails if f["sample_id"] == "bad-line")  # the manifest's error names line and field
    assert bad["line"] == 5 and bad["field"] and f"line 5, field {bad['field']}" in bad["reason"]
    assert all("line" in f for f in fails)
    # the rerun only retries what failed (the two bad lines stay bad)
    with StandInServer() as srv:
        s2 = _run(m, [srv.url], out)
    assert s2.ok == 1 and s2.skipped == 4 and s2.failed == 3
    assert len((out / FAILURES_NAME).read_text().splitlines()) == 3  # this run's failures only


def test_one_server_stopped_mid_run(tmp_path):
    ids = [f"s{i:02d}" for i in range(40)]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    out = tmp_path / "out"
    a, b = StandInServer(delay=0.01).start(), StandInServer(delay=0.01).start()
    stopped = threading.Event()

    def stopper():
        while not stopped.is_set():
            idx = out / INDEX_NAME
            if idx.exists() and len(idx.read_text().splitlines()) >= 8:
                b.stop()
                stopped.set()
            time.sleep(0.005)

    th = threading.Thread(target=stopper, daemon=True)
    th.start()
    try:
        s = _run(m, [a.url, b.url], out, retries=4)
    finally:
        stopped.set()
        th.join()
        a.stop()
    assert s.success, (out / FAILURES_NAME).read_text()
    assert s.by_server[a.url] > 0 and s.by_server[b.url] > 0
    _check_exactly_once(out, ids)


def test_progress_line():
    import io

    buf = io.StringIO()
    p = Progress(10, buf, interval=0)
    p.t0 -= 2.0
    for _ in range(4):
        p.add("ok")
    p.add("skipped")
    p.finish()
    last = buf.getvalue().strip().splitlines()[-1]
    assert "5/10" in last and "samples/s" in last and "ETA 0:00:" in last and "failed 0" in last


def test_cli_usage_errors(tmp_path, capsys):
    assert (
        cli_main(
            [
                "label",
                "--manifest",
                str(tmp_path / "nope.jsonl"),
                "--server",
                "http://127.0.0.1:9",
                "--out",
                str(tmp_path / "o"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    m = write_synthetic_manifest(tmp_path / "ds", 1)
    assert cli_main(["label", "--manifest", str(m), "--server", "ftp://x", "--out", str(tmp_path / "o")]) == 2


KEY = "k1-secret-key-123"


def _cli(m, url, out, *extra):
    return cli_main(["label", "--manifest", str(m), "--server", url, "--out", str(out), "--quiet", *extra])


def test_cli_refuses_a_key_on_argv(tmp_path, capsys, monkeypatch):
    """A key on the command line is visible in the process list: refused (exit 2) without touching the server,
    and the message names the two ways that are accepted (and never echoes the key)."""
    monkeypatch.delenv("SCALABLEMAP_API_KEY", raising=False)
    m = write_synthetic_manifest(tmp_path / "ds", 1)
    with StandInServer(api_key=KEY) as srv:
        assert _cli(m, srv.url, tmp_path / "o", "--api-key", KEY) == 2
        assert not [r for r in srv.requests if r["method"] == "POST"]
    err = capsys.readouterr().err
    assert "--api-key is not accepted" in err and "SCALABLEMAP_API_KEY" in err and "--api-key-file" in err
    assert KEY not in err
    assert not (tmp_path / "o").exists()


def test_cli_key_from_file_or_environment(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SCALABLEMAP_API_KEY", raising=False)
    m = write_synthetic_manifest(tmp_path / "ds", 2)
    key_file = tmp_path / "key"
    key_file.write_text(f"# the labeling key\n\n  {KEY}  \n")
    with StandInServer(api_key=KEY) as srv:
        assert _cli(m, srv.url, tmp_path / "o1") == 1  # no key: 401 for every sample
        assert _cli(m, srv.url, tmp_path / "o2", "--api-key-file", str(key_file)) == 0
        monkeypatch.setenv("SCALABLEMAP_API_KEY", KEY)
        assert _cli(m, srv.url, tmp_path / "o3") == 0
        posts = [r for r in srv.requests if r["method"] == "POST"]
    assert posts[-1]["headers"]["authorization"] == f"Bearer {KEY}"
    failure = json.loads((tmp_path / "o1" / FAILURES_NAME).read_text().splitlines()[0])
    assert failure["status"] == 401
    capsys.readouterr()
    empty = tmp_path / "empty"
    empty.write_text("# nothing\n\n")
    for path, needle in ((empty, "no key in it"), (tmp_path / "missing", "cannot read it")):
        assert _cli(m, "http://127.0.0.1:9", tmp_path / "o4", "--api-key-file", str(path)) == 2
        assert needle in capsys.readouterr().err
    spaced = tmp_path / "spaced"
    spaced.write_text("two words\n")
    assert _cli(m, "http://127.0.0.1:9", tmp_path / "o4", "--api-key-file", str(spaced)) == 2
    err = capsys.readouterr().err
    assert "whitespace" in err and "two words" not in err


def test_cli_label_and_exit_status(tmp_path, capsys):
    m = write_synthetic_manifest(tmp_path / "ds", 5)
    out = tmp_path / "out"
    with StandInServer() as srv:
        rc = cli_main(["label", "--manifest", str(m), "--server", srv.url, "--out", str(out), "--concurrency", "2"])
    err = capsys.readouterr().err
    assert rc == 0 and "labelled 5" in err and "samples/s" in err
    # a dead server: everything fails after retries, exit 1
    rc = cli_main(
        [
            "label",
            "--manifest",
            str(write_synthetic_manifest(tmp_path / "ds2", 2, ids=["x", "y"])),
            "--server",
            "http://127.0.0.1:9",
            "--out",
            str(out),
            "--retries",
            "0",
            "--quiet",
        ]
    )
    assert rc == 1


def test_sigkill_midway_then_rerun_exactly_once(tmp_path):
    ids = [f"k{i:03d}" for i in range(60)]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "scalablemap.cli",
        "label",
        "--manifest",
        str(m),
        "--out",
        str(out),
        "--concurrency",
        "4",
        "--quiet",
    ]
    with StandInServer(delay=0.03) as a, StandInServer(delay=0.03) as b:
        servers = ["--server", a.url, "--server", b.url]
        proc = subprocess.Popen(cmd + servers, stderr=subprocess.PIPE)
        idx = out / INDEX_NAME
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            if idx.exists() and len(idx.read_bytes().splitlines()) >= 12:
                break
            if proc.poll() is not None:
                pytest.fail(f"label exited early: {proc.stderr.read().decode()}")
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        proc.stderr.close()
        done_before = len([p for p in out.iterdir() if p.suffix == ".geojson"])
        assert 0 < done_before < len(ids)
        (out / ".k999.geojson.1.dead.tmp").write_text("{")  # as if killed mid-write
        rerun = subprocess.run(cmd + servers, capture_output=True, text=True, timeout=120)
        assert rerun.returncode == 0, rerun.stderr
        assert "temp files removed" in rerun.stderr
        assert a.state.predictions + b.state.predictions < len(ids) + 8  # finished ones were not redone
    _check_exactly_once(out, ids)


def test_sigterm_finishes_in_flight_then_exits_1(tmp_path):
    ids = [f"t{i:03d}" for i in range(40)]
    m = write_synthetic_manifest(tmp_path / "ds", len(ids), ids=ids)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "scalablemap.cli",
        "label",
        "--manifest",
        str(m),
        "--out",
        str(out),
        "--concurrency",
        "3",
        "--quiet",
    ]
    with StandInServer(delay=0.05) as srv:
        proc = subprocess.Popen(cmd + ["--server", srv.url], stderr=subprocess.PIPE, text=True)
        idx = out / INDEX_NAME
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and not (idx.exists() and len(idx.read_bytes().splitlines()) >= 5):
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "INTERRUPTED" in err
    files = {p.name for p in out.iterdir() if p.suffix == ".geojson"}
    indexed = {json.loads(x)["file"] for x in idx.read_text().splitlines()}
    assert files == indexed and 5 <= len(files) < len(ids)  # in-flight samples finished and indexed
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
