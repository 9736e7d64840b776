"""`scalablemap label` tells the truth and fails clearly (issue 22, items 1 and 4): a resumed folder cannot claim
a frame it does not hold, a refused key or unreachable servers stop the run early with the reason (and a rerun
resumes), the summary groups the failures by kind, a near-miss key variable is pointed out, and usage errors of
both engines are one sentence with exit status 2, no traceback."""

from __future__ import annotations

import asyncio
import json
import socket

import pytest

from scalablemap.cli import main as cli_main
from scalablemap.client.label import label_manifest
from scalablemap.client.testing import StandInServer, write_synthetic_manifest
from scalablemap.formats.geojson import ANSWER_CONTRACT
from scalablemap.labelfolder import (
    INDEX_NAME,
    document_frame,
    folder_contract,
    folder_frame,
    index_entries,
    label_files,
)
from scalablemap.labeling import LabelUsageError, near_miss_key_note

GEO = ["--crs", "wgs84", "--location", "boston-seaport"]
POSE = {"translation": [10.0, 5.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
KEY = "k1-secret-key-123"


def _label(m, url, out, *extra):
    return cli_main(["label", "--manifest", str(m), "--server", url, "--out", str(out), "--quiet", *extra])


def _frames_of_files(out) -> set[str]:
    return {document_frame(json.loads(p.read_bytes())) for p in label_files(out)}


def _closed_port() -> int:
    """A local port nobody listens on (connection refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- item 1: one frame per folder ------------------------------------------------------------------------------
def test_a_resume_in_another_frame_is_refused_and_overwrite_relabels(tmp_path, capsys):
    pytest.importorskip("pyproj")
    m = write_synthetic_manifest(tmp_path / "ds", 3, ego_pose=POSE)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        assert _label(m, srv.url, out) == 0
        before = {p.name: p.read_bytes() for p in label_files(out)}
        capsys.readouterr()
        assert _label(m, srv.url, out, *GEO) == 2
        err = capsys.readouterr().err
        # the folder's frame, the frame asked for and the two ways out are named; nothing was claimed or written
        assert "ego frame" in err and "--crs wgs84" in err and "new folder" in err and "--overwrite" in err
        assert "skipped" not in err and "Traceback" not in err
        assert {p.name: p.read_bytes() for p in label_files(out)} == before
        assert folder_frame(out) == "ego"
        # --overwrite relabels the whole folder in the frame asked for, and the summary says that frame
        assert _label(m, srv.url, out, *GEO, "--overwrite") == 0
        err = capsys.readouterr().err
        assert "labelled 3, skipped 0" in err and "WGS 84" in err and "ego frame" not in err
        assert _frames_of_files(out) == {"wgs84"} and len(label_files(out)) == 3
        assert {e["crs"] for e in index_entries(out)} == {"wgs84"} and len(index_entries(out)) == 3
        # and the other way round: an ego-frame run into the WGS 84 folder is refused
        assert _label(m, srv.url, out) == 2
        assert "WGS 84" in capsys.readouterr().err
        # a WGS 84 resume about another map origin would mix frames too
        assert _label(m, srv.url, out, "--crs", "wgs84", "--location", "singapore-onenorth") == 2
        assert "map origin" in capsys.readouterr().err
        # the same frame and origin resumes
        assert _label(m, srv.url, out, *GEO) == 0
        assert "skipped 3 (already done)" in capsys.readouterr().err


def test_a_recovered_index_line_says_the_frame_of_its_file(tmp_path):
    """A file written just before a crash (its index line lost) is recovered with the frame its document holds,
    so the folder's frame stays readable from the index."""
    m = write_synthetic_manifest(tmp_path / "ds", 2)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        asyncio.run(label_manifest(m, [srv.url], out, retries=0))
        (out / INDEX_NAME).write_text("")  # the crash lost every index line
        again = asyncio.run(label_manifest(m, [srv.url], out, retries=0))
    assert (again.skipped, again.recovered) == (2, 2)
    assert [e["crs"] for e in index_entries(out)] == ["ego", "ego"]


# --- item 4: failures that say why, and stop when every other sample would fail too --------------------------------
def test_a_401_stops_the_labeler_early_naming_the_reason_and_a_rerun_resumes(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SCALABLEMAP_API_KEY", raising=False)
    monkeypatch.setenv("SCALABLEMAP_API_KEYS", KEY)  # the server's variable: the near miss
    n = 40
    m = write_synthetic_manifest(tmp_path / "ds", n)
    out = tmp_path / "labels"
    with StandInServer(api_key=KEY) as srv:
        assert _label(m, srv.url, out, "--concurrency", "1", "--retries", "0") == 1
        sent = len([r for r in srv.requests if r["method"] == "POST"])
        err = capsys.readouterr().err
        assert sent < 5, f"{sent} requests after a 401"  # stopped at once, not after every sample
        assert "STOPPED" in err and "401" in err and "rerun" in err
        assert "SCALABLEMAP_API_KEYS is set but SCALABLEMAP_API_KEY is not" in err
        assert "AuthenticationError (HTTP 401)" in err  # the failures grouped by kind, with the first reason
        assert not label_files(out)
        # nothing is lost: with the key the rerun labels every sample
        monkeypatch.setenv("SCALABLEMAP_API_KEY", KEY)
        assert _label(m, srv.url, out, "--concurrency", "2", "--retries", "0") == 0
    assert len(label_files(out)) == n
    assert "labelled 40, skipped 0, failed 0" in capsys.readouterr().err.replace(" (already done)", "")


def test_consecutive_connection_failures_stop_the_run(tmp_path):
    n = 30
    m = write_synthetic_manifest(tmp_path / "ds", n)
    out = tmp_path / "labels"
    dead = [f"http://127.0.0.1:{_closed_port()}", f"http://127.0.0.1:{_closed_port()}"]
    s = asyncio.run(
        label_manifest(m, dead, out, concurrency=1, retries=0, max_consecutive_failures=3, light_uploads=False)
    )
    assert s.stopped and "3 connection failures in a row" in s.stopped and "--max-consecutive-failures 3" in s.stopped
    assert s.failed == 3 and s.ok == 0 and not s.success
    assert "APIConnectionError" in s.text(out)
    records = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert len(records) == 3 and {r["kind"] for r in records} == {"connection"}
    with StandInServer() as srv:  # the rerun resumes and labels everything
        again = asyncio.run(label_manifest(m, [srv.url], out, concurrency=2, retries=0))
    assert again.ok == n and again.success


def test_a_server_answer_breaks_a_run_of_connection_failures(tmp_path):
    """Failures that are not connection failures (a 422) neither count toward the stop nor stop the run."""
    m = write_synthetic_manifest(tmp_path / "ds", 6)
    with StandInServer() as srv:
        srv.fail_next(422, 422, 422, 422)
        s = asyncio.run(
            label_manifest(m, [srv.url], tmp_path / "o", concurrency=1, retries=0, max_consecutive_failures=2)
        )
    assert s.stopped is None and (s.ok, s.failed) == (2, 4)
    text = s.text(tmp_path / "o")
    assert "by kind" in text and "(HTTP 422): 4, first line 1" in text


def test_the_summary_groups_failures_by_kind_with_the_first_reason(tmp_path):
    m = write_synthetic_manifest(tmp_path / "ds", 3)
    lines = m.read_text().splitlines()
    broken = json.loads(lines[1])
    broken["images"]["CAM_FRONT"] = "missing.jpg"
    m.write_text("\n".join([lines[0], json.dumps(broken), "{not json", lines[2]]) + "\n")
    with StandInServer() as srv:
        s = asyncio.run(label_manifest(m, [srv.url], tmp_path / "o", retries=0))
    text = s.text(tmp_path / "o")
    assert s.failed == 2 and "by kind" in text
    assert "(images.CAM_FRONT): 1, first line 2" in text and "missing.jpg" in text
    assert "line 3" in text


def test_near_miss_key_variables():
    assert "SCALABLEMAP_API_KEYS" in near_miss_key_note({"SCALABLEMAP_API_KEYS": "x"})
    assert "SCALABLEMAP_APIKEY" in near_miss_key_note({"SCALABLEMAP_APIKEY": "x"})
    assert near_miss_key_note({"SCALABLEMAP_API_KEY": "k", "SCALABLEMAP_API_KEYS": "x"}) is None
    assert near_miss_key_note({"HOME": "/root", "SCALABLEMAP_PORT": "8000"}) is None


# --- usage errors: a sentence, exit 2, no traceback (both engines) ------------------------------------------------
BAD_VALUES = [
    (["--concurrency", "0"], "--concurrency"),
    (["--retries", "-1"], "--retries"),
    (["--timeout", "0"], "--timeout"),
    (["--max-image-bytes", "0"], "--max-image-bytes"),
    (["--max-consecutive-failures", "0"], "--max-consecutive-failures"),
    (["--location", "boston-seaport"], "--location"),
    (["--concurrency", "many"], "--concurrency"),
    (["--crs", "utm"], "--crs"),
]


def _usage(argv, capsys) -> tuple[int, str]:
    try:
        rc = cli_main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("engine", ["http", "ray"])
def test_label_usage_errors_are_one_sentence_and_exit_2(engine, tmp_path, capsys):
    if engine == "ray":
        pytest.importorskip("ray")
    m = write_synthetic_manifest(tmp_path / "ds", 1)
    base = ["label", "--engine", engine, "--server", "http://127.0.0.1:9", "--quiet"]
    rc, err = _usage([*base, "--manifest", str(tmp_path / "nope.jsonl"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "nope.jsonl" in err and "does not exist" in err and "Traceback" not in err
    for extra, option in BAD_VALUES:
        rc, err = _usage([*base, "--manifest", str(m), "--out", str(tmp_path / "o"), *extra], capsys)
        assert rc == 2, (extra, err)
        assert option in err and "Traceback" not in err, (extra, err)
    assert not (tmp_path / "o").exists()  # nothing was started


def test_the_ray_engine_refuses_a_resume_in_another_frame(tmp_path):
    pytest.importorskip("ray")
    pytest.importorskip("pyproj")
    from scalablemap.fleet.engine import label_manifest_ray

    m = write_synthetic_manifest(tmp_path / "ds", 2, ego_pose=POSE)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        asyncio.run(label_manifest(m, [srv.url], out, retries=0))
    with pytest.raises(LabelUsageError, match="ego frame.*--overwrite"):  # before Ray starts
        label_manifest_ray(str(m), out, servers=["http://127.0.0.1:9"], crs="wgs84", location="boston-seaport")
    assert folder_frame(out) == "ego"


# --- one element per query (issue 31, point 2): a folder of the older answers is not resumed --------------------
def _as_before_the_change(out) -> None:
    """Rewrite a label folder's files as a labeler wrote them before answers had one element per query: no
    `model.contract` (answer contract 1)."""
    for p in label_files(out):
        doc = json.loads(p.read_bytes())
        del doc["model"]["contract"]
        p.write_text(json.dumps(doc))


def test_labels_hold_one_element_per_query_and_say_so(tmp_path):
    m = write_synthetic_manifest(tmp_path / "ds", 2)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        assert _label(m, srv.url, out) == 0
    assert folder_contract(out) == ANSWER_CONTRACT == 2
    for p in label_files(out):
        doc = json.loads(p.read_bytes())
        queries = [f["properties"]["query_id"] for f in doc["features"]]
        assert len(queries) == len(set(queries)) > 0
        assert all(
            set(f["properties"]["class_scores"]) == {"divider", "ped_crossing", "boundary"} for f in doc["features"]
        )


def test_a_resume_of_labels_written_before_one_element_per_query_is_refused(tmp_path, capsys):
    m = write_synthetic_manifest(tmp_path / "ds", 3)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        assert _label(m, srv.url, out) == 0
        _as_before_the_change(out)
        before = {p.name: p.read_bytes() for p in label_files(out)}
        assert folder_contract(out) == 1
        capsys.readouterr()
        assert _label(m, srv.url, out) == 2
        err = capsys.readouterr().err
        assert "one element per query" in err and "contract 1" in err and "Traceback" not in err
        assert "new folder" in err and "--overwrite" in err  # the two ways out
        assert {p.name: p.read_bytes() for p in label_files(out)} == before  # nothing claimed or written
        assert _label(m, srv.url, out, "--overwrite") == 0
        assert "labelled 3, skipped 0" in capsys.readouterr().err
        assert folder_contract(out) == ANSWER_CONTRACT
        assert _label(m, srv.url, out) == 0  # the folder of today's answers resumes
        assert "skipped 3 (already done)" in capsys.readouterr().err


def test_the_ray_engine_refuses_a_resume_of_the_older_answers(tmp_path):
    pytest.importorskip("ray")
    from scalablemap.fleet.engine import label_manifest_ray

    m = write_synthetic_manifest(tmp_path / "ds", 2)
    out = tmp_path / "labels"
    with StandInServer() as srv:
        asyncio.run(label_manifest(m, [srv.url], out, retries=0))
    _as_before_the_change(out)
    with pytest.raises(LabelUsageError, match="one element per query.*--overwrite"):  # before Ray starts
        label_manifest_ray(str(m), out, servers=["http://127.0.0.1:9"])
