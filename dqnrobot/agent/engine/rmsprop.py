"""RMSProp over the CPU engine's one flat parameter tensor: ``torch.optim.RMSprop``'s numbers and
state, without ``torch.optim``.

Why not ``torch.optim.RMSprop`` itself: every ``torch.optim`` optimiser imports ``torch._dynamo``
(the compiler stack: sympy, fx, the distributed packages) when it is made and at every step,
although nothing here compiles: 1.3 s and ~70 MB of every training process on the 2-core AMD
EPYC, measured (docs/choices/speed.md), paid again by each run's process and each test's.
The engine's one-pass kernel (csrc/rmsprop.cpp) takes the steps anyway where it passed its check.

:meth:`FlatRMSprop.step` is torch 2.13's own single-tensor RMSProp (``_single_tensor_rmsprop``,
the one a CPU tensor takes: ``foreach`` is for CUDA only), the same operators in the same order,
so the bits are torch's: tests/test_rmsprop.py holds them to ``torch.optim.RMSprop``, step by
step, with and without momentum and centring. :meth:`FlatRMSprop.state_dict` is torch's format,
so a checkpoint written by either loads into the other. The plain engine
(``engine.PlainEngine``) and the bench's yardstick keep ``torch.optim.RMSprop``: they are the
references.
"""

from __future__ import annotations

import copy
from collections import defaultdict
from typing import Any

import torch

from dqnrobot.errors import DqnRobotError


class FlatRMSprop:
    """``torch.optim.RMSprop`` (no weight decay, not maximising) over one parameter tensor.

    Args:
        param: the parameter (the flat tensor of ``FlatParameters``); its ``.grad`` is read.
        lr: the learning rate.
        alpha: the squared gradients' smoothing constant.
        eps: added to the root of the average, for stability.
        momentum: the momentum factor (0: none).
        centered: normalise by the gradient's estimated variance, not its second moment.

    Attributes:
        param_groups: one group, torch's keys (``lr``, ``alpha``, ``eps``, ``momentum``,
            ``centered``, ... and ``params``), as ``torch.optim.RMSprop.param_groups``.
        state: ``{param: {"step", "square_avg"[, "momentum_buffer"][, "grad_avg"]}}``, empty
            until the first step; a ``defaultdict(dict)``, as torch's.
    """

    def __init__(
        self,
        param: torch.Tensor,
        lr: float,
        alpha: float,
        eps: float,
        momentum: float = 0.0,
        centered: bool = False,
    ) -> None:
        for name, value in (("lr", lr), ("alpha", alpha), ("eps", eps), ("momentum", momentum)):
            if not value >= 0.0:
                raise DqnRobotError(f"RMSProp's {name} must be >= 0, got {value}")
        # torch's keys in torch's order, so that state_dict() is what torch.optim would write
        self.param_groups: list[dict[str, Any]] = [
            {
                "params": [param],
                "lr": lr,
                "momentum": momentum,
                "alpha": alpha,
                "eps": eps,
                "centered": centered,
                "weight_decay": 0,
                "capturable": False,
                "foreach": None,
                "maximize": False,
                "differentiable": False,
            }
        ]
        self.state: defaultdict[torch.Tensor, dict[str, torch.Tensor]] = defaultdict(dict)

    @property
    def param(self) -> torch.Tensor:
        """The one parameter tensor (the group's only ``params`` entry)."""
        return self.param_groups[0]["params"][0]

    @torch.no_grad()
    def step(self) -> None:
        """One step from ``param.grad`` (none without a gradient), as torch's."""
        p, group = self.param, self.param_groups[0]
        if p.grad is None:
            return
        grad, state = p.grad, self.state[p]
        if not state:  # torch makes the state at the first step
            state.update(self._new_state(group))
        state["step"] += 1
        alpha, eps, lr, momentum = group["alpha"], group["eps"], group["lr"], group["momentum"]
        square_avg = state["square_avg"]
        square_avg.mul_(alpha).addcmul_(grad, grad, value=1 - alpha)
        if group["centered"]:
            grad_avg = state["grad_avg"]
            grad_avg.lerp_(grad, 1 - alpha)
            avg = square_avg.addcmul(grad_avg, grad_avg, value=-1).sqrt_()
        else:
            avg = square_avg.sqrt()
        avg = avg.add_(eps)
        if momentum > 0:
            buf = state["momentum_buffer"]
            buf.mul_(momentum).addcdiv_(grad, avg)
            p.add_(buf, alpha=-lr)
        else:
            p.addcdiv_(grad, avg, value=-lr)

    def _new_state(self, group: dict[str, Any]) -> dict[str, torch.Tensor]:
        p = self.param
        state = {
            "step": torch.zeros((), dtype=torch.float32),
            "square_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
        }
        if group["momentum"] > 0:
            state["momentum_buffer"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        if group["centered"]:
            state["grad_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return state

    def state_dict(self) -> dict[str, Any]:
        """``torch.optim.Optimizer.state_dict()``'s form: ``{"state": {0: ...}, "param_groups":
        [{..., "params": [0]}]}``, the state's tensors themselves (not copies), as torch's."""
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {
            "state": {0: dict(self.state[self.param])} if self.state.get(self.param) else {},
            "param_groups": [{**group, "params": [0]}],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` (or ``torch.optim.RMSprop.state_dict()`` over one
        tensor) gave: copies of its tensors, in the parameter's dtype, and the group's values.

        Raises:
            DqnRobotError: it is not the state of one group of one tensor of this shape.
        """
        groups, states = state_dict.get("param_groups"), state_dict.get("state")
        if not (
            isinstance(groups, list)
            and len(groups) == 1
            and groups[0].get("params") == [0]
            and isinstance(states, dict)
            and set(states) <= {0}
        ):
            raise DqnRobotError("the optimiser state is not RMSProp's over one parameter tensor")
        p = self.param
        state = {}
        for key, value in copy.deepcopy(states.get(0, {})).items():
            if key != "step" and value.shape != p.shape:
                raise DqnRobotError(
                    f"the optimiser state's {key} is {tuple(value.shape)}, "
                    f"the parameters {tuple(p.shape)}"
                )
            state[key] = value if key == "step" else value.to(dtype=p.dtype, device=p.device)
        self.state = defaultdict(dict, {p: state} if state else {})
        # the saved values, as torch restores them; a key an older torch did not save keeps ours
        self.param_groups = [{**self.param_groups[0], **groups[0], "params": [p]}]
