"""The CPU engine's RMSProp (agent/engine/rmsprop.py) is torch.optim.RMSprop: the same bits step
by step, in every combination of momentum and centring; state dicts that load into each other;
a clear error for a state that is not its own; and a training process that never imports
torch's compiler stack, which is why it exists."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import run_args
from protocols import ONE_TEST_NO_PROBE, as_sets

from dqnrobot.agent.engine.rmsprop import FlatRMSprop
from dqnrobot.errors import DqnRobotError

N = 1_001
PAPER = {"lr": 0.00025, "alpha": 0.95, "eps": 0.01}


def _grads(steps: int, seed: int) -> list[torch.Tensor]:
    """Awkward gradients: 18 decades of magnitude, exact zeros of both signs."""
    g = torch.Generator().manual_seed(seed)
    grads = []
    for _ in range(steps):
        grad = torch.randn(N, generator=g) * torch.logspace(-12, 6, N)
        grad[:20] = 0.0
        grad[20:40] = -0.0
        grads.append(grad)
    return grads


def _pair(momentum: float, centered: bool) -> tuple[torch.Tensor, torch.optim.RMSprop, FlatRMSprop]:
    theirs = torch.randn(N, generator=torch.Generator().manual_seed(7)).requires_grad_(True)
    mine = theirs.detach().clone()
    hyper = {**PAPER, "momentum": momentum, "centered": centered}
    return theirs, torch.optim.RMSprop([theirs], **hyper), FlatRMSprop(mine, **hyper)


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.detach().view(torch.int32)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.equal(_bits(a), _bits(b))


@pytest.mark.parametrize("centered", [False, True])
@pytest.mark.parametrize("momentum", [0.0, 0.9])
def test_every_step_is_torchs_bit_for_bit(momentum: float, centered: bool) -> None:
    theirs, torch_opt, mine = _pair(momentum, centered)
    assert not mine.state and mine.state_dict()["state"] == {}  # none before a step, as torch
    for grad in _grads(6, seed=1):
        theirs.grad, mine.param.grad = grad.clone(), grad.clone()
        torch_opt.step()
        mine.step()
        assert _same(mine.param, theirs)
        want, got = torch_opt.state[theirs], mine.state[mine.param]
        assert set(got) == set(want)
        assert all(_same(got[k], want[k]) for k in want if k != "step")
        assert float(got["step"]) == float(want["step"])
    assert float(mine.state[mine.param]["step"]) == 6.0
    assert not _same(mine.param, torch.randn(N, generator=torch.Generator().manual_seed(7)))


def test_without_a_gradient_a_step_changes_nothing() -> None:
    mine = FlatRMSprop(torch.ones(N), **PAPER)
    mine.step()
    assert not mine.state and torch.equal(mine.param, torch.ones(N))


@pytest.mark.parametrize("centered", [False, True])
def test_state_dicts_are_torchs_and_load_both_ways(centered: bool) -> None:
    theirs, torch_opt, mine = _pair(0.9, centered)
    first, then = _grads(3, seed=2), _grads(3, seed=3)
    for grad in first:
        theirs.grad, mine.param.grad = grad.clone(), grad.clone()
        torch_opt.step()
        mine.step()
    ours, torchs = mine.state_dict(), torch_opt.state_dict()
    assert ours["param_groups"] == torchs["param_groups"]  # the same keys, values and order
    assert list(ours["param_groups"][0]) == list(torchs["param_groups"][0])
    assert list(ours["state"][0]) == list(torchs["state"][0])

    # torch's state into ours and ours into torch's, through a file as a checkpoint takes them:
    # both go on as the originals would
    theirs2, torch_opt2, mine2 = _pair(0.9, centered)
    with torch.no_grad():
        theirs2.copy_(mine.param)
        mine2.param.copy_(theirs)
    torch_opt2.load_state_dict(_through_a_file(ours))
    mine2.load_state_dict(_through_a_file(torchs))
    for grad in then:
        for p in (theirs, mine.param, theirs2, mine2.param):
            p.grad = grad.clone()
        for opt in (torch_opt, mine, torch_opt2, mine2):
            opt.step()
    assert _same(mine2.param, theirs) and _same(theirs2, mine.param) and _same(mine.param, theirs)
    # a state loaded in this process is copied: stepping one optimiser never moves the other's
    mine3 = FlatRMSprop(mine.param.clone(), **PAPER, momentum=0.9, centered=centered)
    mine3.load_state_dict(ours)
    assert mine3.state[mine3.param]["square_avg"] is not ours["state"][0]["square_avg"]


def _through_a_file(state: dict) -> dict:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def test_a_state_that_is_not_its_own_is_one_clear_error() -> None:
    mine = FlatRMSprop(torch.zeros(N), **PAPER)
    other = torch.optim.RMSprop([torch.zeros(N, requires_grad=True), torch.zeros(3)], **PAPER)
    with pytest.raises(DqnRobotError, match="not RMSProp's over one parameter tensor"):
        mine.load_state_dict(other.state_dict())
    small = FlatRMSprop(torch.zeros(5), **PAPER)
    small.param.grad = torch.ones(5)
    small.step()
    with pytest.raises(DqnRobotError, match=r"square_avg is \(5,\), the parameters \(1001,\)"):
        mine.load_state_dict(small.state_dict())
    with pytest.raises(DqnRobotError, match="lr must be >= 0"):
        FlatRMSprop(torch.zeros(3), lr=-1.0, alpha=0.95, eps=0.01)


def test_a_training_run_never_imports_torchs_compiler_stack(tmp_path: Path) -> None:
    # every torch.optim optimiser imports torch._dynamo (~1.3 s and ~70 MB a process, measured);
    # a run of the default engine, checkpoints and the model file included, must not need it
    watch = (
        "import atexit, sys; "
        "atexit.register(lambda: print('dynamo imported:', 'torch._dynamo' in sys.modules)); "
        "from dqnrobot.cli import main; main()"
    )
    args = run_args(tmp_path / "out", "method-d", "--seeds", "1", sets=as_sets(ONE_TEST_NO_PROBE))
    r = subprocess.run(
        [sys.executable, "-c", watch, *args], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr
    run = tmp_path / "out" / "method-d" / "seed-0"
    assert (run / "DONE").is_file() and (run / "checkpoint.pt").is_file()
    assert "dynamo imported: False" in r.stdout, r.stdout
