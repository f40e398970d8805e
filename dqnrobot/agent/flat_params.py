"""All of a network's parameters, and their gradients, as views into two flat tensors.

Why: RMSProp is elementwise, so one step over one flat tensor is the same arithmetic, element for
element, as eight steps over eight tensors, at a third of the cost (~0.25 instead of ~0.75 ms on
this project's network: five operator calls instead of forty). The network does not notice: each
parameter keeps its shape, strides (channels-last included) and name, and ``state_dict`` /
``load_state_dict`` read and write through the views.

Autograd accumulates into a ``.grad`` that is already there, in place (``AccumulateGrad``), so
presetting every ``.grad`` to a view of one flat gradient makes ``backward`` fill that flat
gradient. Whoever then sets a ``.grad`` to None would silently cut a parameter off the optimiser;
``FlatParameters.check`` catches that.
"""

from __future__ import annotations

import torch
from torch import nn


class FlatParameters:
    """Rebind ``module``'s parameters (and their ``.grad``) to views of one flat tensor each.

    Args:
        module: the network; its parameters must be dense (any strides) and on one device.

    Attributes:
        data: the flat float tensor the parameters are views of (a leaf: give it to the optimiser).
        grad: the flat gradient, also ``data.grad``; zero it with ``zero_grad``.
    """

    def __init__(self, module: nn.Module) -> None:
        self.params = list(module.parameters())
        if not self.params:
            raise ValueError("the module has no parameters")
        first = self.params[0]
        total = sum(p.numel() for p in self.params)
        self.data = torch.zeros(total, dtype=first.dtype, device=first.device)
        self.grad = torch.zeros_like(self.data)
        self._offsets: list[int] = []
        offset = 0
        for p in self.params:
            if not p.is_contiguous() and not p.is_contiguous(memory_format=torch.channels_last):
                raise ValueError(f"parameter of shape {tuple(p.shape)} is not dense")
            view = self.data.as_strided(p.size(), p.stride(), offset)
            view.copy_(p.detach())
            p.data = view
            p.grad = self.grad.as_strided(p.size(), p.stride(), offset)
            self._offsets.append(offset)
            offset += p.numel()
        self.data.grad = self.grad
        self._bf16: torch.Tensor | None = None  # see bf16()
        self._bf16_views: list[torch.Tensor] = []
        self._bf16_version: tuple[int, ...] = ()

    def bf16_buffer(self) -> torch.Tensor:
        """The flat bf16 tensor that ``bf16()``'s views look into, for a kernel that writes the
        cast itself (``fused.rmsprop_step_from_grads``); it then calls ``bf16_written()``."""
        if self._bf16 is None:
            self._bf16 = torch.empty(self.data.shape, dtype=torch.bfloat16, device=self.data.device)
            self._bf16_views = [
                self._bf16.as_strided(p.size(), p.stride(), offset)
                for p, offset in zip(self.params, self._offsets, strict=True)
            ]
        return self._bf16

    def bf16_written(self) -> None:
        """Note that ``bf16_buffer()`` now holds the cast of the parameters as they are."""
        self._bf16_version = self._version()

    def _version(self) -> tuple[int, ...]:
        return (self.data._version, *(p._version for p in self.params))

    def bf16(self) -> list[torch.Tensor]:
        """The parameters cast to bfloat16, in their order, shapes and strides: views of one flat
        bf16 copy, recast only when some parameter was written since the last call.

        Each value is the parameter's ``.to(torch.bfloat16)``, bit for bit (one cast of the flat
        tensor rounds every element the same way). "Written" is read off autograd's version
        counters, which every in-place operator bumps: the flat tensor's (``optimizer.step``, the
        one-pass RMSProp kernel) and each parameter's own (``load_state_dict`` writes through
        the parameters, whose counters are not the flat tensor's).
        """
        buffer = self.bf16_buffer()
        version = self._version()
        if self._bf16_version != version:
            buffer.copy_(self.data)
            self._bf16_version = version
        return self._bf16_views

    def zero_grad(self) -> None:
        """Zero every parameter's gradient (one operator call)."""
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

    def flatten_like(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """One flat tensor holding ``tensors`` (shaped like the parameters, in their order) in the
        parameters' memory order: turns per-parameter optimiser state into flat state."""
        if len(tensors) != len(self.params):
            raise ValueError(f"expected {len(self.params)} tensors, got {len(tensors)}")
        out = torch.zeros_like(self.data)
        for p, offset, t in zip(self.params, self._offsets, tensors, strict=True):
            out.as_strided(p.size(), p.stride(), offset).copy_(t)
        return out
