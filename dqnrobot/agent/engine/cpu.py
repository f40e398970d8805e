"""The CPU engines: the learner's networks computed in bf16 (``precision = "bf16"``) or fp32
(``precision = "fp32-fast"``) on a CPU, with the same bits every time, fast.

The fp32 engine is the bf16 one without the casts and without the update by hand (whose kernels
are AMX, bf16 only): the same layout, pool order, fused pool + ReLU, flat RMSProp and target-value
cache, autograd over the layers of ``ops.py`` in fp32, whose convolution gradients are taken only
where the pool and the ReLU let the gradient through (``ops.pooled_conv_layer``). It is what
CPUs without native bf16 get (engine/select.py); its numbers are fp32's, not the plain engine's
bits (oneDNN sums a channels-last convolution in another order, the gradients are summed in the
kernel's order), and it learns like the plain engine
(tests/test_fast_path.py).

What it does differently from the plain engine, each changing no number:

- **Layout and order.** Channels-last tensors, max-pool before ReLU (ReLU is monotone, so
  relu(maxpool(x)) == maxpool(relu(x))), both in one pass; bf16 operands, fp32 master weights,
  float32 Q-values, as bf16 autocast would compute QNetwork.
- **Flat parameters.** The online network's parameters and gradients are views of one flat
  tensor each (``FlatParameters``): the RMSProp step is elementwise, so one step over the flat
  tensor is the same arithmetic, in one C++ pass (``checks.ok("rmsprop")``). The bf16 copy of
  the weights is cast once per update, and on the update by hand written by that same pass.
- **The update by hand.** Where the AMX kernels passed their checks, the forward and the
  backward are written out below (``forward``, ``backward``): the operators autograd runs for
  that forward, called directly, the formulas of torch's derivatives.yaml, the same bits.
  Elsewhere autograd runs over the layers of ``ops.py``.
- **Target values kept.** Q-hat(s', .) per transition number until the target's weights change
  (``TargetValueCache``): on the CPU a state's value does not depend on the rest of its batch.
- **The allocator** keeps freed memory (``allocator.py``).

The numbers behind each choice are in docs/choices/speed.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dqnrobot.agent.engine import checks, kernels, ops, switches
from dqnrobot.agent.engine.allocator import keep_freed_memory
from dqnrobot.agent.engine.kernels import SCALE
from dqnrobot.agent.engine.rmsprop import FlatRMSprop
from dqnrobot.errors import DqnRobotError

_CL = torch.channels_last
#: The network geometry the update by hand is written for (the paper's).
_INPUT = (2, 30, 50)
#: States per forward when the target-value cache fills itself from the replay memory.
FILL_CHUNK = 128
#: The kernel checks the update by hand needs (``checks.CHECKS``).
BY_HAND_KERNELS = ("first_layer_amx", "second_layer_amx", "linear_amx", "pool_relu")
#: The kernel checks whose kernels the fp32 engine runs (the rest are bf16 only).
FP32_KERNELS = ("pool_relu", "pooled_grads", "rmsprop")
#: The kernel checks whose kernels only the fp32 engine runs (the bf16 one runs all the others).
FP32_ONLY_KERNELS = ("pooled_grads",)
#: False: the update always takes autograd (``DQNROBOT_BY_HAND=0``; tests switch it to compare).
BY_HAND = switches.on("DQNROBOT_BY_HAND")

Weights = list[torch.Tensor]  # the eight parameters, bf16, in QNetwork.parameters() order


class CpuEngine:
    """Computes, for the learner, Q-values, target values and optimisation steps on the CPU.

    Args:
        online, target: the learner's QNetworks (fp32, CPU); this engine lays their parameters
            out channels-last and makes the online ones views of one flat tensor.
        config: reads ``learning_rate``, ``rmsprop_alpha``, ``rmsprop_eps``, ``rmsprop_momentum``,
            ``rmsprop_centered``,
            ``replay_capacity``.
        target_cache: keep target values per transition (off only to compare).
        by_hand: take the update by hand where its kernels passed their checks (off only to
            compare with autograd; bf16 only).
        dtype: ``torch.bfloat16`` (the bf16 engine) or ``torch.float32`` (the fp32 engine).

    Attributes:
        by_hand: whether the update's gradients and the online forward are written out.
        cache: the ``TargetValueCache``, or None.
        flat: the ``FlatParameters`` of the online network.
        optimizer: the ``FlatRMSprop`` over ``flat.data`` (torch.optim.RMSprop's numbers and
            state, without importing torch's compiler stack: engine/rmsprop.py).
    """

    def __init__(
        self,
        online: nn.Module,
        target: nn.Module,
        config: Any,
        target_cache: bool = True,
        by_hand: bool = True,
        dtype: torch.dtype = torch.bfloat16,
    ) -> None:
        if dtype not in (torch.bfloat16, torch.float32):
            raise ValueError(f"the CPU engine computes in bfloat16 or float32, not {dtype}")
        keep_freed_memory()
        self.dtype = dtype
        # oneDNN's convolutions, the pools and the kernels take NHWC tensors
        # ignore: Module.to takes memory_format, torch's overloads leave it out
        self.online = online.to(memory_format=_CL)  # type: ignore[call-overload]
        self.target = target.to(memory_format=_CL)  # type: ignore[call-overload]
        self.flat = FlatParameters(self.online)
        self.optimizer = FlatRMSprop(
            self.flat.data,
            lr=config.learning_rate,
            alpha=config.rmsprop_alpha,
            eps=config.rmsprop_eps,
            momentum=config.rmsprop_momentum,
            centered=config.rmsprop_centered,
        )
        self.by_hand = (
            by_hand
            and dtype == torch.bfloat16
            and BY_HAND
            and getattr(online, "input_shape", None) == _INPUT
            and checks.ok(*BY_HAND_KERNELS)
        )
        self.cache = (
            TargetValueCache(config.replay_capacity, cast(int, online.num_actions))
            if target_cache
            else None
        )
        self._target_version: tuple[int, ...] | None = None
        self._target_bf16: Weights = []

    def describe(self) -> dict[str, Any]:
        """What runs here, for config.json: this engine, how the update is computed and the
        kernels that passed their checks."""
        passed = [n for n, r in checks.check_results().items() if r == "ok"] if checks.ok() else []
        if self.dtype == torch.float32:  # the others are bf16 only
            passed = [n for n in passed if n in FP32_KERNELS]
        else:
            passed = [n for n in passed if n not in FP32_ONLY_KERNELS]
        return {
            "name": "cpu-bf16" if self.dtype == torch.bfloat16 else "cpu-fp32",
            "update": "by hand" if self.by_hand else "autograd",
            "kernels": passed,
            "target_cache": self.cache is not None,
        }

    # ------------------------------------------------------------------ the interface
    @torch.no_grad()
    def q_values(self, net: nn.Module, states: torch.Tensor) -> torch.Tensor:
        """Q(s, .) float32 ``(B, 4)`` of ``net`` (the online or the target network)."""
        if states.dim() != 4 or tuple(states.shape[1:]) != net.input_shape:
            raise DqnRobotError(
                f"QNetwork expects (B, "
                f"{', '.join(map(str, cast(tuple[int, ...], net.input_shape)))}), "
                f"got {tuple(states.shape)}"
            )
        if self.dtype == torch.float32:
            return layers(list(net.parameters()), states, rowwise=True)
        weights = self.flat.bf16() if net is self.online else self._bf16_of(net)
        if self.by_hand and states.dtype == torch.uint8:
            return forward(weights, states)[0]
        return layers(weights, states)

    @torch.no_grad()
    def target_values(
        self, next_obs: torch.Tensor, ids: np.ndarray | None = None, memory: Any = None
    ) -> torch.Tensor:
        """Q-hat(s', .) float32 ``(B, 4)`` of a minibatch's next states: from the cache where
        it has them (``ids`` = ``Batch.transition_ids``; with ``memory``, the replay memory they
        came from, a miss fills the values of the whole memory)."""
        if self.cache is None or ids is None:
            return self.q_values(self.target, next_obs)
        version = weights_version(self.target)
        return self.cache.values(
            lambda s: self.q_values(self.target, s).numpy(), version, next_obs, ids, memory
        )

    def step(
        self, obs: torch.Tensor, loss_fn: Callable[[torch.Tensor], torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One RMSProp step on ``loss_fn(Q(obs, .))``; returns that loss and Q(obs, .)."""
        self.flat.check()  # every .grad still a view of the flat gradient that RMSProp reads
        if self.by_hand:
            weights = self.flat.bf16()
            q_all, tape = forward(weights, obs, tape=True)
            assert tape is not None  # forward(tape=True) returns one
            q_all.requires_grad_(True)
            with torch.enable_grad():  # autograd only from the loss back to Q(s, .)
                loss = loss_fn(q_all)
                (grad_q,) = torch.autograd.grad(loss, q_all)
            self._step_from_grads(backward(weights, tape, grad_q))
            return loss.detach(), q_all.detach()
        if self.dtype == torch.float32:
            weights = self.flat.params  # autograd accumulates into their flat .grad views
        else:
            weights = [p.to(torch.bfloat16) for p in self.flat.params]
        q_all = layers(weights, obs)
        loss = loss_fn(q_all)
        self.flat.zero_grad()
        loss.backward()  # accumulates in place into the zeroed views
        self._step()
        return loss.detach(), q_all.detach()

    def optimizer_state(self) -> dict[str, Any]:
        return self.optimizer.state_dict()

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state)

    # ------------------------------------------------------------------ inside
    def _bf16_of(self, net: nn.Module) -> Weights:
        # The target's weights stay put for a whole target period: cast them once per change
        if net is not self.target:
            return [p.to(torch.bfloat16) for p in net.parameters()]
        version = weights_version(net)
        if version != self._target_version:
            self._target_bf16 = [p.detach().to(torch.bfloat16) for p in net.parameters()]
            self._target_version = version
        return self._target_bf16

    def _one_pass(self, check: str) -> bool:
        # the operators' step made the state (the first step is always theirs), the kernel
        # matched, and the step is the plain RMSProp the kernels compute (no momentum, not
        # centred)
        group = self.optimizer.param_groups[0]
        return (
            not (group["momentum"] or group["centered"])
            and "square_avg" in self.optimizer.state[self.flat.data]
            and checks.ok(check)
        )

    def _step(self) -> None:
        """``optimizer.step()``, in one pass where the kernel matched torch's bits."""
        if not self._one_pass("rmsprop"):
            self.optimizer.step()
            return
        group, state = self.optimizer.param_groups[0], self.optimizer.state[self.flat.data]
        with torch.no_grad():
            kernels.module().rmsprop_step(
                self.flat.data,
                self.flat.grad,
                state["square_avg"],
                group["lr"],
                group["alpha"],
                group["eps"],
            )
            state["step"] += 1

    def _step_from_grads(self, grads: Weights) -> None:
        """.grad = 0 + grads (what ``AccumulateGrad`` leaves in a zeroed .grad), then
        ``optimizer.step()``: where the kernel matched, one pass that also writes the bf16 copy
        of the new weights (the bits of ``.to(torch.bfloat16)``)."""
        flat = self.flat
        if self._one_pass("rmsprop_bf16_grads") and all(
            g.dtype == torch.bfloat16 and g.stride() == p.stride()
            for g, p in zip(grads, flat.params, strict=True)
        ):
            group, state = self.optimizer.param_groups[0], self.optimizer.state[flat.data]
            with torch.no_grad():
                kernels.module().rmsprop_step_bf16_grads(
                    flat.data,
                    flat.grad,
                    state["square_avg"],
                    grads,
                    flat.bf16_buffer(),
                    group["lr"],
                    group["alpha"],
                    group["eps"],
                )
                state["step"] += 1
            flat.bf16_written()
            return
        flat.zero_grad()
        for p, grad in zip(flat.params, grads, strict=True):
            cast(torch.Tensor, p.grad).add_(grad)  # a view of flat.grad (FlatParameters)
        self._step()


# ---------------------------------------------------------------------------- the network
def layers(weights: Weights, pixels: torch.Tensor, rowwise: bool = False) -> torch.Tensor:
    """QNetwork's function in the weights' dtype (bf16 or fp32), differentiable (autograd over
    ``ops``): float32 ``(B, 4)``.

    Args:
        weights: the eight parameters as bf16 (their casts, to train through them) or as the
            fp32 parameters themselves.
        pixels: ``(B, 2, 30, 50)`` uint8 states (or floats on the same 0..255 scale).
        rowwise: the fully connected layers one state at a time (``linear_rows``), so that a
            state's values do not depend on its batch (for the fp32 engine's Q-values).
    """
    w1, b1, w2, b2, w3, b3, w4, b4 = weights
    linear = linear_rows if rowwise else F.linear
    x = ops.first_layer(pixels, w1, b1, SCALE)
    x = ops.second_layer(x, w2, b2)
    # flatten(1) of an NHWC tensor copies into NCHW order: the same 448 features, in the same
    # order, as QNetwork's, so the fc weights mean the same
    x = torch.relu(linear(x.flatten(1), w3, b3))
    return linear(x, w4, b4).float()


def linear_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` as B independent products of one row each (a batched
    matrix product of (1, K) by (K, N)): the same bits for a state whatever batch it is in.

    MKL's fp32 GEMM picks its kernel by the number of rows, so ``F.linear`` of a state in a batch
    of 7 and in one of 128 differ in the last bits, ISA by ISA (measured: on AVX2 code paths at
    16-50 rows too); the target-value cache and the probe need a state's values to be one
    function of the state. The convolutions (oneDNN) are batch-independent already."""
    n = x.shape[0]
    start = bias.view(1, 1, -1).expand(n, 1, -1)
    return torch.baddbmm(start, x.unsqueeze(1), weight.t().expand(n, -1, -1)).squeeze(1)


@dataclass
class Tape:
    """What ``backward`` needs of one ``forward`` (the tensors autograd would have saved)."""

    pixels: torch.Tensor  #: the uint8 input (B, 2, 30, 50)
    argmax1: torch.Tensor  #: the first pool's window argmax, one byte per output
    h1: torch.Tensor  #: the first layer's output (B, 32, 11, 21), bf16 channels-last
    argmax2: torch.Tensor  #: the second pool's window argmax
    h2_shape: torch.Size  #: the second layer's output shape (B, 32, 2, 7)
    x3: torch.Tensor  #: the flattened features (B, 448), bf16
    h3: torch.Tensor  #: the hidden layer's output (B, 256), bf16, after ReLU


@torch.no_grad()
def forward(
    weights: Weights, pixels: torch.Tensor, tape: bool = False
) -> tuple[torch.Tensor, Tape | None]:
    """``layers(weights, pixels)`` by hand, the same bits (AMX kernels); with ``tape`` also
    what ``backward`` needs.

        h1 = pool_relu(conv1(pixels / 255))        h2 = pool_relu(conv2(h1))
        x3 = flatten(h2)                           h3 = relu(x3 @ w3.T + b3)
        q  = h3 @ w4.T + b4, then to fp32
    """
    w1, b1, w2, b2, w3, b3, w4, b4 = weights
    k = kernels.module()
    h1, argmax1 = k.first_layer_fwd(pixels, w1, b1, tape)
    h2, argmax2 = k.second_layer_fwd(h1, w2, b2, tape)
    x3 = h2.flatten(1)
    # aten::linear of a 2-D input with a bias is addmm(bias, input, weight.t()): linear_fwd
    h3 = torch.relu(k.linear_fwd(x3, w3, b3))
    q = k.linear_fwd(h3, w4, b4).float()
    if not tape:
        return q, None
    return q, Tape(pixels, argmax1, h1, argmax2, h2.shape, x3, h3)


@torch.no_grad()
def backward(weights: Weights, tape: Tape, grad_q: torch.Tensor) -> Weights:
    """The eight parameters' gradients (bf16, in order) for the float32 gradient ``grad_q`` of
    the Q-values ``forward(weights, ..., tape=True)`` gave: what autograd's backward of that
    forward computes, operator for operator.

        gq  = grad_q cast to bf16 (the backward of .float())
        gw4 = gq.T @ h3,  gb4 = sum_b gq,  gh3 = gq @ w4
        gz3 = gh3 where h3 > 0 (relu's threshold_backward)
        gw3 = gz3.T @ x3, gb3 = sum_b gz3, gx3 = gz3 @ w3
        gc2 = pool_relu_bwd(gx3 viewed as h2, argmax2)
        gh1 = conv2's input gradient(gc2),  gw2, gb2 = its weight gradients(h1, gc2)
        gw1, gb1 = first_layer_wgrad(pixels, gh1, argmax1)
    """
    _, _, w2, _, w3, _, w4, _ = weights
    k = kernels.module()
    gq = grad_q.to(torch.bfloat16)
    # addmm(b, x, w.t()): d w = grad.t() @ x (autograd's order for a transposed weight): mm_tn;
    # d x = grad @ w: mm_nn
    gw4, gb4, gh3 = k.mm_tn(gq, tape.h3), gq.sum(0), k.mm_nn(gq, w4)
    gz3 = torch.ops.aten.threshold_backward(gh3, tape.h3, 0)
    gw3, gb3, gx3 = k.mm_tn(gz3, tape.x3), gz3.sum(0), k.mm_nn(gz3, w3)
    conv2_hw = (tape.h1.shape[2] - w2.shape[2] + 1, tape.h1.shape[3] - w2.shape[3] + 1)
    gc2 = k.pool_relu_bwd(gx3.view(tape.h2_shape), tape.argmax2, *conv2_hw)
    gh1 = k.second_conv_input_grad(gc2, w2)
    gw2, gb2 = k.second_conv_weight_grad(tape.h1, gc2)
    gw1, gb1 = k.first_layer_wgrad(tape.pixels, gh1, tape.argmax1)
    return [gw1, gb1, gw2, gb2, gw3, gb3, gw4, gb4]


# ---------------------------------------------------------------------------- flat parameters
class FlatParameters:
    """Rebind ``module``'s parameters (and their ``.grad``) to views of one flat tensor each.

    Each parameter keeps its shape, strides (channels-last included) and name; ``state_dict``
    and ``load_state_dict`` read and write through the views. Autograd accumulates into a
    ``.grad`` that is already there, in place, so ``backward`` fills the flat gradient.

    Attributes:
        params: the module's parameters, in order.
        data: the flat float tensor the parameters are views of (the optimiser's one tensor).
        grad: the flat gradient, also ``data.grad``.
    """

    def __init__(self, module: nn.Module) -> None:
        self.params: Weights = list(module.parameters())
        first = self.params[0]
        self.data = torch.zeros(sum(p.numel() for p in self.params), dtype=first.dtype)
        self.grad = torch.zeros_like(self.data)
        self._offsets: list[int] = []
        offset = 0
        for p in self.params:
            view = self.data.as_strided(p.size(), p.stride(), offset)
            view.copy_(p.detach())
            p.data = view
            p.grad = self.grad.as_strided(p.size(), p.stride(), offset)
            self._offsets.append(offset)
            offset += p.numel()
        self.data.grad = self.grad
        self._bf16 = torch.empty(self.data.shape, dtype=torch.bfloat16)
        self._bf16_views = [
            self._bf16.as_strided(p.size(), p.stride(), o)
            for p, o in zip(self.params, self._offsets, strict=True)
        ]
        self._bf16_version: tuple[int, ...] = ()

    def bf16_buffer(self) -> torch.Tensor:
        """The flat bf16 tensor behind ``bf16()``, for a kernel that writes the cast itself; it
        then calls ``bf16_written()``."""
        return self._bf16

    def bf16_written(self) -> None:
        """Note that ``bf16_buffer()`` holds the cast of the parameters as they are now."""
        self._bf16_version = self._version()

    def _version(self) -> tuple[int, ...]:
        return (self.data._version, *(p._version for p in self.params))

    def bf16(self) -> Weights:
        """The parameters' ``.to(torch.bfloat16)``, bit for bit, as views of one flat bf16 copy,
        recast only when some parameter was written since: read off autograd's version
        counters, which every in-place write bumps (the flat tensor's for the optimiser and the
        RMSProp kernels, each parameter's own for ``load_state_dict``)."""
        version = self._version()
        if self._bf16_version != version:
            self._bf16.copy_(self.data)
            self._bf16_version = version
        return self._bf16_views

    def zero_grad(self) -> None:
        self.grad.zero_()

    def check(self) -> None:
        """Raise if some parameter's data or ``.grad`` is no longer its view of the flat tensors
        (someone assigned ``.data`` / ``.grad`` or called ``zero_grad(set_to_none=True)``)."""
        for p, offset in zip(self.params, self._offsets, strict=True):
            ok_data = p.data_ptr() == self.data.data_ptr() + offset * self.data.element_size()
            ok_grad = p.grad is not None and (
                p.grad.data_ptr() == self.grad.data_ptr() + offset * self.grad.element_size()
            )
            if not (ok_data and ok_grad):
                raise RuntimeError(
                    f"parameter {tuple(p.shape)} left the flat parameter/gradient tensors; "
                    "do not replace .data or .grad of a learner's online network"
                )


# ---------------------------------------------------------------------------- target values
def weights_version(net: nn.Module) -> tuple[int, ...]:
    """Where ``net``'s parameters and buffers live and their autograd version counters: any
    in-place write to any of them (``load_state_dict``, ``copy_``, an optimiser step), or a
    tensor swapped for another, changes this tuple."""
    return tuple(x for t in (*net.parameters(), *net.buffers()) for x in (t.data_ptr(), t._version))


class TargetValueCache:
    """Q-hat(s', .) per transition number, valid while the target's weights are unchanged.

    A transition's next state never changes and the target is frozen for C steps, so each
    value is computed once per target period instead of every time the transition is drawn. A
    cached value is exactly the value a fresh forward gives (on the CPU a state's Q-values do not
    depend on the rest of its batch), so the cache is no setting and no part of a checkpoint.
    Given the replay memory, a miss fills every stored transition the cache lacks, in chunks of
    ``FILL_CHUNK`` (cheaper per state than a minibatch's few misses).

    Args:
        capacity: entries, at least the replay memory's capacity: entry ``n % capacity`` holds
            transition number ``n`` (``Batch.transition_ids``).
        num_actions: Q-values per state.
    """

    def __init__(self, capacity: int, num_actions: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._ids = np.full(self.capacity, -1, dtype=np.int64)
        self._values = np.zeros((self.capacity, num_actions), dtype=np.float32)
        self._version: tuple[int, ...] | None = None
        self.hits = 0  #: values served from the cache
        self.misses = 0  #: values not in the cache when asked for (each forwarded or filled)
        self.forwarded = 0  #: states forwarded through the target, by fills and for misses

    def values(
        self,
        forward: Callable[[torch.Tensor], np.ndarray],
        version: tuple[int, ...],
        next_obs: torch.Tensor,
        ids: np.ndarray,
        memory: Any = None,
    ) -> torch.Tensor:
        """Q-hat(s', .) ``(B, num_actions)`` float32 of a minibatch, forwarding only the misses.

        Args:
            forward: the target network's Q-values of a batch of states, as numpy.
            version: the target's ``weights_version``; another one empties the cache.
            next_obs: ``(B, 2, H, W)`` next states.
            ids: their transition numbers (``Batch.transition_ids``).
            memory: the ``ReplayMemory`` the minibatch came from (``transition_ids()``,
                ``next_states(ids)``, ``capacity``), or None.
        """
        if version != self._version:
            self._ids.fill(-1)
            self._version = version
        ids = np.asarray(ids, dtype=np.int64)
        slots = ids % self.capacity
        miss = self._ids[slots] != ids
        n_miss = int(miss.sum())
        if n_miss and memory is not None:
            self._fill(forward, memory)
            miss = self._ids[slots] != ids  # numbers the memory does not hold stay misses
        if miss.any():
            rows = torch.from_numpy(np.flatnonzero(miss))
            fresh = forward(next_obs.index_select(0, rows))
            # A transition drawn twice in one batch is forwarded twice and stored twice, the same.
            self._values[slots[miss]] = fresh
            self._ids[slots[miss]] = ids[miss]
            self.forwarded += len(fresh)
        self.hits += len(ids) - n_miss
        self.misses += n_miss
        return torch.from_numpy(self._values[slots])

    def _fill(self, forward: Callable[[torch.Tensor], np.ndarray], memory: Any) -> None:
        """Forward, in chunks, every transition stored in ``memory`` that the cache lacks."""
        if memory.capacity > self.capacity:
            raise ValueError(
                f"a memory of {memory.capacity} transitions needs a cache of at least as many "
                f"entries, this one has {self.capacity}"
            )
        stored = memory.transition_ids()
        lacking = stored[self._ids[stored % self.capacity] != stored]
        for start in range(0, len(lacking), FILL_CHUNK):
            chunk = lacking[start : start + FILL_CHUNK]
            self._values[chunk % self.capacity] = forward(
                torch.from_numpy(memory.next_states(chunk))
            )
            self._ids[chunk % self.capacity] = chunk
            self.forwarded += len(chunk)
