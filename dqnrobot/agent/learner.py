"""Deep Q-learning (§3, Fig. 2): an online network Q, a target network Q-hat, one RMSProp step per
minibatch.

    y_j  = r_j                                              if s_{j+1} is terminal
         = r_j + gamma * max_a' Q-hat(s_{j+1}, a')          otherwise (the paper)
         = r_j + gamma * Q-hat(s_{j+1}, argmax_a' Q(s_{j+1}, a'))   with config.double_dqn
    loss = mean_j (y_j - Q(s_j, a_j))^2                     config.loss = "mse" (the paper's L_i)
         = mean_j huber(y_j - Q(s_j, a_j))                  config.loss = "huber" (Mnih et al. 2015)

The loop decides *when* to act, update and sync (warm-up, C); this class only does *how*.
Arrays in, arrays out: it knows nothing about the robot's world. How the networks are computed
(plain PyTorch, or the CPU engine's bf16 kernels with the same numbers every run) is the engine's
business (agent/engine/), chosen once from the config and the machine.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dqnrobot.actions import NUM_ACTIONS
from dqnrobot.agent import engine
from dqnrobot.agent.engine import PRECISIONS
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import Batch, ReplayMemory
from dqnrobot.config import Config
from dqnrobot.errors import DqnRobotError

STATE_SHAPE = (2, 30, 50)


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when a GPU is visible, else CPU; ``"cuda"`` without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DqnRobotError(f"device = {device!r} but no CUDA GPU is available here")
    try:
        return torch.device(device)
    except RuntimeError:
        raise DqnRobotError(f"unknown device {device!r}; use cpu, cuda or auto") from None


class DQNLearner:
    """The DQN learner of the paper: online and target QNetworks and their RMSProp optimiser.

    Args:
        config: the run's settings; this class reads ``gamma``, ``learning_rate``,
            ``rmsprop_alpha``, ``rmsprop_eps``, ``rmsprop_momentum``, ``rmsprop_centered``,
            ``loss``, ``double_dqn``, ``device`` and
            ``precision``.
        seed: seeds the initial weights (through a forked torch RNG, so the caller's global torch
            RNG is left untouched); the same seed gives the same initial networks.
        device: overrides ``config.device`` when given (``"cpu"``, ``"cuda"``, ``"auto"``).

    Attributes:
        online: the network Q that is trained and that ``act`` follows.
        target: the network Q-hat that gives the targets y; a frozen copy of ``online`` taken by
            ``sync_target`` (the loop calls it every C steps).
        updates: minibatch updates done so far.
        engine: computes Q-values, target values and the RMSProp step (agent/engine/);
            ``engine.describe()`` says which one runs.
    """

    def __init__(
        self,
        config: Config,
        seed: int,
        device: str | None = None,
    ) -> None:
        if config.precision not in PRECISIONS:
            raise DqnRobotError(
                f"precision = {config.precision!r}; choose one of {', '.join(PRECISIONS)}"
            )
        if config.loss not in ("mse", "huber"):
            raise DqnRobotError(f"loss = {config.loss!r}; choose mse or huber")
        self.seed = int(seed)
        self.device = resolve_device(device if device is not None else config.device)
        # "auto": this machine's engine (agent/engine/select.py); self.config says which
        precision = engine.resolve_precision(config.precision, self.device.type).precision
        self.config = config = dataclasses.replace(config, precision=precision)
        self.gamma = float(config.gamma)
        self.double_dqn = bool(config.double_dqn)
        self.loss_name = config.loss

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.online = QNetwork(num_actions=NUM_ACTIONS).to(self.device)
        self.target = copy.deepcopy(self.online)
        # The target only ever gives values: no gradients, and eval mode for the record (the
        # network has no dropout or batch norm, so train/eval behave the same).
        self.target.requires_grad_(False)
        self.target.eval()
        self.engine = engine.choose(config, self.online, self.target, self.device)
        self.updates = 0

    # ------------------------------------------------------------------ acting
    def _state_tensor(self, obs: np.ndarray) -> tuple[torch.Tensor, bool]:
        x = torch.as_tensor(np.asarray(obs), device=self.device)
        if x.dim() == 3:
            return x.unsqueeze(0), True
        return x, False

    @torch.no_grad()
    def q_values(self, obs: np.ndarray, net: str = "target") -> np.ndarray:
        """Q(s, .) of one state ``(2, 30, 50)`` -> ``(4,)``, or of a batch ``(B, 2, 30, 50)`` ->
        ``(B, 4)``, as float32 numpy.

        Args:
            obs: uint8 state(s), ``obs[..., -1, :, :]`` the newest frame.
            net: ``"target"`` (Q-hat, what the paper's test runs and figures 12-13 read) or
                ``"online"`` (Q, what ``act`` follows).
        """
        x, single = self._state_tensor(obs)
        q = self.engine.q_values(self._net(net), x).cpu().numpy()
        return q[0] if single else q

    def _net(self, net: str) -> nn.Module:
        if net == "target":
            return self.target
        if net == "online":
            return self.online
        raise ValueError(f"net must be 'target' or 'online', got {net!r}")

    def act(
        self, obs: np.ndarray, epsilon: float, rng: np.random.Generator, net: str = "online"
    ) -> int:
        """epsilon-greedy action for one state ``(2, 30, 50)`` uint8.

        Args:
            obs: the current state s_t.
            epsilon: probability of a uniformly random action (paper: 0.2 while learning, 0 in
                tests). With ``epsilon == 0`` the rng is not touched at all, so a greedy test run
                leaves the caller's random stream where it was.
            rng: the caller's generator for the exploration coin and the random action.
            net: the network followed when greedy, ``"online"`` (Fig. 2) or ``"target"``.
        """
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if epsilon > 0.0 and rng.random() < epsilon:
            return int(rng.integers(NUM_ACTIONS))
        # argmax takes the first of equal values: ties go to the lower action index.
        return int(np.argmax(self.q_values(obs, net=net)))

    # ------------------------------------------------------------------ learning
    def _batch_tensors(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        obs, actions, rewards, next_obs, dones = batch[:5]  # transition_ids stay numpy
        if obs.ndim != 4 or obs.shape[1:] != STATE_SHAPE or next_obs.shape != obs.shape:
            raise ValueError(
                f"batch states must be (B, {', '.join(map(str, STATE_SHAPE))}), "
                f"got obs {obs.shape}, next_obs {next_obs.shape}"
            )
        b = obs.shape[0]
        if not actions.shape == rewards.shape == dones.shape == (b,):
            raise ValueError(
                f"actions, rewards, dones must be ({b},), "
                f"got {actions.shape}, {rewards.shape}, {dones.shape}"
            )
        dev = self.device
        return (
            torch.as_tensor(obs, device=dev),
            torch.as_tensor(actions, dtype=torch.int64, device=dev),
            torch.as_tensor(rewards, dtype=torch.float32, device=dev),
            torch.as_tensor(next_obs, device=dev),
            torch.as_tensor(dones, dtype=torch.float32, device=dev),
        )

    @torch.no_grad()
    def td_target(
        self,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        dones: torch.Tensor,
        ids: np.ndarray | None = None,
        memory: ReplayMemory | None = None,
    ) -> torch.Tensor:
        """y = r + gamma * (1 - done) * Q-hat(s', a*), with a* = argmax Q-hat (vanilla) or
        argmax Q (Double DQN). Tensors on ``self.device``; returns float32 ``(B,)``.

        ``ids`` (``Batch.transition_ids``) and ``memory`` (the replay memory the minibatch came
        from) let the engine serve Q-hat(s', .) values it has kept."""
        next_q_target = self.engine.target_values(next_obs, ids, memory)
        if self.double_dqn:
            best = self.engine.q_values(self.online, next_obs).argmax(dim=1, keepdim=True)
            next_value = next_q_target.gather(1, best).squeeze(1)
        else:
            next_value = next_q_target.max(dim=1).values
        return rewards + self.gamma * (1.0 - dones) * next_value

    def _loss(self, q_all: torch.Tensor, actions: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The minibatch loss of Q(s, .) ``q_all`` at the ``actions`` taken, against targets y."""
        q_taken = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        if self.loss_name == "mse":
            return F.mse_loss(q_taken, y)
        # Huber with delta 1 is the "error clipping" of Mnih et al. (2015): the gradient of the
        # squared error with (y - Q) clipped to [-1, 1].
        return F.smooth_l1_loss(q_taken, y, beta=1.0)

    def update(self, batch: Batch, memory: ReplayMemory | None = None) -> tuple[float, float]:
        """One RMSProp step on one minibatch (Fig. 2: one per action step after the warm-up).

        Args:
            batch: a ``Batch`` from ``ReplayMemory.sample`` (``dones`` = terminated only).
            memory: the ``ReplayMemory`` that ``batch`` was drawn from. Optional; with it the CPU
                engine computes Q-hat(s', .) for the whole memory in large chunks, cheaper per
                state than the minibatch's own misses (the same numbers).

        Returns:
            ``(loss, mean_max_q)``: the minibatch loss before the step, and the mean over the
            batch of max_a Q(s_j, a) of the online network (the usual DQN health signal).
        """
        obs, actions, rewards, next_obs, dones = self._batch_tensors(batch)
        y = self.td_target(rewards, next_obs, dones, batch.transition_ids, memory)
        loss, q_all = self.engine.step(obs, lambda q: self._loss(q, actions, y))
        self.updates += 1
        return float(loss.item()), float(q_all.max(dim=1).values.mean().item())

    def sync_target(self) -> None:
        """Q-hat <- Q (Fig. 2: every C steps)."""
        self.target.load_state_dict(self.online.state_dict())

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimiser and update count; tensors and plain values only, so
        ``torch.load(weights_only=True)`` reads it."""
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.engine.optimizer_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from ``state_dict()`` (tensors may come from another device).

        Raises:
            DqnRobotError: the checkpoint lacks a part or its networks do not fit QNetwork.
        """
        missing = {"online", "target", "optimizer", "updates"} - set(state)
        if missing:
            raise DqnRobotError(f"learner checkpoint lacks {', '.join(sorted(missing))}")
        try:
            self.online.load_state_dict(state["online"])
            self.target.load_state_dict(state["target"])
            self.engine.load_optimizer_state(state["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise DqnRobotError(f"learner checkpoint does not fit this network: {e}") from None
        self.updates = int(state["updates"])
