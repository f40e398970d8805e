"""How the learner's networks are computed: the one door between the algorithm (agent/learner.py,
plain PyTorch maths) and the speed.

An engine (``Engine``, the protocol below) holds the online network's optimiser and answers::

    q_values(net, states)             Q(s, .) float32 (B, A) of the online or the target network
    target_values(next_obs, ids, mem) Q-hat(s', .) of a minibatch's next states
    step(obs, loss_fn)                one RMSProp step on loss_fn(Q(obs, .)) -> (loss, Q(obs, .))
    optimizer_state() / load_optimizer_state(state)
    describe()                        what runs, for config.json's "engine"

``choose`` picks one, once, from the config and the machine (``precision = "auto"`` resolved
by engine/select.py from what the CPU computes natively):

- ``PlainEngine`` (``precision = "fp32"``, and any GPU): the module's forward, autograd and
  ``torch.optim.RMSprop``, nothing else: the reference.
- ``CpuEngine`` in bf16 (``precision = "bf16"`` on a CPU, engine/cpu.py; what "auto" gives where
  the CPU has AMX-BF16): bf16, channels-last, flat parameters, C++/AMX kernels (engine/kernels.py)
  that check themselves against the PyTorch operators (engine/checks.py), the update by hand,
  kept target values. The same numbers every run, fast.
- ``CpuEngine`` in fp32 (``precision = "fp32-fast"``; what "auto" gives on every other CPU):
  the same layout, fused pool + ReLU, flat RMSProp and kept target values in fp32, autograd.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from dqnrobot.agent.engine.select import PRECISIONS, resolve_precision

__all__ = ["PRECISIONS", "Engine", "PlainEngine", "choose", "resolve_precision"]


@runtime_checkable
class Engine(Protocol):
    """What the learner (agent/learner.py) and the loop (experiment/loop.py, config.json's
    ``"engine"``) ask of an engine; ``PlainEngine`` and ``CpuEngine`` both answer it."""

    def q_values(self, net: nn.Module, states: torch.Tensor) -> torch.Tensor:
        """Q(s, .) float32 ``(B, A)`` of ``net`` (the online or the target network), no grad."""
        ...

    def target_values(
        self, next_obs: torch.Tensor, ids: np.ndarray | None = None, memory: Any = None
    ) -> torch.Tensor:
        """Q-hat(s', .) float32 ``(B, A)`` of a minibatch's next states; ``ids`` (the batch's
        ``transition_ids``) and ``memory`` (the replay memory it came from) let an engine serve
        values it has kept."""
        ...

    def step(
        self, obs: torch.Tensor, loss_fn: Callable[[torch.Tensor], torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One RMSProp step on ``loss_fn(Q(obs, .))``; returns that loss and Q(obs, .)."""
        ...

    def optimizer_state(self) -> dict[str, Any]:
        """The optimiser's ``state_dict()``, for a checkpoint."""
        ...

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        """Restore what ``optimizer_state`` gave."""
        ...

    def describe(self) -> dict[str, Any]:
        """What runs here (name, how the update is computed, kernels, target cache)."""
        ...


class PlainEngine:
    """The reference: ``net(states)``, ``loss.backward()`` and ``torch.optim.RMSprop``.

    Args:
        online, target: the learner's networks.
        config: reads ``learning_rate``, ``rmsprop_alpha``, ``rmsprop_eps``, ``rmsprop_momentum``,
            ``rmsprop_centered``.
    """

    def __init__(self, online: nn.Module, target: nn.Module, config: Any) -> None:
        self.online, self.target = online, target
        self.optimizer = torch.optim.RMSprop(
            online.parameters(),
            lr=config.learning_rate,
            alpha=config.rmsprop_alpha,
            eps=config.rmsprop_eps,
            momentum=config.rmsprop_momentum,
            centered=config.rmsprop_centered,
        )

    def describe(self) -> dict[str, Any]:
        return {"name": "plain", "update": "autograd", "kernels": [], "target_cache": False}

    @torch.no_grad()
    def q_values(self, net: nn.Module, states: torch.Tensor) -> torch.Tensor:
        return net(states).float()

    @torch.no_grad()
    def target_values(
        self, next_obs: torch.Tensor, ids: np.ndarray | None = None, memory: Any = None
    ) -> torch.Tensor:
        return self.target(next_obs).float()

    def step(
        self, obs: torch.Tensor, loss_fn: Callable[[torch.Tensor], torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        q_all = self.online(obs).float()
        loss = loss_fn(q_all)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return loss.detach(), q_all.detach()

    def optimizer_state(self) -> dict[str, Any]:
        return self.optimizer.state_dict()

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state)


def choose(
    config: Any,
    online: nn.Module,
    target: nn.Module,
    device: torch.device,
) -> Engine:
    """The engine for ``config.precision`` on ``device`` ("auto" resolved here first): the
    ``CpuEngine`` in bf16 or fp32 for "bf16" / "fp32-fast" on a CPU, ``PlainEngine`` otherwise
    ("fp32" anywhere; on a GPU every precision runs as plain fp32, which is fast there)."""
    precision = resolve_precision(config.precision, device.type).precision
    if device.type == "cpu" and precision in ("bf16", "fp32-fast"):
        from dqnrobot.agent.engine.cpu import CpuEngine

        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        return CpuEngine(online, target, config, dtype=dtype)
    return PlainEngine(online, target, config)
