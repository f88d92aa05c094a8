"""The policy network: the paper's layout and size, and per-sample independence (no statistics shared in a batch)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from endocal.errors import EndoError
from endotrain.config import preset
from endotrain.model import MotionPolicyNet, count_parameters
from endotrain.model.flow import FLOW_SCALE, flow_channels, two_frame_flow

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _flow(batch: int, size: int, seed: int = 1) -> torch.Tensor:
    """A chained-flow input (B, 2, S, S) for the presets that read it (tiny, mid)."""
    return torch.randn(batch, 2, size, size, generator=torch.Generator().manual_seed(seed)) * 0.5


def _inputs(batch: int, size: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(2, batch, 3, size, size, generator=g) * 2 - 1
    return (torch.randn(batch, 8, 6, generator=g), torch.randint(0, 100, (batch,), generator=g), images[0], images[1],
            torch.randn(batch, 6, generator=g))


def test_paper_architecture_size_and_shapes():
    torch.manual_seed(0)
    net = MotionPolicyNet(preset("paper").model)
    # Scoped estimate for the full model: about 33 M parameters (31.2 M with this head and U-Net).
    assert 28e6 < count_parameters(net) < 36e6
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())
    x, t, a, b, s = _inputs(2, 160)
    stem = net.pair_encoder.stem(a)
    assert stem.shape == (2, 128, 40, 40)  # docs/design.md: two 128-ch maps concatenate to 256 ch at 40x40
    assert net(x, t, a, b, s).shape == (2, 8, 6)


def test_mid_preset_sits_between_tiny_and_paper():
    """``mid``: tiny's CPU options at twice its widths on 96 px images; an unknown name lists the presets."""
    sizes = {}
    for name in ("tiny", "mid", "paper"):
        torch.manual_seed(0)
        sizes[name] = count_parameters(MotionPolicyNet(preset(name).model))
    assert 3 * sizes["tiny"] < sizes["mid"] < sizes["paper"] / 5
    mid, tiny = preset("mid"), preset("tiny")
    assert (mid.model.flow_input, mid.model.pooled_size, mid.model.aux_regression) == (True, 3, True)
    # the same sampler; mid alone averages over the eight maps (tests/test_symmetries.py)
    assert dataclasses.replace(mid.diffusion, average_symmetries=False) == tiny.diffusion
    assert mid.train.state_noise_trans_mm == tiny.train.state_noise_trans_mm
    assert mid.train.quarter_turns and mid.train.mirror and tiny.train.quarter_turns and tiny.train.mirror
    torch.manual_seed(0)
    x, t, a, b, s = _inputs(2, 96)
    assert MotionPolicyNet(mid.model)(x, t, a, b, s, flow=_flow(2, 96)).shape == (2, 8, 6)
    with pytest.raises(EndoError, match="use paper, mid, tiny"):
        preset("small")


@pytest.mark.parametrize("train_mode", [False, True])
def test_output_of_a_sample_does_not_depend_on_its_batch(train_mode):
    torch.manual_seed(0)
    net = MotionPolicyNet(preset("tiny").model).train(train_mode)
    x, t, a, b, s = _inputs(5, 48)
    f = _flow(5, 48)
    with torch.no_grad():
        together = net(x, t, a, b, s, flow=f)
        alone = torch.cat([net(x[i:i + 1], t[i:i + 1], a[i:i + 1], b[i:i + 1], s[i:i + 1], flow=f[i:i + 1])
                           for i in range(5)])
    assert torch.allclose(together, alone, atol=1e-5)


def test_both_inputs_reach_the_output():
    torch.manual_seed(0)
    net = MotionPolicyNet(preset("tiny").model).eval()
    x, t, a, b, s = _inputs(3, 48)
    f = _flow(3, 48)
    with torch.no_grad():
        ref = net(x, t, a, b, s, flow=f)
        assert not torch.allclose(ref, net(x, t, a, a, s, flow=f), atol=1e-4)  # the target image matters
        assert not torch.allclose(ref, net(x, t, a, b, s, flow=-f), atol=1e-4)  # the chained flow matters
        assert not torch.allclose(ref, net(x, t, a, b, s + 1.0, flow=f), atol=1e-4)  # the state matters
        assert not torch.allclose(ref, net(x, (t + 50) % 100, a, b, s, flow=f), atol=1e-4)  # the timestep matters
        with pytest.raises(ValueError, match="pass flow"):
            net(x, t, a, b, s)


def _texture(size: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB texture (uint8), twice the size, so shifted crops stay inside it."""
    import cv2

    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, (2 * size, 2 * size)).astype(np.float32), (0, 0), 1.5)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX)
    return np.repeat(grey[..., None], 3, axis=2).astype(np.uint8)


def test_flow_input_measures_a_known_image_shift():
    size, (dx, dy) = 48, (2, -1)
    big = _texture(size)
    o = size // 2
    img_t = big[o:o + size, o:o + size][None]
    img_tk = big[o - dy:o - dy + size, o - dx:o - dx + size][None]  # content moves by (+dx, +dy) pixels
    flow = two_frame_flow(img_t, img_tk)[0]
    inner = flow[8:-8, 8:-8].reshape(-1, 2)
    assert np.allclose(np.median(inner, axis=0), (dx, dy), atol=0.25)
    as_tensor = flow_channels(torch.from_numpy(img_t).permute(0, 3, 1, 2) / 127.5 - 1,
                              torch.from_numpy(img_tk).permute(0, 3, 1, 2) / 127.5 - 1)
    assert as_tensor.shape == (1, 2, size, size)
    assert torch.allclose(as_tensor[0].permute(1, 2, 0), torch.from_numpy(flow) / (FLOW_SCALE * size), atol=1e-5)


def test_auxiliary_head_regresses_actions_from_the_condition():
    torch.manual_seed(0)
    cfg = preset("tiny").model
    x, t, a, b, s = _inputs(3, 48)
    f = _flow(3, 48)
    net = MotionPolicyNet(cfg)
    pred, aux = net(x, t, a, b, s, with_aux=True, flow=f)
    assert pred.shape == aux.shape == (3, 8, 6)
    # The head learns: trained on the (fixed) condition of three windows, its x0 regression through forward()
    # reaches their actions.
    target = torch.rand(3, 8, 6, generator=torch.Generator().manual_seed(1)) * 2 - 1
    before = float(torch.nn.functional.mse_loss(aux.detach(), target))
    with torch.no_grad():
        cond = net.condition(a, b, s, f)
    optimiser = torch.optim.Adam(net.aux_head.parameters(), lr=1e-2)
    for _ in range(300):
        loss = torch.nn.functional.mse_loss(net.aux_head(cond).view(3, 8, 6), target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        _, aux = net(x, t, a, b, s, with_aux=True, flow=f)
    assert float(torch.nn.functional.mse_loss(aux, target)) < 0.05 * before
    cfg.aux_regression = False
    pred, aux = MotionPolicyNet(cfg)(x, t, a, b, s, with_aux=True, flow=f)
    assert aux is None and pred.shape == (3, 8, 6)
