"""The network: backbone names and freezing, geometry of the SCA, midpoint insertion, every preset forward/backward."""

import numpy as np
import pytest
import torch

from scalablemap.geometry import CAMERA_ORDER, ego_to_image, nuscenes_rig
from scalablemap.model.backbone import ResNet, load_torchvision_weights
from scalablemap.model.config import PRESETS, get_preset
from scalablemap.model.decoder import insert_midpoints, insertion_steps, inverse_sigmoid
from scalablemap.model.encoder import SpatialCrossAttention, bev_cell_centres, project_anchors
from scalablemap.model.msda import ms_deform_attn_reference
from scalablemap.model.network import ScalableMap, build_model


@pytest.fixture(autouse=True)
def _two_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(n)


def small_cfg(**kw):
    """nano with a smaller input and BEV: the same code paths, a fraction of the time."""
    base = dict(
        name="small",
        image_size=(96, 160),
        crop_top=0,
        bev_size=(16, 8),
        embed_dims=32,
        ffn_dims=64,
        num_heads=4,
        mlp_topview=24,
        num_instances=5,
        backbone_width=8,
    )
    base.update(kw)
    return get_preset("nano").replace(**base)


def rig_ego2img(cfg, B=1, shift=(0.0, 0.0, 0.0), yaw=0.0):
    """(B, 6, 4, 4) ego2img of the nuScenes rig for `cfg.image_size`, the rig moved by `shift` / rotated by `yaw`."""
    rig = nuscenes_rig()
    W0, H0 = rig["image_size"]
    scale = (cfg.image_size[1] / W0, cfg.image_size[0] / H0)
    c, s = np.cos(yaw), np.sin(yaw)
    move = np.eye(4)
    move[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    move[:3, 3] = shift
    mats = []
    for cam in CAMERA_ORDER:
        info = rig["cameras"][cam]
        m = ego_to_image(info["intrinsics"], info["sensor2ego"]["translation"], info["sensor2ego"]["rotation"], scale)
        mats.append(m @ np.linalg.inv(move))
    return torch.tensor(np.stack(mats), dtype=torch.float32)[None].repeat(B, 1, 1, 1)


# ---------------------------------------------------------------- backbone

TORCHVISION_RESNET50 = {  # a few torchvision resnet50 keys and shapes
    "conv1.weight": (64, 3, 7, 7),
    "bn1.running_mean": (64,),
    "bn1.num_batches_tracked": (),
    "layer1.0.conv1.weight": (64, 64, 1, 1),
    "layer1.0.downsample.0.weight": (256, 64, 1, 1),
    "layer1.0.downsample.1.running_var": (256,),
    "layer2.0.conv2.weight": (128, 128, 3, 3),
    "layer3.5.bn3.weight": (1024,),
    "layer4.0.downsample.0.weight": (2048, 1024, 1, 1),
    "layer4.2.conv3.weight": (2048, 512, 1, 1),
    "layer4.2.bn3.bias": (2048,),
}


def test_torchvision_names_and_count_resnet50():
    sd = ResNet("resnet50", 64, 4, frozen_stages=0, freeze_bn=False).state_dict()
    for k, shape in TORCHVISION_RESNET50.items():
        assert tuple(sd[k].shape) == shape, k
    assert not any(k.startswith("fc.") for k in sd)
    assert len(sd) == 320 - 2  # torchvision resnet50 state_dict minus fc.weight / fc.bias
    n = sum(p.numel() for p in ResNet("resnet50").parameters())
    assert n == 23_508_032  # torchvision resnet50 without fc


def test_load_torchvision_state_dict():
    """A torchvision-style state dict (with fc) loads strictly; stages that are not built are dropped."""
    full = ResNet("resnet18", 64, 4, frozen_stages=0, freeze_bn=False)
    sd = {k: torch.randn_like(v.float()).to(v.dtype) for k, v in full.state_dict().items()}
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    c4 = ResNet("resnet18", 64, 3)
    load_torchvision_weights(c4, sd)
    assert torch.equal(c4.layer3[1].conv2.weight, sd["layer3.1.conv2.weight"])
    with pytest.raises(ValueError, match="shape mismatches"):
        load_torchvision_weights(ResNet("resnet18", 32, 3), sd)


@pytest.mark.parametrize("arch,count", [("resnet18", 11_689_512 - 513_000), ("resnet34", 21_797_672 - 513_000)])
def test_torchvision_counts_basic(arch, count):
    model = ResNet(arch, 64, 4, frozen_stages=0, freeze_bn=False)
    assert sum(p.numel() for p in model.parameters()) == count
    assert tuple(model.state_dict()["layer4.0.downsample.0.weight"].shape) == (512, 256, 1, 1)


def test_stride_out_stage_and_width():
    m = ResNet("resnet18", 32, 3, frozen_stages=0, freeze_bn=False)
    assert not hasattr(m, "layer4") and m.out_channels == 128 and m.stride == 16
    assert tuple(m.layer1[0].conv1.weight.shape) == (32, 32, 3, 3)
    assert m(torch.randn(1, 3, 64, 96)).shape == (1, 128, 4, 6)
    m50 = ResNet("resnet50", 64, 3)
    assert m50.out_channels == 1024 and m50(torch.randn(1, 3, 64, 64)).shape == (1, 1024, 4, 4)
    # style='pytorch': the stride sits on the 3x3 conv of the bottleneck
    assert m50.layer2[0].conv1.stride == (1, 1) and m50.layer2[0].conv2.stride == (2, 2)


def test_frozen_stages_and_freeze_bn():
    m = ResNet("resnet18", 16, 4, frozen_stages=1, freeze_bn=False).train()
    assert not any(p.requires_grad for p in [*m.conv1.parameters(), *m.bn1.parameters(), *m.layer1.parameters()])
    assert all(p.requires_grad for p in m.layer2.parameters())
    assert not m.bn1.training and not m.layer1[0].bn1.training and m.layer2[0].bn1.training
    before = m.layer1[0].bn1.running_mean.clone()
    m(torch.randn(2, 3, 64, 64))
    torch.testing.assert_close(m.layer1[0].bn1.running_mean, before)  # eval mode: stats untouched

    m = ResNet("resnet18", 16, 4, frozen_stages=0, freeze_bn=True).train()
    bns = [x for x in m.modules() if isinstance(x, torch.nn.BatchNorm2d)]
    assert bns and all(not b.training for b in bns)
    assert all(not p.requires_grad for b in bns for p in b.parameters())
    assert m.conv1.weight.requires_grad and m.layer1[0].conv1.weight.requires_grad
    stats = [b.running_var.clone() for b in bns]
    m(torch.randn(2, 3, 64, 64))
    assert all(torch.equal(s, b.running_var) for s, b in zip(stats, bns))


# ---------------------------------------------------------------- geometry / SCA


def test_bev_cell_centres_convention():
    cfg = get_preset("paper-r50-long")
    xy = bev_cell_centres(cfg).view(200, 100, 2)
    torch.testing.assert_close(xy[0, 0], torch.tensor([-59.7, -14.85]))  # row 0 at the rear, column 0 on the right
    torch.testing.assert_close(xy[199, 99], torch.tensor([59.7, 14.85]))
    torch.testing.assert_close(xy[10, 3], torch.tensor([-60 + 10.5 * 0.6, -15 + 3.5 * 0.3]))


def test_projection_visibility():
    """A point straight ahead is visible in CAM_FRONT near the image centre column, and behind it in CAM_BACK."""
    cfg = get_preset("paper-r50-long")
    e2i = rig_ego2img(cfg)
    pts = torch.tensor([[[20.0, 0.0, 1.0, 1.0]], [[-20.0, 0.0, 1.0, 1.0]]])  # (Q=2, Z=1, 4)
    ref, mask = project_anchors(pts, e2i, cfg.padded_size)
    front, back = CAMERA_ORDER.index("CAM_FRONT"), CAMERA_ORDER.index("CAM_BACK")
    assert mask[0, front, 0, 0] and not mask[0, back, 0, 0]
    assert mask[0, back, 1, 0] and not mask[0, front, 1, 0]
    assert abs(ref[0, front, 0, 0, 0].item() - 0.5) < 0.05
    assert (ref[0, front, 1, 0] <= -100).all()  # behind the camera: far outside


def test_sca_dense_matches_naive_per_camera():
    """The folded dense SCA equals: per sample and camera, MSDA over the hit queries only, averaged over hits."""
    torch.manual_seed(0)
    B, N, Q, C, M, P, Z, (hf, wf) = 2, 3, 5, 8, 2, 4, 2, (3, 4)
    sca = SpatialCrossAttention(C, M, P, Z, dropout=0.0, feat_shape=(hf, wf)).double()
    with torch.no_grad():
        sca.sampling_offsets.weight.normal_(std=0.3)
        sca.attention_weights.weight.normal_()
    query, value = torch.randn(B, Q, C).double(), torch.randn(B, N, hf * wf, C).double()
    ref = torch.rand(B, N, Q, Z, 2).double()
    mask = torch.rand(B, N, Q, Z) > 0.6
    out = sca(query, value, ref, mask)

    off = sca.sampling_offsets(query).view(B, Q, M, P // Z, Z, 2) / torch.tensor([wf, hf]).double()
    aw = sca.attention_weights(query).view(B, Q, M, P).softmax(-1)
    v = sca.value_proj(value)
    expected = torch.zeros(B, Q, C).double()
    for b in range(B):
        for q in range(Q):
            hits = [c for c in range(N) if mask[b, c, q].any()]
            acc = torch.zeros(C).double()
            for c in hits:
                loc = (ref[b, c, q][None, None, :, :] + off[b, q]).reshape(1, 1, M, 1, P, 2)
                acc = (
                    acc
                    + ms_deform_attn_reference(
                        v[b, c].view(1, hf * wf, M, C // M), [(hf, wf)], loc, aw[b, q].view(1, 1, M, 1, P)
                    )[0, 0]
                )
            expected[b, q] = acc / max(len(hits), 1)
    torch.testing.assert_close(out, query + sca.output_proj(expected), rtol=0, atol=1e-10)


def test_sca_per_sample_calibration():
    """Two samples with different ego2img in one batch give what each gives alone (fixes OD-08)."""
    torch.manual_seed(0)
    cfg = small_cfg()
    model = ScalableMap(cfg).eval()
    e2i = torch.cat([rig_ego2img(cfg), rig_ego2img(cfg, shift=(1.5, 0.4, 0.1), yaw=0.3)])
    feats = torch.randn(2, 6, cfg.embed_dims, *cfg.feat_size)
    with torch.no_grad():
        both = model.encode_position(feats, e2i)
        alone = torch.cat([model.encode_position(feats[i : i + 1], e2i[i : i + 1]) for i in range(2)])
        swapped = model.encode_position(feats, e2i.flip(0))
    torch.testing.assert_close(both, alone, rtol=1e-5, atol=1e-5)
    assert (both - swapped).abs().max() > 1e-3  # the calibration matters
    _, mask = project_anchors(model.encoder.anchors, e2i, cfg.padded_size)
    assert not torch.equal(mask[0], mask[1])


# ---------------------------------------------------------------- decoder


def test_insert_midpoints():
    x = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    y = insert_midpoints(x)
    assert y.shape == (2, 3, 7, 5)
    torch.testing.assert_close(y[:, :, 0::2], x, rtol=0, atol=0)
    torch.testing.assert_close(y[:, :, 1::2], 0.5 * (x[:, :, :-1] + x[:, :, 1:]), rtol=0, atol=0)
    assert insert_midpoints(y).shape[2] == 13
    assert insertion_steps((3, 5, 9, 17, 17, 17)) == (True, True, True, False, False)
    with pytest.raises(ValueError):
        insertion_steps((3, 6))


@pytest.mark.parametrize("schedule", [(2, 3, 5, 9, 9, 9), (3, 5, 9, 17, 17, 17), (4, 7, 13, 25, 25, 25)])
def test_vertex_schedules(schedule):
    cfg = small_cfg(points_schedule=schedule)
    model = ScalableMap(cfg).train()
    out = model(torch.randn(1, 6, 3, *cfg.padded_size), rig_ego2img(cfg))
    sizes = [a["pred_points"].shape for a in out["aux_outputs"]] + [out["pred_points"].shape]
    assert sizes == [(1, cfg.num_instances, p, 2) for p in schedule]
    assert model.decoder.pts_embedding.weight.shape[0] == cfg.num_instances * schedule[0]
    out["pred_points"].sum().backward()


def test_reference_midpoints_follow_refinement():
    """The inserted references of layer l+1 are midpoints of the refined layer-l references (normalised space)."""
    cfg = small_cfg()
    model = ScalableMap(cfg).eval()
    seen = []
    hook = model.decoder.layers[1].register_forward_pre_hook(lambda mod, args: seen.append(args[3].detach()))
    with torch.no_grad():
        out = model(torch.randn(1, 6, 3, *cfg.padded_size), rig_ego2img(cfg))
    hook.remove()
    N, P = cfg.num_instances, cfg.points_schedule[0]
    ref1 = seen[0].view(1, N, 2 * P - 1, 2)
    # "double": points_0 = sigmoid(logit(ref_1) + delta_0), ref_1 = sigmoid(logit(ref_0) + delta_0)
    p0 = out["aux_outputs"][0]["pred_points"]
    ref0 = model.decoder.reference_points(model.decoder.initial_queries(1)[0]).sigmoid()
    ref0 = ref0.view(1, N, P, 2)
    delta = inverse_sigmoid(p0) - inverse_sigmoid(ref1[:, :, 0::2])
    torch.testing.assert_close(inverse_sigmoid(ref1[:, :, 0::2]), inverse_sigmoid(ref0) + delta, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(ref1[:, :, 1::2], 0.5 * (ref1[:, :, :-2:2] + ref1[:, :, 2::2]))


def test_head_offset_single_vs_double():
    cfg = small_cfg()
    torch.manual_seed(0)
    double = ScalableMap(cfg).eval()
    single = ScalableMap(cfg.replace(head_offset="single")).eval()
    single.load_state_dict(double.state_dict())
    x, e2i = torch.randn(1, 6, 3, *cfg.padded_size), rig_ego2img(cfg)
    with torch.no_grad():
        pd, ps = (m(x, e2i)["aux_outputs"][0]["pred_points"] for m in (double, single))
        ref0 = double.decoder.reference_points(double.decoder.initial_queries(1)[0]).sigmoid()
    ref0 = inverse_sigmoid(ref0.view_as(pd))
    # logit(p_double) - logit(ref_0) = 2 delta = 2 (logit(p_single) - logit(ref_0))
    torch.testing.assert_close(inverse_sigmoid(pd) - ref0, 2 * (inverse_sigmoid(ps) - ref0), rtol=1e-3, atol=1e-3)


def test_ablation_switches():
    cfg = small_cfg(use_sgff=False, use_sqg=False)
    model = ScalableMap(cfg).train()
    assert model.instance is None and not hasattr(model.fusion, "seg_head")
    out = model(torch.randn(2, 6, 3, *cfg.padded_size), rig_ego2img(cfg, B=2))
    assert out["drivable_logits"] is None
    assert all(a["pred_points"].shape[2] == 17 for a in out["aux_outputs"])
    out["pred_logits"].sum().backward()


def test_build_model():
    model, criterion, postprocess = build_model(small_cfg())
    assert isinstance(model, ScalableMap)
    assert callable(criterion) and callable(postprocess)


# ---------------------------------------------------------------- presets


def _forward_backward(cfg, B):
    torch.manual_seed(0)
    model = ScalableMap(cfg).train()
    images = torch.randn(B, 6, 3, *cfg.padded_size)
    out = model(images, rig_ego2img(cfg, B=B))
    H, W = cfg.bev_size
    N, C = cfg.num_instances, cfg.num_classes
    assert out["pred_logits"].shape == (B, N, C)
    assert out["pred_points"].shape == (B, N, cfg.num_points, 2)
    assert len(out["aux_outputs"]) == cfg.num_decoder_layers - 1
    assert out["drivable_logits"].shape == (B, 2, H, W)
    pts = torch.stack([o["pred_points"] for o in out["aux_outputs"][3:]] + [out["pred_points"]])
    assert torch.isfinite(pts).all() and (pts >= 0).all() and (pts <= 1).all()
    loss = out["pred_logits"].sigmoid().mean() + pts.mean() + out["drivable_logits"].mean()
    loss = loss + sum(o["pred_points"].mean() + o["pred_logits"].mean() for o in out["aux_outputs"][:2])
    loss.backward()
    probes = [
        "backbone.layer2.0.conv1.weight",
        "neck.lateral_conv.weight",
        "encoder.bev_embedding.weight",
        "encoder.layers.0.cross_attn.value_proj.weight",
        "fusion.merge.0.weight",
        "decoder.layers.0.cross_attn.sampling_offsets.weight",
        "decoder.pts_embedding.weight",
        "decoder.reg_branches.0.4.weight",
        "decoder.cls_branches.5.6.bias",
    ]
    if cfg.use_sgff:
        probes.append("instance.global_linear.weight")
    params = dict(model.named_parameters())
    for name in probes:
        g = params[name].grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
    return model


def test_preset_nano_forward_backward():
    model = _forward_backward(get_preset("nano"), B=2)
    assert not any(p.requires_grad is False for p in model.parameters())  # nano freezes nothing


@pytest.mark.parametrize("name", [n for n in PRESETS if n.startswith("paper")])
def test_preset_paper_forward_backward(name):
    """Heavy (189 M parameters, six 480 x 800 images): one forward/backward at batch 1."""
    cfg = get_preset(name)
    model = _forward_backward(cfg, B=1)
    assert 180e6 < sum(p.numel() for p in model.parameters()) < 200e6
    # from scratch nothing is frozen (OD-35); the preset's frozen_stages / freeze_bn apply with ImageNet weights
    assert model.backbone.layer1[0].conv1.weight.grad is not None
    assert cfg.frozen_stages == 1 and cfg.freeze_bn


def test_autocast_keeps_points_fp32_and_two_encoder_layers():
    cfg = small_cfg(num_encoder_layers=2)
    model = ScalableMap(cfg).eval()
    assert len(model.encoder.layers) == 2
    x, e2i = torch.randn(1, 6, 3, *cfg.padded_size), rig_ego2img(cfg)
    with torch.no_grad():
        ref = model(x, e2i)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(x, e2i)
    assert out["pred_points"].dtype == torch.float32 and out["pred_logits"].dtype == torch.float32
    assert (out["pred_points"] - ref["pred_points"]).abs().max() < 0.05


def test_torch_export_static_shapes():
    """No data-dependent shapes: the model exports with torch.export and the export reproduces eager."""
    cfg = small_cfg()
    model = ScalableMap(cfg).eval()
    x, e2i = torch.randn(2, 6, 3, *cfg.padded_size), rig_ego2img(cfg, B=2)
    exported = torch.export.export(model, (x, e2i))
    with torch.no_grad():
        a, b = model(x, e2i), exported.module()(x, e2i)
    torch.testing.assert_close(a["pred_points"], b["pred_points"])
