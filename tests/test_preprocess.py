"""preprocess_sample / collate: shapes, normalisation, padding, ego2img of resized images (ego frame)."""

import numpy as np
import pytest
import torch

from scalablemap.geometry import nuscenes_rig, project_points
from scalablemap.model.config import get_preset
from scalablemap.model.preprocess import IMAGENET_MEAN, IMAGENET_STD, collate, preprocess_sample
from scalablemap.schema import Calibration


@pytest.fixture(scope="module")
def calib():
    return Calibration(cameras=nuscenes_rig()["cameras"])


def _cfg(**kw):
    return get_preset("nano").replace(**{"image_size": (90, 160), "crop_top": 0, **kw})


def test_shapes_and_padding(calib):
    cfg = _cfg()
    imgs = [np.full((900, 1600, 3), 200, np.uint8) for _ in range(6)]
    x, m = preprocess_sample(imgs, calib, cfg)
    Hp, Wp = cfg.padded_size
    assert (Hp, Wp) == (96, 160)
    assert x.shape == (6, 3, Hp, Wp) and x.dtype == torch.float32
    assert m.shape == (6, 4, 4) and m.dtype == torch.float32
    assert torch.all(x[:, :, 90:, :] == 0)  # bottom padding is zero (= the mean colour)
    expected = (200 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    assert torch.allclose(x[:, :, :90, :].mean(dim=(0, 2, 3)), expected, atol=1e-5)


def test_mean_colour_normalises_to_zero(calib):
    cfg = _cfg()
    img = np.zeros((90, 160, 3), np.float32) + np.array(IMAGENET_MEAN, np.float32)
    x, _ = preprocess_sample([img] * 6, calib, cfg)
    assert torch.allclose(x, torch.zeros_like(x), atol=1e-4)


def test_resized_projection_keeps_relative_position(calib):
    cfg = _cfg()
    imgs = [np.zeros((900, 1600, 3), np.uint8)] * 6
    _, m_small = preprocess_sample(imgs, calib, cfg)
    full = calib.ego2img_array()
    pts = np.array([[10.0, 0.0, 0.0], [25.0, -3.0, 1.0], [7.0, 2.0, 0.5]])
    uv_full, _, ok_full = project_points(full[0], pts)
    uv_small, _, ok_small = project_points(m_small[0].double().numpy(), pts)
    assert ok_full.all() and ok_small.all()
    np.testing.assert_allclose(uv_small / [160, 90], uv_full / [1600, 900], atol=1e-5)
    # the n015 test vector: ego (10, 0, 0) -> (825.70, 714.71) at full resolution
    np.testing.assert_allclose(uv_full[0], [825.70, 714.71], atol=0.05)


def test_source_sizes_for_reduced_decode(calib):
    """An image decoded at 1/4 scale with source_sizes = full size gives the same matrices as the full image."""
    cfg = _cfg()
    _, m_full = preprocess_sample([np.zeros((900, 1600, 3), np.uint8)] * 6, calib, cfg)
    _, m_quarter = preprocess_sample(
        [np.zeros((225, 400, 3), np.uint8)] * 6, calib, cfg, source_sizes=[(1600, 900)] * 6
    )
    assert torch.allclose(m_full, m_quarter)
    _, m_wrong = preprocess_sample([np.zeros((225, 400, 3), np.uint8)] * 6, calib, cfg)
    assert not torch.allclose(m_full, m_wrong)


def test_torch_chw_uint8_matches_numpy(calib):
    cfg = _cfg()
    rng = np.random.default_rng(0)
    arrs = [rng.integers(0, 256, (120, 200, 3), dtype=np.uint8) for _ in range(6)]
    a, ma = preprocess_sample(arrs, calib, cfg)
    b, mb = preprocess_sample([torch.from_numpy(x).permute(2, 0, 1).contiguous() for x in arrs], calib, cfg)
    assert torch.allclose(a, b) and torch.allclose(ma, mb)


def test_crop_top_shifts_rows(calib):
    cfg = _cfg(crop_top=20)
    assert cfg.padded_size == (96, 160)
    img = np.zeros((90, 160, 3), np.uint8)
    img[20:, :, :] = 255
    x, m = preprocess_sample([img] * 6, calib, cfg)
    assert torch.all(x[:, :, :70] > 2.0) and torch.all(x[:, :, 70:] == 0)
    _, m0 = preprocess_sample([img] * 6, calib, _cfg())
    p = torch.tensor([10.0, 0.0, 0.0, 1.0])
    a, b = m[0] @ p, m0[0] @ p
    assert torch.allclose(a[1] / a[2], b[1] / b[2] - 20, atol=1e-3)


def test_collate_and_errors(calib):
    cfg = _cfg()
    s = preprocess_sample([np.zeros((90, 160, 3), np.uint8)] * 6, calib, cfg)
    imgs, mats = collate([s, s, s])
    assert imgs.shape == (3, 6, 3, 96, 160) and mats.shape == (3, 6, 4, 4)
    with pytest.raises(ValueError):
        preprocess_sample([np.zeros((90, 160, 3), np.uint8)] * 5, calib, cfg)
    with pytest.raises(ValueError):
        preprocess_sample([np.zeros((90, 160), np.uint8)] * 6, calib, cfg)


# ---------------------------------------------------------------- the NumPy fast path vs the PyTorch reference
from scalablemap.model.inference import InputBuilder  # noqa: E402
from scalablemap.model.preprocess import preprocess_sample_fast  # noqa: E402


@pytest.mark.parametrize("cfg_kw", [{}, {"crop_top": 20}, {"image_size": (216, 384), "crop_top": 88}])
@pytest.mark.parametrize("hw", [(225, 400), (900, 1600), (90, 160), (45, 77), (451, 799), (100, 100)])
def test_fast_path_equals_the_torch_reference(calib, cfg_kw, hw):
    """Downscale, upscale, identity, odd sizes and aspect changes, with and without crop_top: the fast path
    samples the same bilinear taps, so only float rounding separates them (values are in units of std)."""
    cfg = _cfg(**cfg_kw)
    rng = np.random.default_rng(hw[0] * 7 + hw[1])
    imgs = [rng.integers(0, 256, (hw[0], hw[1], 3), dtype=np.uint8) for _ in range(6)]
    src = [(1600, 900)] * 6
    x_ref, m_ref = preprocess_sample(imgs, calib, cfg, src)
    x_fast, m_fast = preprocess_sample_fast(imgs, calib, cfg, src)
    assert x_fast.shape == x_ref.shape and x_fast.dtype == torch.float32
    assert torch.allclose(x_fast, x_ref, atol=2e-4, rtol=0)
    assert torch.equal(m_fast, m_ref)


def test_fast_path_sees_edges_and_gradients(calib):
    """A structured image (not noise): a sharp vertical edge and a ramp land on the same pixels."""
    cfg = _cfg(image_size=(216, 384), crop_top=88)
    img = np.zeros((225, 400, 3), np.uint8)
    img[:, 200:] = 255
    img[:, :, 1] = np.linspace(0, 255, 225, dtype=np.float32).astype(np.uint8)[:, None]
    imgs = [img] * 6
    x_ref, _ = preprocess_sample(imgs, calib, cfg)
    x_fast, _ = preprocess_sample_fast(imgs, calib, cfg)
    assert torch.allclose(x_fast, x_ref, atol=2e-4, rtol=0)


def test_input_builder_any_order_equals_prepare(calib):
    cfg = get_preset("nano")
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, (225, 400, 3), dtype=np.uint8) for _ in range(6)]
    src = [(1600, 900)] * 6
    b = InputBuilder(cfg)
    for i in (5, 0, 3, 1, 4, 2):  # decode threads finish in any order
        b.add(i, imgs[i], src[i])
    x, m = b.finish(calib)
    x_ref, m_ref = preprocess_sample(imgs, calib, cfg, src)
    assert torch.allclose(x, x_ref, atol=2e-4, rtol=0) and torch.equal(m, m_ref)


def test_input_builder_errors_name_the_problem(calib):
    b = InputBuilder(get_preset("nano"))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        b.add(0, np.zeros((10, 10), np.uint8))
    b.add(0, np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="CAM_FRONT_RIGHT"):
        b.finish(calib)
