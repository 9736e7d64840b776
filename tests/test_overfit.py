"""Overfitting: the full `nano` network, criterion and matcher learn two fixed synthetic samples.

This is the end-to-end check that gradients flow through every branch (backbone, position-aware encoder,
instance branch, SGFF, progressive decoder with query insertion) into a total loss that falls by 10x within a
bounded number of steps. It uses the real synthetic renderer (small images) and the real dataset path.
"""

import pytest
import torch
from synth_util import make_synth

STEPS = 200


@pytest.fixture(scope="module")
def two_samples(tmp_path_factory):
    out = tmp_path_factory.mktemp("overfit")
    make_synth(out, 2, 11, "400x225")
    return out


def test_nano_overfits_two_samples(two_samples):
    from scalablemap.data.dataset import MapDataset
    from scalablemap.model.config import get_preset
    from scalablemap.model.network import build_model
    from scalablemap.training.loop import _Collate

    torch.manual_seed(0)
    cfg = get_preset("nano")
    model, criterion, _ = build_model(cfg)
    ds = MapDataset(two_samples, cfg, augment=False)
    images, ego2img, targets, drivable, _ = _Collate(cfg)([ds[0], ds[1]])
    assert sum(int(t["labels"].numel()) for t in targets) > 0, "the samples must hold ground truth"
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    model.train()
    losses = []
    for _ in range(STEPS):
        loss, _terms = criterion(model(images, ego2img), targets, drivable)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        losses.append(float(loss.detach()))
        if losses[-1] * 10 <= losses[0]:
            break
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] * 10 <= losses[0], f"loss went {losses[0]:.3f} -> {losses[-1]:.3f} in {len(losses)} steps"
