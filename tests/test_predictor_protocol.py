"""The predictor seam (scalablemap.service.protocol): the real predictor and the fake one implement it, signatures
included; the service calls its members without probing; a factory returning something else fails the load with
the missing members named; the service draws its PNG answers with the core renderer, not the client's."""

from __future__ import annotations

import ast
import inspect
import io
from pathlib import Path

import httpx
import orjson
import pytest
from PIL import Image

from scalablemap.render import render_bev_png
from scalablemap.service.protocol import CollectingBuilder, InputBuilder, Predictor, missing_members
from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL_METHODS = ["prepare", "begin_prepare", "run", "warmup", "warmup_images", "info"]
PROTOCOL_ATTRS = ["cfg", "batch_mode", "inline_finish", "streams"]


@pytest.fixture(scope="module")
def real_predictor():
    pytest.importorskip("torch")
    from scalablemap.model.inference import Predictor as ModelPredictor

    return ModelPredictor.load("nano", device="cpu", batch_mode="sequential")


def _params(fn) -> list[tuple[str, object, object]]:
    """(name, kind, default) of a function's parameters, `self` excluded; annotations ignored."""
    sig = inspect.signature(fn)
    return [(p.name, p.kind, p.default) for p in sig.parameters.values() if p.name != "self"]


def test_the_protocol_lists_what_the_service_uses():
    assert set(PROTOCOL_ATTRS) <= set(Predictor.__annotations__)
    assert all(callable(getattr(Predictor, m)) for m in PROTOCOL_METHODS)
    assert missing_members(object()) == PROTOCOL_ATTRS + PROTOCOL_METHODS


@pytest.mark.parametrize("impl", ["fake", "real"])
def test_both_predictors_satisfy_the_protocol(impl, request):
    pred = FakePredictor() if impl == "fake" else request.getfixturevalue("real_predictor")
    assert isinstance(pred, Predictor) and missing_members(pred) == []
    for name in PROTOCOL_METHODS:
        assert _params(getattr(type(pred), name)) == _params(getattr(Predictor, name)), f"{impl}.{name} signature"
    assert isinstance(pred.batch_mode, str) and isinstance(pred.inline_finish, bool) and pred.streams >= 1
    builder = pred.begin_prepare()
    assert isinstance(builder, InputBuilder)
    for name in ("add", "finish"):
        assert _params(getattr(type(builder), name)) == _params(getattr(InputBuilder, name)), f"builder.{name}"
    images = pred.warmup_images()
    assert images is None or len(images) == 6


def test_the_optional_capabilities_are_explicit():
    """What used to be probed: the fake says it has no fast path and nothing to warm; the real one says it has."""
    fake = FakePredictor()
    assert fake.inline_finish is False and fake.warmup_images() is None
    assert isinstance(fake.begin_prepare(), CollectingBuilder)
    pytest.importorskip("torch")
    from scalablemap.model.inference import Predictor as ModelPredictor  # the class: no weights needed

    assert ModelPredictor.inline_finish is True


def _service_sources() -> list[Path]:
    return sorted((ROOT / "service").rglob("*.py"))


def test_the_service_does_not_probe_the_predictor():
    """No hasattr/getattr on a predictor or an input builder, nor for a protocol member's name, anywhere in the
    service (a capability is a member of the Protocol, called directly)."""
    members = set(PROTOCOL_ATTRS + PROTOCOL_METHODS + ["add", "finish"])
    bad = []
    for path in _service_sources():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("hasattr", "getattr")
                and len(node.args) >= 2
            ):
                continue
            target, name = ast.unparse(node.args[0]), node.args[1]
            probed = isinstance(name, ast.Constant) and name.value in members
            if probed or any(w in target.lower() for w in ("predictor", "builder", "pred")):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, "the service probes the predictor:\n" + "\n".join(bad)


def test_the_service_does_not_import_the_client():
    bad = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in _service_sources()
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
        if "scalablemap.client" in line
    ]
    assert not bad, bad


class _NotAPredictor:
    """Has what the service needed before the protocol (no begin_prepare, warmup_images, inline_finish)."""

    def __init__(self):
        self._fake = FakePredictor()
        self.cfg, self.batch_mode = self._fake.cfg, "batched"

    def prepare(self, images, calibration, source_sizes=None):
        return self._fake.prepare(images, calibration, source_sizes)

    def run(self, prepared, score_threshold=None, max_elements=None):
        return self._fake.run(prepared, score_threshold, max_elements)

    def warmup(self, max_batch_size=1):
        return (1,)

    def info(self):
        return self._fake.info()


def test_a_factory_that_returns_no_predictor_fails_the_load():
    st = ServerThread(predictor_factory=lambda s: _NotAPredictor()).start(wait_ready=False)
    try:
        st.runtime.wait_loaded(10)
        assert st.runtime.state == "failed"
        assert "_NotAPredictor is not a predictor: it lacks inline_finish, streams, begin_prepare, warmup_images (" in (
            st.runtime.reason
        )
    finally:
        st.stop()


def test_png_answer_is_the_core_renderer_of_the_json_answer():
    images, calib = synthetic_request(size=(320, 180), sample_id="proto-png")
    with ServerThread(predictor_factory=lambda s: FakePredictor()) as st, httpx.Client(base_url=st.url) as c:
        doc = c.post("/v1/predict?timing=false", files=multipart_files(images, calib))
        png = c.post("/v1/predict?timing=false", files=multipart_files(images, calib), headers={"Accept": "image/png"})
    assert doc.status_code == 200 and png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content == render_bev_png(orjson.loads(doc.content))
    assert Image.open(io.BytesIO(png.content)).format == "PNG"


def test_the_client_renderer_is_the_core_renderer():
    import scalablemap.client.render as client_render
    import scalablemap.render as core_render

    for name in client_render.__all__:
        assert getattr(client_render, name) is getattr(core_render, name), name


def test_the_routers_ship_in_the_wheel():
    """setup.py puts every package under pyproject's package-dir folders in the wheel (tests/test_install.py builds
    it and compares with the tree); a package is a folder with an __init__.py, so a service folder of Python files
    without one (a namespace package) would be left out of the wheel while an editable install still finds it."""
    import tomllib

    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    assert mapping.get("scalablemap.service") == "service", mapping
    for folder in {p.parent for p in (ROOT / "service").rglob("*.py")}:
        assert (folder / "__init__.py").is_file(), f"{folder.relative_to(ROOT)} has Python files but no __init__.py"
    assert (ROOT / "service" / "routes" / "__init__.py").is_file()
