"""Deformable attention: the grid_sample core against the loop reference (float64), gradcheck, the module."""

import math

import pytest
import torch

from scalablemap.model.msda import MSDeformableAttention, ms_deform_attn, ms_deform_attn_reference

SHAPES = [(3, 5), (2, 3)]  # two levels, non-square


def _inputs(B=2, Q=3, M=2, D=3, P=2, shapes=SHAPES, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, dtype=dtype)
    # include locations outside the map and near the borders (zero padding)
    loc = torch.rand(B, Q, M, len(shapes), P, 2, generator=g, dtype=dtype) * 1.4 - 0.2
    w = torch.rand(B, Q, M, len(shapes), P, generator=g, dtype=dtype)
    w = w / w.flatten(-2).sum(-1)[..., None, None]
    return value, loc, w


def test_core_matches_loop_reference_float64():
    value, loc, w = _inputs()
    fast = ms_deform_attn(value, SHAPES, loc, w)
    ref = ms_deform_attn_reference(value, SHAPES, loc, w)
    assert fast.shape == (2, 3, 2 * 3)
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-10)


def test_core_matches_loop_reference_float32():
    value, loc, w = _inputs(dtype=torch.float32, seed=1)
    torch.testing.assert_close(
        ms_deform_attn(value, SHAPES, loc, w), ms_deform_attn_reference(value, SHAPES, loc, w), rtol=1e-2, atol=1e-3
    )


def test_pixel_centres_and_outside():
    """A location on a pixel centre returns that pixel; far outside returns zero."""
    value = torch.arange(6, dtype=torch.float64).view(1, 6, 1, 1)  # one level 2 x 3
    loc = torch.tensor([[(1.5 / 3, 0.5 / 2)], [(5.0, 5.0)]], dtype=torch.float64).view(1, 2, 1, 1, 1, 2)
    w = torch.ones(1, 2, 1, 1, 1, dtype=torch.float64)
    out = ms_deform_attn(value, [(2, 3)], loc, w)
    assert out[0, 0, 0].item() == pytest.approx(1.0)  # row 0, column 1
    assert out[0, 1, 0].item() == 0.0


def test_gradcheck_core():
    value, loc, w = _inputs(B=1, Q=2, M=2, D=2, P=2)
    value.requires_grad_(True)
    loc.requires_grad_(True)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v, loc_, a: ms_deform_attn(v, SHAPES, loc_, a), (value, loc, w), eps=1e-6, atol=1e-5
    )


def test_gradients_match_reference():
    value, loc, w = _inputs(B=1, Q=2, M=2, D=2, P=2, seed=3)
    grads = []
    for fn in (ms_deform_attn, ms_deform_attn_reference):
        ins = [t.clone().requires_grad_(True) for t in (value, loc, w)]
        fn(ins[0], SHAPES, ins[1], ins[2]).pow(2).sum().backward()
        grads.append([t.grad for t in ins])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_module_init_and_shapes():
    attn = MSDeformableAttention(embed_dims=16, num_heads=4, spatial_shapes=[(5, 4)], num_points=3, dropout=0.0)
    assert torch.count_nonzero(attn.sampling_offsets.weight) == 0
    assert torch.count_nonzero(attn.attention_weights.weight) == 0
    bias = attn.sampling_offsets.bias.view(4, 1, 3, 2)
    # head 0 looks along +x, points at distances 1, 2, 3
    torch.testing.assert_close(bias[0, 0], torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))
    assert bias.abs().amax().item() == pytest.approx(3.0)
    q, v = torch.randn(2, 7, 16), torch.randn(2, 5 * 4, 16)
    ref = torch.rand(2, 7, 2)
    out = attn(q, v, ref, query_pos=torch.randn(1, 7, 16))
    assert out.shape == (2, 7, 16) and torch.isfinite(out).all()


def test_module_matches_manual_computation():
    """The module = residual + output_proj(core(value_proj(v), ref + offsets / (W, H), softmax(weights)))."""
    torch.manual_seed(0)
    C, M, P, (H, W) = 8, 2, 2, (3, 4)
    attn = MSDeformableAttention(C, M, [(H, W)], P, dropout=0.0).double()
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_()
        attn.attention_weights.weight.normal_()
    q, v, ref = torch.randn(1, 5, C).double(), torch.randn(1, H * W, C).double(), torch.rand(1, 5, 2).double()
    off = attn.sampling_offsets(q).view(1, 5, M, 1, P, 2) / torch.tensor([W, H]).double()
    aw = attn.attention_weights(q).view(1, 5, M, P).softmax(-1).view(1, 5, M, 1, P)
    core = ms_deform_attn_reference(
        attn.value_proj(v).view(1, H * W, M, C // M), [(H, W)], ref[:, :, None, None, None, :] + off, aw
    )
    torch.testing.assert_close(attn(q, v, ref), q + attn.output_proj(core), rtol=0, atol=1e-10)


def test_low_precision_values_sample_in_location_precision():
    value, loc, w = _inputs(dtype=torch.float32)
    out = ms_deform_attn(value.half(), SHAPES, loc, w.half())
    assert out.dtype == torch.float16
    assert math.isfinite(out.float().abs().max().item())
