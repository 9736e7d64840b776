"""`scalablemap label` over hostile manifests: no line or image ends the run, and the failures.jsonl writer never
raises. Every case here is a line that broke (or could break) the labeler: bad UTF-8, lone surrogates, FIFOs,
devices, oversize files, paths leading out of the manifest's folder, huge and deeply nested lines."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from scalablemap.cli import main as cli_main
from scalablemap.client._base import read_image_file
from scalablemap.client._errors import InvalidInputError
from scalablemap.client.label import label_manifest
from scalablemap.client.testing import StandInServer, write_synthetic_manifest
from scalablemap.formats import manifest as M
from scalablemap.imaging import DEFAULT_MAX_IMAGE_BYTES
from scalablemap.labelfolder import FAILURES_NAME, INDEX_NAME, output_path, safe_name
from scalablemap.labeling import MAX_RECORD_TEXT, JsonlAppender, reason

needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
needs_dev_zero = pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")


def _in_thread(fn, timeout: float = 20.0):
    """fn() in a daemon thread: returns its result, fails the test if it has not returned within `timeout` (a read
    that blocks for good must not hang the suite)."""
    box: dict = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the test
            box["error"] = e

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(timeout)
    assert not th.is_alive(), f"{fn} did not return within {timeout} s"
    if "error" in box:
        raise box["error"]
    return box["value"]


# --- the failure writer -------------------------------------------------------------------------------------------
class _StrRaises(Exception):
    def __str__(self):
        raise RuntimeError("no str for you")


class _ReprRaises:
    def __repr__(self):
        raise RuntimeError("no repr")

    __str__ = __repr__


class _StrNotStr:
    def __str__(self):
        return 42  # type: ignore[return-value]


def test_failure_writer_never_raises(tmp_path):
    path = tmp_path / FAILURES_NAME
    w = JsonlAppender(path, "w", strict=False)
    nested: list = []
    cur = nested
    for _ in range(500):
        cur.append([])
        cur = cur[0]
    docs = [
        {"sample_id": "\ud800", "reason": "lone \udcff surrogate", "line": 1},
        {"sample_id": "x" * 5_000_000, "reason": "y" * 5_000_000},
        {"sample_id": 12, "line": None},
        {"sample_id": ("a", "tuple"), ("tuple", "key"): 1, 3: "int key", None: "none key", "\udc80key": "v"},
        {"sample_id": _ReprRaises(), "obj": _StrNotStr(), "set": {1, 2}, "bytes": b"\xff\x00"},
        {"nan": float("nan"), "inf": float("-inf"), "big": 2**100_000, "deep": nested},
        {"many": list(range(100_000)), "wide": {str(i): i for i in range(100_000)}},
        {**reason(_StrRaises()), "sample_id": None},
        reason(ValueError("\ud83d" + "z" * 10_000)),
    ]
    for doc in docs:
        w.write(doc)  # none of these raises
    w.close()
    text = path.read_bytes().decode("utf-8")  # strict: the file is valid UTF-8
    lines = text.splitlines()
    assert len(lines) == len(docs)
    recs = [json.loads(x) for x in lines]  # every line is JSON
    assert all(len(x) < 40 * MAX_RECORD_TEXT for x in lines)  # huge inputs are capped
    assert recs[0]["sample_id"] == "\\ud800" and "\\udcff" in recs[0]["reason"]  # escaped, readable
    assert recs[1]["sample_id"].startswith("xxx") and "more characters" in recs[1]["sample_id"]
    assert recs[2]["sample_id"] == 12
    assert "no str" not in lines[4] and "_ReprRaises" in recs[4]["sample_id"]
    assert recs[5]["nan"] == "nan" and recs[5]["inf"] == "-inf" and "bits" in recs[5]["big"]
    assert recs[7]["error"] == "_StrRaises" and "str() failed" in recs[7]["reason"]
    assert recs[8]["reason"].startswith("\\ud83dzzz")


def test_failure_writer_survives_a_closed_file(tmp_path, capsys):
    w = JsonlAppender(tmp_path / FAILURES_NAME, "w", strict=False)
    w._f.close()  # as if the disk went away: the write cannot happen, but it does not raise
    w.write({"sample_id": "a"})
    w.write({"sample_id": "b"})
    assert w.lost == 2 and capsys.readouterr().err.count("cannot write") == 1


def test_safe_name_of_a_lone_surrogate(tmp_path):
    name = safe_name("\ud800")
    name.encode("ascii")
    assert output_path(tmp_path, "\ud800").parent == tmp_path
    assert safe_name("\ud800") != safe_name("\udc00")


# --- reading image files --------------------------------------------------------------------------------------------
@needs_fifo
def test_read_image_file_refuses_a_fifo_without_blocking(tmp_path):
    fifo = tmp_path / "cam.jpg"
    os.mkfifo(fifo)
    with pytest.raises(InvalidInputError, match="FIFO"):
        _in_thread(lambda: read_image_file(fifo, max_bytes=1000, name="CAM_FRONT"))


@needs_dev_zero
def test_read_image_file_refuses_devices_and_folders(tmp_path):
    with pytest.raises(InvalidInputError, match="character device"):
        _in_thread(lambda: read_image_file("/dev/zero", max_bytes=None))
    with pytest.raises(InvalidInputError, match="folder"):
        read_image_file(tmp_path)
    with pytest.raises(InvalidInputError, match="cannot read image file"):
        read_image_file(tmp_path / "missing.jpg")
    with pytest.raises(InvalidInputError, match="cannot read image file"):
        read_image_file("a\x00b.jpg")


def test_read_image_file_size_cap(tmp_path):
    f = tmp_path / "a.jpg"
    f.write_bytes(b"\xff\xd8\xff" + b"x" * 997)  # 1000 bytes
    assert len(read_image_file(f, max_bytes=1000)) == 1000
    with pytest.raises(InvalidInputError, match="1000 bytes, over the limit of 999"):
        read_image_file(f, max_bytes=999)
    big = tmp_path / "big.jpg"
    with big.open("wb") as fh:
        fh.truncate(DEFAULT_MAX_IMAGE_BYTES + 1)  # sparse: costs no disk
    with pytest.raises(InvalidInputError, match="over the limit"):
        read_image_file(big, max_bytes=DEFAULT_MAX_IMAGE_BYTES)


# --- the manifest reader ------------------------------------------------------------------------------------------
def test_manifest_reader_reports_hostile_lines_and_goes_on(tmp_path):
    m = write_synthetic_manifest(tmp_path / "ds", 2, ids=["a", "b"])
    good = m.read_bytes().splitlines()
    hostile = [
        b'{"sample_id": "bad \xff\xfe utf8"}',
        b'{"sample_id": "\\ud800", "images": {}}',
        b'{"sample_id": "k", "images": {"\\udc80": "x"}}',
        b"[" * 100_000,
        b'{"sample_id": ' + b"9" * 5000 + b"}",
        b'{"sample_id": "h", "pad": "' + b"x" * 300_000 + b'"}',
        b"   ",
        b"\x00\x01 not json",
    ]
    m.write_bytes(b"\n".join([good[0], *hostile, good[1]]) + b"\n")
    got = list(M.iter_manifest_lines(m, max_line_bytes=200_000))
    assert [ml.line_no for ml in got] == [1, 2, 3, 4, 5, 6, 7, 9, 10]  # the blank line 8 is skipped
    assert got[0].sample.sample_id == "a" and got[-1].sample.sample_id == "b"
    errs = [ml.error for ml in got[1:-1]]
    assert all(e is not None for e in errs)
    assert "not UTF-8" in errs[0].message
    assert errs[1].field == "sample_id" and "surrogate" in errs[1].message and errs[1].sample_id == "\ud800"
    assert errs[2].field == "images.\\udc80" and "surrogate" in errs[2].message
    assert "nested too deeply" in errs[3].message
    assert "invalid JSON" in errs[4].message
    assert "longer than the limit of 200000" in errs[5].message
    assert "invalid JSON" in errs[6].message
    assert M.count_manifest_lines(m) == 9
    assert M.count_manifest_lines(m, chunk=7) == 9  # chunk borders anywhere


def test_count_manifest_lines_matches_the_reader(tmp_path):
    p = tmp_path / "m.jsonl"
    p.write_bytes(b"a\n\n  \nb" + b" " * 100 + b"c\n" + b"x" * 50 + b"\n  \t\n" + b"tail")
    for chunk in (1, 2, 3, 7, 64, 1 << 20):
        assert M.count_manifest_lines(p, chunk=chunk) == 4
    assert len(list(M.iter_manifest_lines(p, max_line_bytes=10))) == 4


# --- the run ------------------------------------------------------------------------------------------------------
def _hostile_dataset(tmp_path: Path):
    """A dataset folder whose manifest interleaves good lines with every kind of hostile line. Returns the manifest,
    the good sample ids and {line number: (field or None, text the reason must contain or None)}."""
    good_ids = [f"g{i}" for i in range(7)]
    m = write_synthetic_manifest(tmp_path / "ds", len(good_ids), ids=good_ids)
    ds = m.parent
    good_lines = m.read_bytes().splitlines()
    tpl = json.loads(good_lines[0])
    img = ds / "images"
    (tmp_path / "outside.jpg").write_bytes((img / "CAM_FRONT.jpg").read_bytes())
    os.symlink("../../outside.jpg", img / "escape.jpg")
    os.symlink("CAM_FRONT.jpg", img / "inside-link.jpg")  # a symlink that stays inside is fine
    os.symlink("loop2.jpg", img / "loop1.jpg")
    os.symlink("loop1.jpg", img / "loop2.jpg")
    (img / "adir.jpg").mkdir()
    (img / "text.jpg").write_text("this is not an image\n")
    with (img / "big.jpg").open("wb") as fh:
        fh.truncate(DEFAULT_MAX_IMAGE_BYTES + 1)  # sparse
    fifo = hasattr(os, "mkfifo")
    if fifo:
        os.mkfifo(img / "fifo.jpg")

    def line(sid="h", cam=None, path=None, **changes) -> bytes:
        doc = json.loads(json.dumps(tpl))
        doc["sample_id"] = sid
        if cam is not None:
            doc["images"][cam] = path
        doc.update(changes)
        for k in [k for k, v in changes.items() if v is None]:
            del doc[k]
        return json.dumps(doc).encode()

    rows: list[tuple[bytes, tuple[str | None, str | None] | None]] = []  # (line, expectation; None = good)
    hostile: list[tuple[bytes, tuple[str | None, str | None]]] = [
        (line("bad\u00e9").replace(b"bad\\u00e9", b"bad\xff"), (None, "not UTF-8")),
        (line("\ud800"), ("sample_id", "surrogate")),
        (line("sur-path", "CAM_FRONT", "images/\udc80.jpg"), ("images.CAM_FRONT", "surrogate")),
        (line("missing", "CAM_BACK", "images/missing.jpg"), ("images.CAM_BACK", "missing.jpg")),
        (line("zero", "CAM_FRONT", "/dev/zero"), ("images.CAM_FRONT", "absolute")),
        (line("oversize", "CAM_FRONT_LEFT", "images/big.jpg"), ("images.CAM_FRONT_LEFT", "over the limit")),
        (line("abs", "CAM_FRONT", str(tmp_path / "outside.jpg")), ("images.CAM_FRONT", "absolute")),
        (line("dotdot", "CAM_BACK_LEFT", "../outside.jpg"), ("images.CAM_BACK_LEFT", "outside the manifest")),
        (line("deep-dotdot", "CAM_BACK", "images/../../ds/../outside.jpg"), ("images.CAM_BACK", "outside")),
        (line("symlink", "CAM_BACK_RIGHT", "images/escape.jpg"), ("images.CAM_BACK_RIGHT", "outside")),
        (line("loop", "CAM_FRONT", "images/loop1.jpg"), ("images.CAM_FRONT", None)),
        (line("dir", "CAM_FRONT_RIGHT", "images/adir.jpg"), ("images.CAM_FRONT_RIGHT", "folder")),
        (line("nul", "CAM_FRONT", "images/a\x00b.jpg"), ("images.CAM_FRONT", "NUL")),
        (line("text-image", "CAM_FRONT", "images/text.jpg"), (None, "not a decodable image")),
        (b"this is not json", (None, "invalid JSON")),
        (b'["a", "JSON", "array"]', (None, "expected a JSON object")),
        (line("nocams", cameras=None), ("cameras", None)),
        (line("intid").replace(b'"intid"', b"42"), ("sample_id", None)),
        (line("g1"), ("sample_id", "duplicate")),
        (b"[" * 200_000, (None, "nested too deeply")),
        (b'{"sample_id": ' + b"7" * 10_000 + b"}", (None, "invalid JSON")),
        (line("huge", meta={"pad": "x" * (M.MAX_LINE_BYTES + 10)}), (None, "longer than the limit")),
    ]
    if fifo:
        hostile.append((line("fifo", "CAM_FRONT", "images/fifo.jpg"), ("images.CAM_FRONT", "FIFO")))
    goods = list(good_lines)
    goods.insert(3, line("g-dotdot-inside", "CAM_FRONT", "images/../images/./CAM_FRONT.jpg"))
    goods.insert(5, line("g-link-inside", "CAM_BACK", "images/inside-link.jpg"))
    good_ids = [*good_ids[:3], "g-dotdot-inside", good_ids[3], "g-link-inside", *good_ids[4:]]
    for i, row in enumerate(hostile):  # a good line, then one or two hostile ones, and so on
        if goods and i % 3 != 2:
            rows.append((goods.pop(0), None))
        rows.append(row)
    rows.extend((g, None) for g in goods)
    rows.insert(4, (b"", None))  # a blank line is no sample at all
    m.write_bytes(b"\n".join(r for r, _ in rows) + b"\n")
    expected = {n: exp for n, (r, exp) in enumerate(rows, start=1) if exp is not None}
    assert len(expected) == len(hostile)
    return m, good_ids, expected


def _check_run(out: Path, good_ids: list[str], expected: dict):
    text = (out / FAILURES_NAME).read_bytes().decode("utf-8")  # valid UTF-8 whatever the ids were
    fails = [json.loads(x) for x in text.splitlines()]
    by_line = {}
    for f in fails:
        assert f["line"] not in by_line, f"line {f['line']} recorded twice"
        by_line[f["line"]] = f
    assert sorted(by_line) == sorted(expected), (sorted(by_line), sorted(expected))
    for n, (fld, needle) in expected.items():
        f = by_line[n]
        assert f["reason"] and f["error"], f
        if fld is not None:
            assert f.get("field") == fld, f
        if needle is not None:
            assert needle in f["reason"], f
        assert len(f["reason"]) < 2 * MAX_RECORD_TEXT
    surrogate = next(f for f in fails if f.get("sample_id") == "\\ud800")  # the id, escaped
    assert surrogate["field"] == "sample_id"
    files = sorted(p.name for p in out.iterdir() if p.suffix == ".geojson")
    assert files == sorted(safe_name(s) + ".geojson" for s in good_ids)  # every good sample, nothing else
    idx = [json.loads(x) for x in (out / INDEX_NAME).read_text().splitlines()]
    assert sorted(d["sample_id"] for d in idx) == sorted(good_ids)  # exactly once
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_label_cli_over_a_hostile_manifest_finishes_and_records_every_bad_line(tmp_path):
    m, good_ids, expected = _hostile_dataset(tmp_path)
    out = tmp_path / "out"
    with StandInServer() as srv:
        cmd = [sys.executable, "-m", "scalablemap.cli", "label", "--manifest", str(m), "--server", srv.url]
        cmd += ["--out", str(out), "--concurrency", "3", "--retries", "1", "--quiet"]
        first = subprocess.run(cmd, capture_output=True, text=True, timeout=180)  # a FIFO or /dev/zero hangs here
        assert first.returncode == 1, first.stderr  # failures exist: exit 1, as documented
        assert f"labelled {len(good_ids)}, skipped 0 (already done), failed {len(expected)}" in first.stderr
        _check_run(out, good_ids, expected)
        sent = srv.state.predictions
        assert sent == len(good_ids)  # the text file that is no image is refused before sending
        rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=180)  # resume over the same folder
        assert rerun.returncode == 1, rerun.stderr
        assert f"labelled 0, skipped {len(good_ids)} (already done), failed {len(expected)}" in rerun.stderr
        assert srv.state.predictions == sent  # nothing sent twice
    _check_run(out, good_ids, expected)
    assert "Traceback" not in first.stderr + rerun.stderr


@needs_dev_zero
def test_allow_outside_paths(tmp_path):
    m = write_synthetic_manifest(tmp_path / "ds", 3, ids=["in", "out-abs", "zero"])
    lines = [json.loads(x) for x in m.read_text().splitlines()]
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    for cam, rel in lines[1]["images"].items():
        (outside / f"{cam}.jpg").write_bytes((m.parent / rel).read_bytes())
        lines[1]["images"][cam] = str(outside / f"{cam}.jpg") if cam != "CAM_BACK" else f"../elsewhere/{cam}.jpg"
    lines[2]["images"]["CAM_FRONT"] = "/dev/zero"
    m.write_text("".join(json.dumps(x) + "\n" for x in lines))
    with StandInServer() as srv:
        refused = _in_thread(lambda: asyncio.run(label_manifest(m, [srv.url], tmp_path / "o1", retries=0)), 60)
        allowed = _in_thread(
            lambda: asyncio.run(
                label_manifest(m, [srv.url], tmp_path / "o2", retries=0, allow_outside_paths=True, max_image_bytes=None)
            ),
            60,
        )
    assert refused.ok == 1 and refused.failed == 2
    assert allowed.ok == 2 and allowed.failed == 1  # outside paths allowed; /dev/zero is still no regular file
    fails = [json.loads(x) for x in (tmp_path / "o2" / FAILURES_NAME).read_text().splitlines()]
    assert [(f["sample_id"], f["field"]) for f in fails] == [("zero", "images.CAM_FRONT")]
    assert "character device" in fails[0]["reason"] and "/dev/zero" in fails[0]["reason"]


def test_label_options_are_documented_and_checked(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["label", "--help"])
    helptext = capsys.readouterr().out
    assert "--max-image-bytes" in helptext and "--allow-outside-paths" in helptext
    m = write_synthetic_manifest(tmp_path / "ds", 1)
    argv = ["label", "--manifest", str(m), "--server", "http://127.0.0.1:9", "--out", str(tmp_path / "o")]
    assert cli_main([*argv, "--max-image-bytes", "0", "--quiet"]) == 2
    assert "--max-image-bytes" in capsys.readouterr().err
