"""The first conv's families (first_layer_amx.cpp): its forward over the scaled uint8 frames,
and its weight and bias gradients over the row-unfolded input."""

from __future__ import annotations

import time
from collections.abc import Hashable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from dqnrobot.agent.engine.kernels import SCALE
from dqnrobot.agent.engine.orders.arithmetic import Step, evaluate, mismatches, running, tiles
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

_CL = torch.channels_last


def conv1_forward(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's forward (``first_layer_fwd``): ``F.conv2d`` of the scaled uint8 frames,
    2 x 30 x 50, with 32 @ 8x8 weights and a bias; K = 128 = (2 channels, 8 x 8 taps).

    Args:
        batch: probe images (the outputs that differ are rare, ~1e-5: keep the paper's 32).
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = Probe(torch.Generator().manual_seed(seed))
    x = (p.pixels(batch).to(torch.bfloat16) * SCALE).contiguous(memory_format=_CL)
    w, b = p.bf16((32, 2, 8, 8), 0.05, cl=True), p.bf16((32,), 0.1)
    want, impls, term, B = conv_forward(x, w, b)
    shape = tuple(want.shape)
    yxc, cyx = taps(2, "yxc"), taps(2, "cyx")
    plans = [
        ("(ky, kx, c), 16 per tile op, bias last", True,
         lambda: evaluate(tiles(yxc, 16), term, shape) + B),
        ("(ky, kx, c), 32 per tile op", False, lambda: evaluate(tiles(yxc, 32), term, shape) + B),
        ("bias first", False, lambda: evaluate(tiles(yxc, 16), term, shape, start=B)),
        ("(c, ky, kx), 16 per tile op", False, lambda: evaluate(tiles(cyx, 16), term, shape) + B),
        ("one running sum (ky, kx, c)", False, lambda: evaluate(running(yxc), term, shape) + B),
    ]  # fmt: skip
    return search("conv1 forward", "first_layer_fwd", "F.conv2d", want, impls, plans, t0=t0)


def _conv1_backward_probe(
    batch: int, seed: int, kind: str = "dense"
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, list[str], str]:
    """The first conv's weight and bias gradients as ``kernels.first_conv_weight_grad`` takes them
    (``aten.convolution_backward`` of the 8x1 conv over the 16 row-unfolded channels), for an
    output gradient of ``kind`` (``Probe.grad``), and the operands in the layout the plans
    read."""
    p = Probe(torch.Generator().manual_seed(seed + 1))
    x = (p.pixels(batch).to(torch.bfloat16) * SCALE).contiguous(memory_format=_CL)
    grad = p.grad((batch, 32, 23, 43), 0.01, kind)
    # rows[b, c * 8 + j, y, x] = x[b, c, y, x + j] (what the unfold_rows kernel writes)
    rows = torch.stack([x[:, :, :, j : j + 43] for j in range(8)], dim=2)
    rows = rows.reshape(batch, 16, 30, 43).contiguous(memory_format=_CL)
    shape_only = torch.empty((32, 16, 8, 1), dtype=torch.bfloat16, memory_format=_CL)

    def unfolded_grads() -> tuple[torch.Tensor, torch.Tensor]:
        _, gw, gb = torch.ops.aten.convolution_backward(
            grad, rows, shape_only, [32], [1, 1], [0, 0], [1, 1], False, [0, 0], 1,
            [False, True, True],
        )  # fmt: skip
        return gw, gb

    def direct_grad() -> torch.Tensor:
        # The 8x8 conv's own weight gradient, which the kernels' self-check compares with
        w8 = torch.zeros((32, 2, 8, 8), dtype=torch.bfloat16).contiguous(memory_format=_CL)
        with torch.enable_grad():
            w8.requires_grad_(True)
            F.conv2d(x, w8, None).backward(grad)
        assert w8.grad is not None  # backward() above filled it
        return w8.grad

    (gw, gb), impls = run_operator(unfolded_grads)
    gw8, _ = run_operator(direct_grad)
    unfolded = gw.reshape(32, 2, 8, 8).permute(0, 1, 3, 2)  # (o, c, j, kh) -> (o, c, kh, kw)
    differ = mismatches(gw8, as_fp32(unfolded))
    note = (
        "the 8x8 conv's own weight gradient (another oneDNN kernel) has the same bits"
        if differ == 0
        else f"the 8x8 conv's own weight gradient (another oneDNN kernel) differs from it in "
        f"{differ} weights"
    )
    G = np.ascontiguousarray(as_fp32(grad).transpose(0, 2, 3, 1))  # [b, oh, ow, o]
    R = np.ascontiguousarray(as_fp32(rows).transpose(0, 3, 1, 2))  # [b, ow, m, y]
    return G, R, gw[..., 0], gb, impls, note


def conv1_weight_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's weight gradient (``first_layer_wgrad``), over the row-unfolded input:
    ``dW[o, m, kh] = sum over (image, row oh, column ow) of dY[o, oh, ow] * rows[m, oh + kh, ow]``,
    K = batch x 23 x 43.

    Args:
        batch: probe images (oneDNN's order depends on it: keep the paper's 32).
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, R, want, _, impls, note = _conv1_backward_probe(batch, seed)
    shape = (32, 16, 8)

    def term(k: tuple[int, int, int]) -> np.ndarray:
        b, oh, ow = k
        return G[b, oh, ow][:, None, None] * R[b, ow, None, :, oh : oh + 8]

    def cols(b: int, oh: int, split: Sequence[int]) -> list[Step]:
        # the 43 columns padded to 44, in pairs, ``split`` pairs per tile op
        ids: list[Hashable | None] = [(b, oh, ow) for ow in range(43)] + [None]
        steps, i = [], 0
        for pairs in split:
            steps += tiles(ids[i : i + 2 * pairs], 2 * pairs)
            i += 2 * pairs
        return steps

    def carried(split: Sequence[int]) -> list[Step]:
        return [s for b in range(nb) for oh in range(23) for s in cols(b, oh, split)]

    def per_image(split: Sequence[int]) -> list[Step]:
        return [("part", [s for oh in range(23) for s in cols(b, oh, split)]) for b in range(nb)]

    nb = len(G)
    flat = [(b, oh, ow) for b in range(nb) for oh in range(23) for ow in range(43)]
    plans = [
        ("accumulators carried across images, per row 11 + 11 column pairs per tile op", True,
         lambda: evaluate(carried((11, 11)), term, shape)),
        ("16 + 6 pairs per tile op", False, lambda: evaluate(carried((16, 6)), term, shape)),
        ("zero then added per image", False, lambda: evaluate(per_image((11, 11)), term, shape)),
        ("one running sum (image, row, column)", False,
         lambda: evaluate(running(flat), term, shape)),
    ]  # fmt: skip
    return search(
        "conv1 weight gradient", "first_layer_wgrad", "aten.convolution_backward (8x1 over 16 "
        "row-unfolded channels)", want, impls, plans, note=note, t0=t0,
    )  # fmt: skip


def conv1_bias_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's bias gradient (``first_layer_wgrad``): ``db[o] = sum over (image, row,
    column) of dY[o, oh, ow]``, K = batch x 23 x 43; oneDNN computes it with the weight gradient.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, _, _, want, impls, _ = _conv1_backward_probe(batch, seed, "cancelling")
    Gp, _, _, want_pooled, _, _ = _conv1_backward_probe(batch, seed, "pooled")
    return bias_search(
        "conv1 bias gradient", "first_layer_wgrad", (G, want), (Gp, want_pooled), impls, t0
    )
