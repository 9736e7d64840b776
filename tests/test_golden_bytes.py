"""/v1/predict answers are unchanged for a few fixed requests, compared by what must not change on any CPU.

Each case posts a fixed synthetic request (the project's `synthetic_request`: six JPEGs and the nuScenes rig)
to a live server and compares the answer with the one recorded in `tests/golden_bytes.json`. The cases run on
the embedded default checkpoint (one torch thread) and on the test predictor (`FakePredictor`, numpy only): the
ego frame plain, with an ego pose, with a score threshold and an element cap, and in WGS 84.

What is compared, and why:
- the envelope, exactly: every member other than the element lists (`features`, `global_features`) with its
  keys in order, its types and its values (profile, frame, model, sample id, properties, the ego pose echoed
  back), and the content type. None of it is computed in floating point, so it is the same on every CPU.
- the elements: the same count, in each the same keys in the same order, the same categories, query ids and
  geometry types, the coordinates within `TOL_M` (1 mm; degrees are converted to metres on the sphere) and the
  scores within `TOL_SCORE`. The forward's float sums run in another order on each instruction set (AVX2,
  AVX-512, AMX: oneDNN and ATen pick their kernels at run time), so the last digits of a coordinate or a score
  differ from one CPU to the next. Measured on a 2-core AVX2-only AMD EPYC, the answers with the kernels
  forced down to SSE4.1 / ATen's scalar code differ from the AVX2 ones by at most one rounding step of the
  answer's own decimals (1 mm, 1e-6 in a score): the tolerances are ten times a change of that size for the
  scores and one step for the coordinates, and a real change (another category, a missing element, a point
  moved by 1 cm) is far outside them. Elements whose scores tie within `TOL_SCORE` may swap ranks.
- bytes, exactly, only where no float is involved: the problem+json answers to bad requests (with a fixed
  request id), and their content types.

`test_the_comparison_sees_a_real_change` proves the comparison still fails for the changes that matter.
`test_the_answers_hold_under_another_instruction_set` re-runs the model's cases in a subprocess with the
forward forced onto other kernels (`ONEDNN_MAX_CPU_ISA`, `ATEN_CPU_CAPABILITY`), so a machine with AVX-512 or
AMX checks that nothing pins its own bytes. The same by hand, on any machine:

    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 python -m pytest -q tests/test_golden_bytes.py tests/test_synth_rich.py

A change that alters the answers on purpose (a new checkpoint, a new GeoJSON member) re-records the fixture, and
says why in its commit:

    python tests/test_golden_bytes.py --record
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

FIXTURE = Path(__file__).with_name("golden_bytes.json")
POSE = {"translation": [612.5, 1488.25, 0.4], "rotation": [0.9238795, 0.0, 0.0, 0.3826834]}
SIZE = (800, 450)
TOL_M = 1e-3  # metres, for every coordinate (one step of the answers' 3 decimals: a rounding that flips)
TOL_SCORE = 1e-4  # for every score (the answers carry 6 decimals)
M_PER_DEGREE = 6371008.8 * math.pi / 180  # the mean Earth radius; a tolerance, not a geodesic
REQUEST_ID = "golden-request"  # fixed, so that an error's body (which names it) is the same bytes every time
ELEMENT_LISTS = ("features", "global_features")

# name -> (request keyword arguments, query parameters); `timing=false` on every case (no clock in the body)
CASES = {
    "ego": ({"sample_id": "golden-0"}, {}),
    "ego-pose": ({"sample_id": "golden-1", "ego_pose": POSE, "seed": 1}, {}),
    "threshold-cap": (
        {"sample_id": "golden-2", "ego_pose": POSE, "seed": 2},
        {"score_threshold": 0.2, "max_elements": 5},
    ),
    "wgs84": ({"sample_id": "golden-3", "ego_pose": POSE, "seed": 3}, {"crs": "wgs84", "location": "boston-seaport"}),
}
# name -> (how many of the request's parts are sent, query parameters): answers with no float in them
ERROR_CASES = {
    "missing-parts": (3, {}),
    "bad-threshold": (7, {"score_threshold": "2"}),
    "wgs84-without-location": (7, {"crs": "wgs84"}),
}
PREDICTORS = ("model", "fake")


def _server(predictor: str) -> ServerThread:
    if predictor == "fake":
        fake = FakePredictor()
        return ServerThread(predictor_factory=lambda s: fake, max_batch_size=1, max_wait_ms=1)
    return ServerThread(max_batch_size=1, max_wait_ms=1, torch_threads=1)


def answers(predictor: str) -> dict[str, dict]:
    """Every case's answer on a fresh server: {name: {"content_type", "answer"}}, and for the errors
    {"status", "content_type", "body"}. The model's server sets torch to one thread for this process; the count
    is put back afterwards."""
    if predictor == "model":
        import torch

        threads = torch.get_num_threads()
        try:
            return _answers(predictor)
        finally:
            torch.set_num_threads(threads)
    return _answers(predictor)


def _answers(predictor: str) -> dict[str, dict]:
    out = {}
    with _server(predictor) as st, httpx.Client(base_url=st.url, timeout=120) as client:
        for name, (request, params) in CASES.items():
            r = client.post(
                "/v1/predict",
                files=multipart_files(*synthetic_request(size=SIZE, **request)),
                params={"timing": "false", **params},
            )
            assert r.status_code == 200, (name, r.text)
            out[name] = {"content_type": r.headers["content-type"], "answer": r.json()}
        for name, (parts, params) in ERROR_CASES.items():
            files = multipart_files(*synthetic_request(size=SIZE, sample_id=f"golden-{name}"))[:parts]
            r = client.post("/v1/predict", files=files, params=params, headers={"x-request-id": REQUEST_ID})
            out[f"error:{name}"] = {"status": r.status_code, "content_type": r.headers["content-type"], "body": r.text}
    return out


def _recorded() -> dict:
    return json.loads(FIXTURE.read_text())


# ---- the comparison ------------------------------------------------------------------------------------------


def _shape(value):
    """The keys (in order) and types of a JSON value, with no float in it: what the envelope must keep."""
    if isinstance(value, dict):
        return {"dict": [(k, _shape(v)) for k, v in value.items()]}
    if isinstance(value, list):
        return {"list": [_shape(v) for v in value]}
    return type(value).__name__


def _metres_apart(a: list, b: list, degrees: bool) -> float:
    """The largest distance along one axis between two coordinate lists of one shape, in metres."""
    if isinstance(a, list) and a and isinstance(a[0], list):
        return max(_metres_apart(x, y, degrees) for x, y in zip(a, b, strict=True))
    if not degrees:
        return max(abs(x - y) for x, y in zip(a, b, strict=True))
    lon, lat = abs(a[0] - b[0]), abs(a[1] - b[1])
    return max(lon * math.cos(math.radians(a[1])), lat) * M_PER_DEGREE


def _element_key(e: dict) -> tuple:
    return (e["properties"]["query_id"], e["properties"]["category"])


def _compare_element(where: str, rec: dict, got: dict, degrees: bool) -> list[str]:
    out = []
    if [list(rec), list(rec["properties"]), list(rec["geometry"])] != [
        list(got),
        list(got["properties"]),
        list(got["geometry"]),
    ]:
        out.append(f"{where}: other members or another order: {list(got['properties'])}")
    if rec["geometry"]["type"] != got["geometry"]["type"]:
        out.append(f"{where}: geometry {rec['geometry']['type']} became {got['geometry']['type']}")
        return out
    if _shape(rec["geometry"]["coordinates"]) != _shape(got["geometry"]["coordinates"]):
        return [*out, f"{where}: another number of points or rings"]
    step = 1e-9 * M_PER_DEGREE if degrees else 0.0  # one step of the degrees' 9 decimals
    moved = _metres_apart(rec["geometry"]["coordinates"], got["geometry"]["coordinates"], degrees)
    if moved > TOL_M + step + 1e-9:
        out.append(f"{where}: a point moved by {moved:.4f} m (tolerance {TOL_M} m)")
    extra = {k: v for k, v in rec["properties"].items() if k not in ("score", "class_scores")}
    if extra != {k: v for k, v in got["properties"].items() if k not in ("score", "class_scores")}:
        out.append(f"{where}: properties {extra} became {got['properties']}")
    for name in ("score", "class_scores"):
        r, g = rec["properties"].get(name), got["properties"].get(name)
        pairs = list(zip(r, g, strict=False)) if isinstance(r, list) and isinstance(g, list) else [(r, g)]
        if r is not None and (len(pairs) != len(r if isinstance(r, list) else [r]) or any(
            not isinstance(y, (int, float)) or abs(x - y) > TOL_SCORE for x, y in pairs
        )):  # fmt: skip
            out.append(f"{where}: {name} {r} became {g} (tolerance {TOL_SCORE})")
    return out


def _compare_elements(where: str, rec: list, got: list, degrees: bool) -> list[str]:
    """Elements paired by (query id, category); the ranks (`id`) agree, or the elements between tie."""
    if len(rec) != len(got):
        return [f"{where}: {len(rec)} elements became {len(got)}"]
    by_key = {_element_key(e): i for i, e in enumerate(got)}
    out = []
    for i, e in enumerate(rec):
        j = by_key.get(_element_key(e))
        if j is None:
            out.append(f"{where}[{i}]: query {e['properties']['query_id']} as {e['properties']['category']} is gone")
            continue
        out += _compare_element(f"{where}[{i}]", e, got[j], degrees)
        score = e["properties"]["score"]
        lo, hi = sorted((i, j))
        if got[j]["id"] != j or any(
            abs(rec[k]["properties"]["score"] - score) > 2 * TOL_SCORE for k in range(lo, hi + 1)
        ):
            out.append(f"{where}[{i}]: rank {i} became {j} (id {got[j]['id']}) without a tie")
    return out


def differences(recorded: dict, got: dict) -> list[str]:
    """What differs between a recorded answer and a new one, beyond the tolerances; [] when they agree."""
    envelope = {k: v for k, v in recorded.items() if k not in ELEMENT_LISTS}
    now = {k: v for k, v in got.items() if k not in ELEMENT_LISTS}
    out = []
    if list(recorded) != list(got):
        out.append(f"the members {list(recorded)} became {list(got)}")
    if envelope != now or _shape(envelope) != _shape(now):
        changed = sorted(k for k in set(envelope) | set(now) if envelope.get(k) != now.get(k))
        out.append(f"the envelope changed in {changed or 'its types'}")
    for name in ELEMENT_LISTS:
        if name in recorded and name in got:
            degrees = name == "features" and recorded["frame"].get("units") == "degrees"
            out += _compare_elements(name, recorded[name], got[name], degrees)
    return out


def case_differences(recorded: dict, got: dict) -> dict[str, list[str]]:
    out = {}
    for name, rec in recorded.items():
        now = got.get(name)
        if now is None:
            out[name] = ["no longer asked"]
        elif "answer" in rec:
            diff = [] if rec["content_type"] == now["content_type"] else [f"content type {now['content_type']}"]
            diff += differences(rec["answer"], now["answer"])
            if diff:
                out[name] = diff
        elif rec != now:
            out[name] = [f"the bytes changed: {now}"]
    return out


# ---- the tests -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("predictor", PREDICTORS)
def test_predict_answers_match_the_recorded_ones(predictor):
    pytest.importorskip("pyproj")
    if predictor == "model":
        pytest.importorskip("torch")
    if predictor == "model" and os.environ.get("SCALABLEMAP_GOLDEN_CHILD") == "1":  # the forced re-run
        import torch

        assert torch.backends.cpu.get_cpu_capability().lower() == os.environ["ATEN_CPU_CAPABILITY"].lower()
    recorded = _recorded()[predictor]
    got = answers(predictor)
    assert set(got) == set(recorded), "the cases and tests/golden_bytes.json list different names"
    changed = case_differences(recorded, got)
    assert not changed, f"/v1/predict answers changed: {changed}"


def test_the_fixture_records_every_case_with_a_distinct_answer():
    recorded = _recorded()
    assert set(recorded) == set(PREDICTORS)
    for predictor in PREDICTORS:
        assert set(recorded[predictor]) == set(CASES) | {f"error:{n}" for n in ERROR_CASES}
        bodies = [json.dumps(recorded[predictor][name]["answer"]) for name in CASES]
        assert len(set(bodies)) == len(bodies), f"{predictor}: two cases gave the same answer"
        assert recorded[predictor]["wgs84"]["content_type"].startswith("application/geo+json")
        assert recorded[predictor]["ego"]["content_type"].startswith("application/json")
        for name in ERROR_CASES:
            error = recorded[predictor][f"error:{name}"]
            assert error["status"] == 422 and error["content_type"] == "application/problem+json"
            assert json.loads(error["body"])["request_id"] == REQUEST_ID
        assert len(recorded[predictor]["threshold-cap"]["answer"]["features"]) == 5


def _changed(answer: dict, change) -> dict:
    out = json.loads(json.dumps(answer))
    change(out)
    return out


def test_the_comparison_sees_a_real_change():
    """A category, a missing element, a point moved by 1 cm, a score, the envelope: each is seen; a change
    within the tolerances (the last digits another CPU gives) is not."""
    answer = _recorded()["model"]["ego-pose"]["answer"]
    assert differences(answer, answer) == []

    def recategorise(a):
        p = a["features"][3]["properties"]
        p["category"] = "boundary" if p["category"] != "boundary" else "divider"

    def move(a, by=0.01):
        a["features"][2]["geometry"]["coordinates"][4][1] += by

    real = {
        "a category": recategorise,
        "a missing element": lambda a: a["features"].pop(),
        "a point moved by 1 cm": move,
        "a global point moved by 1 cm": lambda a: a["global_features"][0]["geometry"]["coordinates"][0].__setitem__(
            0, a["global_features"][0]["geometry"]["coordinates"][0][0] + 0.01
        ),
        "a score": lambda a: a["features"][1]["properties"].__setitem__("score", 0.9),
        "another query": lambda a: a["features"][0]["properties"].__setitem__("query_id", 999),
        "the model member": lambda a: a["model"].__setitem__("preset", "other"),
        "the sample id": lambda a: a.__setitem__("sample_id", "x"),
    }
    for what, change in real.items():
        assert differences(answer, _changed(answer, change)), f"{what} was not seen"

    def jitter(a):  # what another instruction set does: the last digit of some coordinates and scores
        move(a, by=0.001)
        a["features"][1]["properties"]["score"] += 5e-6

    assert differences(answer, _changed(answer, jitter)) == []


def test_the_comparison_sees_a_move_in_degrees():
    answer = _recorded()["model"]["wgs84"]["answer"]
    assert answer["frame"]["units"] == "degrees"
    lat = answer["features"][0]["geometry"]["coordinates"][0][1]

    def move_north(metres):
        def change(a):
            a["features"][0]["geometry"]["coordinates"][0][1] += metres / M_PER_DEGREE

        return change

    assert differences(answer, _changed(answer, move_north(0.01)))
    assert differences(answer, _changed(answer, move_north(0.0005))) == []
    assert 42.0 < lat < 42.7  # the recorded case is in Boston: a degree of longitude is about 0.74 of latitude's


@pytest.mark.skipif(os.environ.get("SCALABLEMAP_GOLDEN_CHILD") == "1", reason="already the re-run")
@pytest.mark.parametrize("onednn, aten", [("AVX2", "avx2"), ("SSE41", "default")])
def test_the_answers_hold_under_another_instruction_set(onednn, aten):
    """The model's cases again, in a fresh process whose forward is forced onto other kernels: oneDNN no
    higher than `onednn`, ATen's `aten` code. AVX2 is what an AVX-512 or AMX machine checks against (on an
    AVX2-only machine it changes nothing); SSE4.1 with ATen's generic code changes the kernels on an AVX2
    machine too. The answers must still agree with the recording within the tolerances."""
    pytest.importorskip("torch")
    pytest.importorskip("pyproj")
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": onednn, "ATEN_CPU_CAPABILITY": aten, "SCALABLEMAP_GOLDEN_CHILD": "1"}
    test = f"{Path(__file__)}::test_predict_answers_match_the_recorded_ones[model]"
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "1 passed" in run.stdout


def _record() -> None:
    out = {p: answers(p) for p in PREDICTORS}
    lines = ["{"]
    for i, p in enumerate(PREDICTORS):  # one case a line: a diff shows which case changed
        cases = sorted(out[p].items())
        body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in cases)
        lines.append(f" {json.dumps(p)}: {{\n{body}\n }}" + ("," if i < len(PREDICTORS) - 1 else ""))
    lines.append("}")
    FIXTURE.write_text("\n".join(lines) + "\n")
    assert _recorded() == json.loads(json.dumps(out))


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_golden_bytes.py --record")
    _record()
    print(f"wrote {FIXTURE}")
