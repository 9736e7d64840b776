"""/v1/predict answers are unchanged, byte for byte, for a few fixed requests.

Each case posts a fixed synthetic request (the project's `synthetic_request`: six JPEGs and the nuScenes rig)
to a live server and compares the answer's sha256 and length with `tests/golden_bytes.json`. The cases run on the
embedded default checkpoint (one torch thread, so the float sums are done in one order) and on the test
predictor (`FakePredictor`, numpy only): the ego frame plain, with an ego pose, with a score threshold and an
element cap, and in WGS 84.

A change that alters these bytes on purpose (a new checkpoint, a new GeoJSON member) re-records the fixture,
and says why in its commit:

    python tests/test_golden_bytes.py --record
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import httpx
import pytest

from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

FIXTURE = Path(__file__).with_name("golden_bytes.json")
POSE = {"translation": [612.5, 1488.25, 0.4], "rotation": [0.9238795, 0.0, 0.0, 0.3826834]}
SIZE = (800, 450)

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
PREDICTORS = ("model", "fake")


def _server(predictor: str) -> ServerThread:
    if predictor == "fake":
        fake = FakePredictor()
        return ServerThread(predictor_factory=lambda s: fake, max_batch_size=1, max_wait_ms=1)
    return ServerThread(max_batch_size=1, max_wait_ms=1, torch_threads=1)


def answers(predictor: str) -> dict[str, dict]:
    """Every case's answer on a fresh server: {name: {"sha256", "length", "content_type"}}. The model's server
    sets torch to one thread for this process; the count is put back afterwards."""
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
            out[name] = {
                "sha256": hashlib.sha256(r.content).hexdigest(),
                "length": len(r.content),
                "content_type": r.headers["content-type"],
            }
    return out


def _recorded() -> dict:
    return json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("predictor", PREDICTORS)
def test_predict_bytes_match_the_recorded_answers(predictor):
    pytest.importorskip("pyproj")
    if predictor == "model":
        pytest.importorskip("torch")
    recorded = _recorded()[predictor]
    got = answers(predictor)
    assert set(got) == set(recorded), "the cases and tests/golden_bytes.json list different names"
    changed = {name: (recorded[name], got[name]) for name in CASES if got[name] != recorded[name]}
    assert not changed, f"/v1/predict answers changed (recorded, now): {changed}"


def test_the_fixture_records_every_case_with_a_distinct_answer():
    recorded = _recorded()
    assert set(recorded) == set(PREDICTORS)
    for predictor in PREDICTORS:
        assert set(recorded[predictor]) == set(CASES)
        digests = [case["sha256"] for case in recorded[predictor].values()]
        assert len(set(digests)) == len(digests), f"{predictor}: two cases gave the same bytes"
        assert recorded[predictor]["wgs84"]["content_type"].startswith("application/geo+json")
        assert recorded[predictor]["ego"]["content_type"].startswith("application/json")


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_golden_bytes.py --record")
    FIXTURE.write_text(json.dumps({p: answers(p) for p in PREDICTORS}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {FIXTURE}")
