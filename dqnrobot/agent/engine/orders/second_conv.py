"""The second conv's families (second_conv_amx.cpp): its forward, its input gradient, and its
weight and bias gradients."""

from __future__ import annotations

import time
from collections.abc import Hashable

import numpy as np
import torch

from dqnrobot.agent.engine.orders.arithmetic import evaluate, running, tiles
from dqnrobot.agent.engine.orders.search import (
    BATCH,
    FamilyResult,
    Probe,
    as_fp32,
    bias_search,
    conv_forward,
    run_operator,
    search,
    taps,
)


def conv2_forward(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's forward (``second_layer_fwd``): ``F.conv2d`` of a ReLU'd 32 x 11 x 21
    input with 32 @ 8x8 weights and a bias; K = 2,048 = (32 channels, 8 x 8 taps).

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = Probe(torch.Generator().manual_seed(seed + 2))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))
    w, b = p.bf16((32, 32, 8, 8), 0.02, cl=True), p.bf16((32,), 0.1)
    want, impls, term, B = conv_forward(x, w, b)
    shape = tuple(want.shape)
    yxc, xyc, cyx = taps(32, "yxc"), taps(32, "xyc"), taps(32, "cyx")
    plans = [
        ("taps (ky, kx) ascending, ky outer, a tap's 32 channels in one tile op, bias last", True,
         lambda: evaluate(tiles(yxc, 32), term, shape) + B),
        ("kx outer", False, lambda: evaluate(tiles(xyc, 32), term, shape) + B),
        ("two tile ops of 16 channels", False, lambda: evaluate(tiles(yxc, 16), term, shape) + B),
        ("bias first", False, lambda: evaluate(tiles(yxc, 32), term, shape, start=B)),
        ("(c, ky, kx), 32 per tile op", False, lambda: evaluate(tiles(cyx, 32), term, shape) + B),
    ]  # fmt: skip
    return search("conv2 forward", "second_layer_fwd", "F.conv2d", want, impls, plans, t0=t0)


def conv2_input_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's input gradient (``second_conv_input_grad``):
    ``aten.convolution_backward`` (input only), which oneDNN runs as a forward conv of the
    7-padded output gradient with the flipped kernel; K = 2,048 = (32 output channels, 8 x 8
    taps).

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = Probe(torch.Generator().manual_seed(seed + 3))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))  # only its shape is read
    w = p.bf16((32, 32, 8, 8), 0.02, cl=True)
    grad = p.bf16((batch, 32, 4, 14), 0.01, cl=True)
    want, impls = run_operator(
        lambda: torch.ops.aten.convolution_backward(
            grad, x, w, None, [1, 1], [0, 0], [1, 1], False, [0, 0], 1, [True, False, False]
        )[0]
    )
    Gp = np.pad(as_fp32(grad), ((0, 0), (0, 0), (7, 7), (7, 7)))  # (B, O, 18, 28)
    W = as_fp32(w)
    shape = tuple(want.shape)

    def term(k: tuple[int, int, int]) -> np.ndarray:
        o, ky, kx = k
        return (
            Gp[:, None, o, 7 - ky : 18 - ky, 7 - kx : 28 - kx] * W[None, o, :, ky, kx, None, None]
        )

    def taps(ky_desc: bool, kx_desc: bool, kx_outer: bool = False) -> list[Hashable]:
        ys = range(7, -1, -1) if ky_desc else range(8)
        xs = range(7, -1, -1) if kx_desc else range(8)
        if kx_outer:
            return [(o, ky, kx) for kx in xs for ky in ys for o in range(32)]
        return [(o, ky, kx) for ky in ys for kx in xs for o in range(32)]

    plans = [
        ("taps (ky, kx) both descending, ky outer, a tap's 32 channels in one tile op", True,
         lambda: evaluate(tiles(taps(True, True), 32), term, shape)),
        ("taps ascending", False, lambda: evaluate(tiles(taps(False, False), 32), term, shape)),
        ("ky descending, kx ascending", False,
         lambda: evaluate(tiles(taps(True, False), 32), term, shape)),
        ("kx outer", False, lambda: evaluate(tiles(taps(True, True, True), 32), term, shape)),
        ("two tile ops of 16 channels", False,
         lambda: evaluate(tiles(taps(True, True), 16), term, shape)),
    ]  # fmt: skip
    return search(
        "conv2 input gradient", "second_conv_input_grad", "aten.convolution_backward (input)",
        want, impls, plans, t0=t0,
    )  # fmt: skip


def _conv2_backward_probe(
    batch: int, seed: int, kind: str = "dense"
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, list[str]]:
    """The second conv's weight and bias gradients (``aten.convolution_backward``) for an
    output gradient of ``kind`` (``Probe.grad``), and the operands in the layout the plans
    read."""
    p = Probe(torch.Generator().manual_seed(seed + 4))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))
    w = p.bf16((32, 32, 8, 8), 0.02, cl=True)  # only its shape is read
    grad = p.grad((batch, 32, 4, 14), 0.01, kind)
    (gw, gb), impls = run_operator(
        lambda: torch.ops.aten.convolution_backward(
            grad, x, w, [32], [1, 1], [0, 0], [1, 1], False, [0, 0], 1, [False, True, True]
        )[1:]
    )
    G = np.ascontiguousarray(as_fp32(grad).transpose(0, 2, 3, 1))  # [b, oh, ow, o]
    return G, as_fp32(x), gw, gb, impls


def conv2_weight_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's weight gradient (``second_conv_weight_grad``):
    ``dW[o, c, kh, kw] = sum over (image, row, column) of dY[o, oh, ow] * x[c, oh + kh, ow + kw]``,
    K = batch x 4 x 14.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, X, want, _, impls = _conv2_backward_probe(batch, seed)
    shape = (32, 32, 8, 8)

    def term(k: tuple[int, int, int]) -> np.ndarray:
        b, oh, ow = k
        return G[b, oh, ow][:, None, None, None] * X[b, None, :, oh : oh + 8, ow : ow + 8]

    nb = len(G)
    row = {(b, oh): [(b, oh, ow) for ow in range(14)] for b in range(nb) for oh in range(4)}
    carried = [s for b in range(nb) for oh in range(4) for s in tiles(row[b, oh], 14)]
    per_image = [("part", [s for oh in range(4) for s in tiles(row[b, oh], 14)]) for b in range(nb)]
    flat_image = [s for b in range(nb) for s in tiles(sum((row[b, oh] for oh in range(4)), []), 32)]
    plans = [
        ("accumulators carried across images, per (image, row) one tile op of 7 column pairs",
         True, lambda: evaluate(carried, term, shape)),
        ("zero then added per image", False, lambda: evaluate(per_image, term, shape)),
        ("an image's 56 positions in tile ops of 16 pairs", False,
         lambda: evaluate(flat_image, term, shape)),
        ("one running sum (image, row, column)", False,
         lambda: evaluate(running(sum(row.values(), [])), term, shape)),
    ]  # fmt: skip
    return search(
        "conv2 weight gradient", "second_conv_weight_grad", "aten.convolution_backward (weight)",
        want, impls, plans, t0=t0,
    )  # fmt: skip


def conv2_bias_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's bias gradient (``second_conv_weight_grad``): ``db[o] = sum over (image,
    row, column) of dY[o, oh, ow]``, K = batch x 4 x 14; oneDNN computes it with the weight
    gradient.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, _, _, want, impls = _conv2_backward_probe(batch, seed, "cancelling")
    Gp, _, _, want_pooled, _ = _conv2_backward_probe(batch, seed, "pooled")
    return bias_search(
        "conv2 bias gradient", "second_conv_weight_grad", (G, want), (Gp, want_pooled), impls, t0
    )
