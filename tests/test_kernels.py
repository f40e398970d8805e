"""The CPU engine's C++ kernels (agent/engine/csrc, loaded by agent/engine/kernels.py and
self-checked by agent/engine/checks.py) give the plain operators' numbers bit for bit, and without
them the same numbers come from the plain operators (agent/engine/ops.py)."""

import warnings

import pytest
import torch
import torch.nn.functional as F

from dqnrobot.agent.engine import checks, cpu, kernels, ops
from dqnrobot.agent.engine.checks import CHECKS

CL = torch.channels_last

pytestmark = pytest.mark.skipif(
    kernels.module() is None, reason="the C++ kernels could not be built on this machine"
)


def _torch_pool_relu(x: torch.Tensor) -> torch.Tensor:
    return torch.relu(F.max_pool2d(x, 2))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
@pytest.mark.parametrize("shape", [(32, 32, 23, 43), (32, 32, 4, 14), (3, 5, 7, 9), (1, 1, 2, 2)])
def test_pool_relu_forward_and_backward_match_aten_bit_for_bit(
    dtype: torch.dtype, shape: tuple[int, ...]
) -> None:
    g = torch.Generator().manual_seed(sum(shape))
    x = torch.randn(shape, generator=g)
    # Small integers in every other channel: ties inside windows (the first maximum must take the
    # gradient) and exact zeros (relu'(0) = 0).
    x[:, ::2] = torch.randint(-2, 3, x[:, ::2].shape, generator=g).float()
    x = x.to(dtype).contiguous(memory_format=CL)
    a = x.clone().requires_grad_(True)
    b = x.clone().requires_grad_(True)
    ya, yb = ops.pool_relu(a), _torch_pool_relu(b)
    assert ya.shape == yb.shape == (shape[0], shape[1], shape[2] // 2, shape[3] // 2)
    assert torch.equal(ya, yb)
    assert ya.is_contiguous(memory_format=CL)
    grad = torch.randn(ya.shape, generator=g).to(dtype).contiguous(memory_format=CL)
    ya.backward(grad)
    yb.backward(grad)
    assert torch.equal(a.grad, b.grad)
    assert (a.grad != 0).sum() > 0  # something flowed back


def test_pool_relu_passes_nan_on_like_aten() -> None:
    x = torch.tensor([[[[1.0, float("nan")], [3.0, -1.0]]]]).contiguous(memory_format=CL)
    assert torch.isnan(ops.pool_relu(x)).all() and torch.isnan(_torch_pool_relu(x)).all()


def test_pool_relu_without_grad_keeps_no_argmax() -> None:
    x = torch.randn(2, 4, 6, 6).contiguous(memory_format=CL)
    with torch.no_grad():
        y = ops.pool_relu(x)
    assert y.grad_fn is None and torch.equal(y, _torch_pool_relu(x))


def test_pool_relu_hands_other_layouts_to_aten() -> None:
    x = torch.randn(2, 4, 6, 6)  # NCHW: not the kernel's layout
    assert torch.equal(ops.pool_relu(x), _torch_pool_relu(x))
    assert ops.pool_relu(x.double()).dtype == torch.float64


def _first_conv_grads(use_kernel: bool, pixels: torch.Tensor) -> tuple[torch.Tensor, ...]:
    torch.manual_seed(0)
    w = (torch.randn(32, 2, 8, 8) * 0.05).contiguous(memory_format=CL).requires_grad_(True)
    b = (torch.randn(32) * 0.1).requires_grad_(True)
    x = (pixels.to(torch.bfloat16) * (1.0 / 255.0)).contiguous(memory_format=CL)
    wb, bb = w.to(torch.bfloat16), b.to(torch.bfloat16)
    y = ops.first_conv(x, wb, bb, pixels, 1.0 / 255.0) if use_kernel else F.conv2d(x, wb, bb)
    grad = torch.randn(y.shape, generator=torch.Generator().manual_seed(1)).to(torch.bfloat16)
    y.backward(grad.contiguous(memory_format=CL))
    return y.detach(), w.grad, b.grad


def test_first_conv_weight_gradient_over_unfolded_rows_is_the_same_bits() -> None:
    pixels = torch.randint(0, 256, (32, 2, 30, 50), dtype=torch.uint8)
    y_k, gw_k, gb_k = _first_conv_grads(True, pixels)
    y_r, gw_r, gb_r = _first_conv_grads(False, pixels)
    assert torch.equal(y_k, y_r)
    assert gw_k.shape == (32, 2, 8, 8) and gw_k.dtype == torch.float32
    assert torch.equal(gw_k, gw_r) and torch.equal(gb_k, gb_r)
    assert gw_k.abs().max() > 0


def test_unfold_rows_holds_the_scaled_pixels() -> None:
    pixels = torch.randint(0, 256, (3, 2, 5, 11), dtype=torch.uint8)
    rows = kernels.module().unfold_rows(pixels, kernels.pixel_table(1.0 / 255.0), 4)
    assert rows.shape == (3, 8, 5, 8) and rows.is_contiguous(memory_format=CL)
    scaled = pixels.to(torch.bfloat16) * (1.0 / 255.0)
    for c in range(2):
        for j in range(4):
            assert torch.equal(rows[:, c * 4 + j], scaled[:, c, :, j : j + 8])


def _network_run(net, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The bf16 network's Q-values of ``x`` and the fp32 weights' gradients of a weighted sum."""
    net.zero_grad()
    q = cpu.layers([p.to(torch.bfloat16) for p in net.parameters()], x)
    (q * torch.arange(1.0, 5.0)).sum().backward()
    return q.detach(), [p.grad.clone() for p in net.parameters()]


def test_without_kernels_the_network_gives_the_same_numbers(monkeypatch) -> None:
    from dqnrobot.agent.network import QNetwork

    torch.manual_seed(0)
    net = QNetwork().to(memory_format=CL)
    x = torch.randint(0, 256, (8, 2, 30, 50), dtype=torch.uint8)
    q_fast, grads_fast = _network_run(net, x)
    monkeypatch.setattr(kernels, "ENABLED", False)
    assert kernels.module() is None and not checks.ok("pool_relu")
    q_plain, grads_plain = _network_run(net, x)
    assert torch.equal(q_fast, q_plain)
    for a, b in zip(grads_fast, grads_plain, strict=True):
        assert torch.equal(a, b)


def test_a_failed_build_warns_once_and_falls_back(monkeypatch) -> None:
    import torch.utils.cpp_extension as ext

    def broken(**kwargs):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(ext, "load", broken)
    monkeypatch.setattr(kernels, "_module", None)
    monkeypatch.setattr(kernels, "_tried", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert kernels.module() is None
        assert kernels.module() is None  # tried once only
    assert len(caught) == 1 and "no compiler here" in str(caught[0].message)
    x = torch.randn(2, 3, 4, 4).contiguous(memory_format=CL)
    assert torch.equal(ops.pool_relu(x), _torch_pool_relu(x))


def test_scale_pixels_is_the_three_operator_conversion() -> None:
    pixels = torch.randint(0, 256, (4, 2, 30, 50), dtype=torch.uint8)
    pixels[0, 0, 0, :3] = torch.tensor([0, 255, 128], dtype=torch.uint8)
    got = ops.scale_pixels(pixels, 1.0 / 255.0)
    want = (pixels.to(torch.bfloat16) * (1.0 / 255.0)).contiguous(memory_format=CL)
    assert torch.equal(got, want) and got.stride() == want.stride()
    assert got[0, 0, 0, 1].item() == 1.0


def test_pips_ninja_is_found_without_an_activated_venv(monkeypatch) -> None:
    import os
    import shutil

    import ninja

    monkeypatch.setattr(shutil, "which", lambda name: None)  # no ninja on PATH
    monkeypatch.setenv("PATH", "/nowhere")
    kernels._ensure_ninja_on_path()
    assert os.environ["PATH"].split(os.pathsep)[0] == ninja.BIN_DIR
    assert os.path.isfile(os.path.join(ninja.BIN_DIR, "ninja"))


# ---------------------------------------------------------------------------- first layer (AMX)
amx_only = pytest.mark.skipif(
    not checks.ok("first_layer_amx", "second_layer_amx", "linear_amx"),
    reason="no AMX-BF16 here (or an AMX kernel failed its check)",
)


def _first_layer(
    pixels: torch.Tensor, w: torch.Tensor, b: torch.Tensor, amx: bool, monkeypatch, grad_scale=0.01
):
    """first_layer's output and its weight and bias gradients, with or without the AMX kernels."""
    monkeypatch.setattr(checks, "AMX_ENABLED", amx)
    w = w.clone().requires_grad_(True)
    b = b.clone().requires_grad_(True)
    y = ops.first_layer(pixels, w.to(torch.bfloat16), b.to(torch.bfloat16), 1.0 / 255.0)
    grad = torch.randn(y.shape, generator=torch.Generator().manual_seed(2)) * grad_scale
    y.backward(grad.to(torch.bfloat16).contiguous(memory_format=CL))
    return y.detach(), w.grad, b.grad


@amx_only
@pytest.mark.parametrize("batch", [1, 7, 32, 128])
@pytest.mark.parametrize("weight_scale, grad_scale", [(1.0, 0.01), (10.0, 300.0)])
def test_first_layer_in_one_amx_pass_is_the_same_bits(
    batch: int, weight_scale: float, grad_scale: float, monkeypatch
) -> None:
    from dqnrobot.agent.network import QNetwork

    torch.manual_seed(batch)
    conv1 = QNetwork().to(memory_format=CL).features[0]
    w, b = conv1.weight.detach() * weight_scale, conv1.bias.detach() * weight_scale
    g = torch.Generator().manual_seed(batch)
    pixels = torch.randint(0, 256, (batch, 2, 30, 50), dtype=torch.uint8, generator=g)
    pixels[0, 0, :8].view(-1)[:256] = torch.arange(256, dtype=torch.uint8)  # every pixel value
    y_amx, gw_amx, gb_amx = _first_layer(pixels, w, b, True, monkeypatch, grad_scale)
    y_ref, gw_ref, gb_ref = _first_layer(pixels, w, b, False, monkeypatch, grad_scale)
    assert y_amx.shape == (batch, 32, 11, 21) and y_amx.is_contiguous(memory_format=CL)
    assert torch.equal(y_amx.view(torch.int16), y_ref.view(torch.int16))  # the bits, -0 too
    assert torch.equal(gw_amx, gw_ref) and torch.equal(gb_amx, gb_ref)
    assert (y_amx > 0).float().mean() > 0.2 and gw_amx.abs().max() > 0


@amx_only
def test_first_layer_in_one_amx_pass_follows_the_nan_rules(monkeypatch) -> None:
    w = torch.randn(32, 2, 8, 8, generator=torch.Generator().manual_seed(3)) * 0.05
    w[3, 1, 2, 5], w[7, 0, 0, 0] = float("inf"), float("nan")
    b = torch.zeros(32)
    pixels = torch.randint(0, 256, (4, 2, 30, 50), dtype=torch.uint8)
    with torch.no_grad():
        monkeypatch.setattr(checks, "AMX_ENABLED", True)
        got = ops.first_layer(pixels, w.to(torch.bfloat16), b.to(torch.bfloat16), 1 / 255)
        monkeypatch.setattr(checks, "AMX_ENABLED", False)
        want = ops.first_layer(pixels, w.to(torch.bfloat16), b.to(torch.bfloat16), 1 / 255)
    assert got.grad_fn is None
    nan = want.isnan()
    assert nan[:, 7].all() and torch.equal(got.isnan(), nan)  # NaN payloads may differ
    assert torch.equal(got[~nan], want[~nan]) and got[:, 3].isinf().any()


def test_first_layer_of_other_shapes_is_first_conv_and_pool_relu() -> None:
    pixels = torch.randint(0, 256, (2, 2, 20, 40), dtype=torch.uint8)  # not the kernel's geometry
    w = (torch.randn(32, 2, 8, 8) * 0.05).to(torch.bfloat16)
    b = torch.zeros(32, dtype=torch.bfloat16)
    x = (pixels.to(torch.bfloat16) * (1 / 255)).contiguous(memory_format=CL)
    want = _torch_pool_relu(F.conv2d(x, w, b))
    assert torch.equal(ops.first_layer(pixels, w, b, 1 / 255), want)


def _second_conv(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, grad: torch.Tensor, amx: bool
) -> tuple[torch.Tensor, ...]:
    """The second conv's input, weight and bias gradients: the AMX kernels', or autograd's."""
    if amx:
        ext = kernels.module()
        return (ext.second_conv_input_grad(grad, w), *ext.second_conv_weight_grad(x, grad))
    x, w, b = (t.clone().requires_grad_(True) for t in (x, w, b))
    F.conv2d(x, w, b).backward(grad)
    return x.grad, w.grad, b.grad


@amx_only
@pytest.mark.parametrize("batch", [1, 7, 32, 128])
@pytest.mark.parametrize("sparse", [True, False])
def test_second_conv_input_gradient_on_amx_is_the_same_bits(
    batch: int, sparse: bool, monkeypatch
) -> None:
    from dqnrobot.agent.network import QNetwork

    torch.manual_seed(batch)
    conv2 = QNetwork().to(memory_format=CL).features[3]
    w = conv2.weight.detach().to(torch.bfloat16)
    b = conv2.bias.detach().to(torch.bfloat16)
    g = torch.Generator().manual_seed(batch + 1)
    # the first layer's output: non-negative, about half zeros
    x = torch.relu(torch.randn(batch, 32, 11, 21, generator=g)).to(torch.bfloat16)
    grad = torch.randn(batch, 32, 4, 14, generator=g) * 0.01
    if sparse:  # as after a 2x2 max-pool + ReLU backward: one value per window at most
        grad = grad * (torch.rand(grad.shape, generator=g) < 0.2)
    x = x.contiguous(memory_format=CL)
    grad = grad.to(torch.bfloat16).contiguous(memory_format=CL)
    got = _second_conv(x, w, b, grad, True)
    want = _second_conv(x, w, b, grad, False)
    for a, c in zip(got, want, strict=True):
        assert a.dtype == c.dtype and torch.equal(a.view(torch.int16), c.view(torch.int16))
    assert got[0].is_contiguous(memory_format=CL) and got[0].abs().max() > 0


@amx_only
def test_the_network_with_and_without_amx_gives_the_same_numbers(monkeypatch) -> None:
    from dqnrobot.agent.network import QNetwork

    torch.manual_seed(4)
    net = QNetwork().to(memory_format=CL)
    x = torch.randint(0, 256, (32, 2, 30, 50), dtype=torch.uint8)
    runs = []
    for amx in (True, False):
        monkeypatch.setattr(checks, "AMX_ENABLED", amx)
        runs.append(_network_run(net, x))
    (q_amx, g_amx), (q_ref, g_ref) = runs
    assert torch.equal(q_amx, q_ref)
    for a, b in zip(g_amx, g_ref, strict=True):
        assert torch.equal(a, b)


# ---------------------------------------------------------------------------- RMSProp
rmsprop_only = pytest.mark.skipif(
    not checks.ok("rmsprop", "rmsprop_bf16_grads"),
    reason="the one-pass RMSProp is not used here (no MKL sqrt, or it failed its check)",
)


@rmsprop_only
@pytest.mark.parametrize("by_hand", [True, False])
def test_one_pass_rmsprop_is_torchs_step_bit_for_bit(monkeypatch, by_hand: bool) -> None:
    from dqnrobot.agent.learner import DQNLearner
    from dqnrobot.bench.yardstick import random_memory
    from dqnrobot.config import load_config

    monkeypatch.setattr(cpu, "BY_HAND", by_hand)
    memory = random_memory(400, 400)
    batches = [memory.sample(32) for _ in range(60)]
    passed = checks.check_results()
    runs = []
    for one_pass in (True, False):  # False: optimizer.step() itself
        off = {"rmsprop": "off", "rmsprop_bf16_grads": "off"}
        monkeypatch.setattr(checks, "_results", passed if one_pass else {**passed, **off})
        learner = DQNLearner(load_config("method-d"), seed=0)
        losses = [learner.update(b) for b in batches]
        engine = learner.engine
        state = engine.optimizer.state[engine.flat.data]
        runs.append((losses, engine.flat.data.clone(), state["square_avg"].clone(), state["step"]))
    (l1, p1, s1, n1), (l2, p2, s2, n2) = runs
    assert l1 == l2 and torch.equal(p1, p2) and torch.equal(s1, s2)
    assert float(n1) == float(n2) == 60.0  # the step count a checkpoint keeps moves on too


@amx_only
@pytest.mark.parametrize("batch", [1, 7, 32, 128])
@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_second_layer_in_one_amx_pass_is_the_same_bits(
    batch: int, scale: float, monkeypatch
) -> None:
    from dqnrobot.agent.network import QNetwork

    torch.manual_seed(batch)
    conv2 = QNetwork().to(memory_format=CL).features[3]
    w = (conv2.weight.detach() * scale).to(torch.bfloat16)
    b = (conv2.bias.detach() * scale).to(torch.bfloat16)
    g = torch.Generator().manual_seed(batch + 2)
    x = torch.relu(torch.randn(batch, 32, 11, 21, generator=g)).to(torch.bfloat16)
    x = x.contiguous(memory_format=CL)
    grad = (torch.randn(batch, 32, 2, 7, generator=g) * 0.01).to(torch.bfloat16)
    runs = []
    for amx in (True, False):
        monkeypatch.setattr(checks, "AMX_ENABLED", amx)
        xs, ws, bs = (t.clone().requires_grad_(True) for t in (x, w, b))
        y = ops.second_layer(xs, ws, bs)
        y.backward(grad.contiguous(memory_format=CL))
        with torch.no_grad():
            y_no_grad = ops.second_layer(x, w, b)
        runs.append((y.detach(), y_no_grad, xs.grad, ws.grad, bs.grad))
    for a, c in zip(*runs, strict=True):
        assert a.shape == c.shape and torch.equal(a.view(torch.int16), c.view(torch.int16))
    assert runs[0][0].shape == (batch, 32, 2, 7) and (runs[0][0] > 0).any()


# ---------------------------------------------------------------------------- linear layers
def _mixed_bf16(shape: tuple[int, ...], g: torch.Generator, sparse: bool = False) -> torch.Tensor:
    """bf16 values of mixed magnitudes per row and column (1e-6 .. 1e6), signs, 10 % exact zeros;
    ``sparse``: a ReLU output's look (no negatives, 30 % of rows mostly zero)."""
    x = torch.randn(shape, generator=g)
    rows = torch.randint(-3, 4, (shape[0], 1), generator=g).float()
    cols = torch.randint(-3, 4, (1, shape[1]), generator=g).float()
    x = x * 10 ** (rows + cols)
    x[torch.rand(shape, generator=g) < 0.1] = 0
    if sparse:
        x = x.clamp(min=0)
        mostly_zero = torch.rand(shape[0], generator=g) < 0.3
        x[(torch.rand(shape, generator=g) < 0.8) & mostly_zero[:, None]] = 0
    return x.to(torch.bfloat16)


def _same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and torch.equal(a.view(torch.int16), b.view(torch.int16))


@amx_only
@pytest.mark.parametrize(
    ("m", "k", "n"),
    [(32, 448, 256), (1, 448, 256), (7, 448, 256), (128, 448, 256), (32, 256, 4), (1, 256, 4)]
    + [(128, 256, 4), (5, 37, 19), (33, 7, 3)],
)
def test_linear_forward_on_amx_is_addmm_bit_for_bit(m: int, k: int, n: int) -> None:
    ext = kernels.module()
    for seed in range(4):
        g = torch.Generator().manual_seed(seed)
        x, w = _mixed_bf16((m, k), g, sparse=seed % 2 == 1), _mixed_bf16((n, k), g)
        bias = (torch.randn(n, generator=g) * 10.0 ** torch.randint(-3, 4, (n,), generator=g)).to(
            torch.bfloat16
        )
        assert _same_bits(ext.linear_fwd(x, w, bias), torch.addmm(bias, x, w.t()))


@amx_only
@pytest.mark.parametrize(
    ("m", "n", "k"),
    [(32, 4, 256), (32, 256, 448), (1, 256, 448), (7, 4, 256), (128, 256, 448), (33, 5, 17)],
)
def test_linear_gradients_on_amx_are_mm_bit_for_bit(m: int, n: int, k: int) -> None:
    ext = kernels.module()
    for seed in range(4):
        g = torch.Generator().manual_seed(seed)
        grad = _mixed_bf16((m, n), g, sparse=seed % 2 == 1)
        x, w = _mixed_bf16((m, k), g), _mixed_bf16((n, k), g)
        assert _same_bits(ext.mm_tn(grad, x), grad.t().mm(x))  # the weight gradient
        assert _same_bits(ext.mm_nn(grad, w), grad.mm(w))  # the input gradient


# ---------------------------------------------------------------------------- fp32 pooled layers
def _pooled_case(batch: int, channels: int, side: tuple[int, int], seed: int) -> tuple:
    """A layer's float32 input, weights, bias, pooled gradient and argmax, with ties and cut
    windows (integer-valued inputs in every other channel, a negative bias on some filters)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand((batch, channels, *side), generator=g)
    x[:, ::2] = torch.randint(0, 3, x[:, ::2].shape, generator=g).float()
    x = x.contiguous(memory_format=CL)
    w = (torch.randn(32, channels, 8, 8, generator=g) * 0.05).contiguous(memory_format=CL)
    b = torch.randn(32, generator=g) * 0.1
    b[:4] = -1e3  # these filters' maxima never pass the ReLU: no gradient
    pooled, argmax = kernels.module().pool_relu_fwd(F.conv2d(x, w, b), True)
    grad = torch.randn(pooled.shape, generator=g).contiguous(memory_format=CL)
    return x, w, b, grad, argmax


@pytest.mark.parametrize(
    "batch, channels, side",
    [(32, 2, (30, 50)), (1, 2, (30, 50)), (7, 32, (11, 21)), (32, 32, (11, 21)), (3, 5, (12, 17))],
)
def test_pooled_conv_grads_lie_within_float32_rounding_of_the_exact_sums(
    batch: int, channels: int, side: tuple[int, int]
) -> None:
    x, w, b, grad, argmax = _pooled_case(batch, channels, side, seed=batch + channels)
    gx, gw, gb = kernels.module().pooled_conv_grads(x, w, grad, argmax, True)
    assert gx.is_contiguous(memory_format=CL) and gw.is_contiguous(memory_format=CL)
    assert checks.pooled_grads_outside_bound(x, w, grad, argmax, (gx, gw, gb)) == []
    assert (gw.abs().sum() > 0) and bool((gb[:4] == 0).all())  # the cut filters got nothing
    # and the same bits every time (a fixed order of the sums)
    again = kernels.module().pooled_conv_grads(x, w, grad, argmax, True)
    assert all(torch.equal(a, b) for a, b in zip((gx, gw, gb), again, strict=True))


@pytest.mark.parametrize("fault", ["dropped window", "wrong position"])
def test_the_rounding_bound_catches_a_faulty_kernel(fault: str) -> None:
    x, w, _, grad, argmax = _pooled_case(32, 2, (30, 50), seed=5)
    # the windows of one filter that passed, as (b, oh, ow, o) indices into the argmax
    passed = (argmax[..., 8] < 4).nonzero()
    assert len(passed) > 100
    wrong = argmax.clone()
    if fault == "dropped window":  # the largest of one filter's gradients is left out
        b, oh, ow = passed[grad[passed[:, 0], 8, passed[:, 1], passed[:, 2]].abs().argmax()]
        wrong[b, oh, ow, 8] = 4
    else:  # every window of one filter takes its gradient one pixel to the right
        for b, oh, ow in passed:
            wrong[b, oh, ow, 8] = wrong[b, oh, ow, 8] ^ 1
    _, gw, gb = kernels.module().pooled_conv_grads(x, w, grad, wrong, False)
    outside = checks.pooled_grads_outside_bound(x, w, grad, argmax, (None, gw, gb))
    expected = ["weight_grad", "bias_grad"] if fault == "dropped window" else ["weight_grad"]
    assert outside == expected


@pytest.mark.parametrize("requires_input_grad", [False, True])
def test_the_fp32_layers_forward_is_the_operators_and_backward_their_gradients(
    requires_input_grad: bool,
) -> None:
    x, w, b, grad, _ = _pooled_case(7, 32, (11, 21), seed=9)
    leaves = [t.clone().requires_grad_(True) for t in (x, w, b)]
    refs = [t.clone().requires_grad_(True) for t in (x, w, b)]
    leaves[0].requires_grad_(requires_input_grad)
    y = ops.pooled_conv_layer(*leaves)
    assert y.grad_fn is not None and "PooledConvLayer" in type(y.grad_fn).__name__
    y_ref = _torch_pool_relu(F.conv2d(*refs))
    assert torch.equal(y, y_ref)  # the forward: the operators' bits
    y.backward(grad)
    y_ref.backward(grad)
    for mine, ref in zip(leaves, refs, strict=True):
        if not mine.requires_grad:
            assert mine.grad is None
            continue
        # another order of the same sums: float32's rounding apart, far below the gradients
        assert torch.allclose(mine.grad, ref.grad, rtol=0, atol=1e-5 * ref.grad.abs().max())
    with torch.no_grad():
        assert torch.equal(ops.pooled_conv_layer(x, w, b), y_ref.detach())


# ---------------------------------------------------------------------------- self-checks
def test_every_kernel_passes_its_self_check_or_says_why_not() -> None:
    results = checks.run_checks(warn=False)
    assert set(results) == set(CHECKS)
    for name, outcome in results.items():
        assert outcome == "ok" or outcome.startswith(("no AMX", "this torch has no")), name


def test_a_kernel_that_differs_is_named_once_and_left_out(monkeypatch) -> None:
    monkeypatch.setitem(CHECKS, "pool_relu", lambda: "forward differ")
    monkeypatch.setattr(checks, "_warned", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        results = checks.run_checks()
    assert results["pool_relu"] == "forward differ"
    lines = [str(w.message) for w in caught if "pool_relu" in str(w.message)]
    assert len(lines) == 1 and "using the operators" in lines[0]
    monkeypatch.setattr(checks, "_results", results)
    assert not checks.ok("pool_relu")
    x = torch.randn(2, 3, 4, 4).contiguous(memory_format=CL)
    assert torch.equal(ops.pool_relu(x), _torch_pool_relu(x))


def test_a_differing_kernel_is_named_only_when_a_caller_asks_for_it(monkeypatch) -> None:
    # the bf16 engine's first_conv differs on a CPU that emulates bf16: an fp32 run, which asks
    # only for the fp32 kernels, must not warn about it; asking for it warns once, then not again
    monkeypatch.setattr(checks, "_warned", set())
    results = checks.run_checks(warn=False)
    results["first_conv"] = "weight_grad differ"
    monkeypatch.setattr(checks, "_results", results)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checks.ok("scale_pixels")
        assert not [w for w in caught if "first_conv" in str(w.message)]
        assert not checks.ok("first_conv")
        assert not checks.ok("first_conv", "scale_pixels")
    lines = [str(w.message) for w in caught if "first_conv" in str(w.message)]
    assert lines == [
        "fast-path kernel first_conv differs from the PyTorch operators here "
        "(weight_grad differ); using the operators"
    ]


def test_a_later_process_reuses_the_saved_outcomes_only_under_the_same_key(
    monkeypatch, tmp_path
) -> None:
    import shutil

    from dqnrobot.agent.engine import check_cache

    binary = tmp_path / "kernels.so"  # a copy: the machine's own saved outcomes stay untouched
    shutil.copyfile(kernels.binary(), binary)
    monkeypatch.setattr(kernels, "binary", lambda: binary)
    monkeypatch.setattr(checks, "_results", None)
    first = checks.check_results()  # nothing saved yet: the checks run, and are kept
    saved = list(tmp_path.glob("checks-*.json"))
    assert len(saved) == 1 and first["pool_relu"] == "ok"
    # a saved verdict is what a later process reads instead of running the checks
    saved[0].write_text(saved[0].read_text().replace('"pool_relu": "ok"', '"pool_relu": "seen"'))
    monkeypatch.setattr(checks, "_results", None)
    monkeypatch.setattr(checks, "run_checks", lambda warn=True: pytest.fail("ran again"))
    assert checks.check_results()["pool_relu"] == "seen"
    # another environment, thread count or binary is another key: the checks run again
    ran = []
    monkeypatch.setattr(checks, "run_checks", lambda warn=True: ran.append(1) or dict(first))
    for change in (
        lambda: monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2"),
        lambda: torch.set_num_threads(torch.get_num_threads() + 1),
        lambda: binary.write_bytes(binary.read_bytes() + b"\0"),
    ):
        before = check_cache.cache_key(binary)
        try:
            change()
            assert check_cache.cache_key(binary) != before
            monkeypatch.setattr(checks, "_results", None)
            assert checks.check_results()["pool_relu"] == "ok"
        finally:
            torch.set_num_threads(1)
    assert len(ran) == 3
    # switched off: nothing read, nothing written
    monkeypatch.setenv("DQNROBOT_CHECK_CACHE", "0")
    assert check_cache.saved_path(binary) is None
    for p in tmp_path.glob("checks-*.json"):
        p.unlink()
    check_cache.save(check_cache.saved_path(binary), first)
    assert not list(tmp_path.glob("checks-*.json"))


def test_the_build_name_carries_the_torch_version_and_its_place(monkeypatch) -> None:
    import re

    name = kernels.build_name()
    assert re.sub(r"\W", "_", torch.__version__) in name
    assert kernels.build_name() == name  # the same installation: the same build folder
    # another venv's torch of the same version builds in a folder of its own
    monkeypatch.setattr(torch, "__file__", "/elsewhere/site-packages/torch/__init__.py")
    other = kernels.build_name()
    assert other != name and other.rsplit("_", 1)[0] == name.rsplit("_", 1)[0]


# ---------------------------------------------------------------------------- build lock
def test_a_build_lock_left_by_a_killed_process_does_not_hang_the_next(tmp_path) -> None:
    """torch's own baton is a file that a SIGKILL leaves behind (then every later build check
    waits for it forever); loading the kernels installs one on flock, which dies with its
    process."""
    import signal
    import subprocess
    import sys

    import torch.utils.cpp_extension as cpp_extension

    assert kernels.module() is not None  # loading took the guard
    assert cpp_extension.FileBaton is kernels._FlockBaton
    kernels.guard_build_lock()  # again: idempotent
    assert cpp_extension.FileBaton is kernels._FlockBaton
    lock = tmp_path / "lock"
    code = (
        "import sys, time; from dqnrobot.agent.engine.kernels import _FlockBaton; "
        f"assert _FlockBaton({str(lock)!r}).try_acquire(); print('held', flush=True); "
        "time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    assert lock.is_file()  # what torch's own baton waits on
    assert not kernels._FlockBaton(str(lock)).try_acquire()  # held by a live process: wait
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert lock.is_file()  # left behind, as by torch's baton
    kernels._FlockBaton(str(lock)).wait()  # returns: the holder is dead
    baton = kernels._FlockBaton(str(lock))
    assert baton.try_acquire()
    baton.release()
    assert not lock.exists()
