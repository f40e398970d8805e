import copy
import dataclasses
import io

import numpy as np
import pytest
import torch

from dqnrobot.agent.learner import DQNLearner
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import Batch
from dqnrobot.config import Config, experiments_dir, load_config
from dqnrobot.errors import DqnRobotError


@pytest.fixture(scope="module")
def paper() -> Config:
    return load_config(str(experiments_dir() / "paper.toml"))


def cfg(paper: Config, **changes) -> Config:
    return dataclasses.replace(paper, **changes)


def state(value: int) -> np.ndarray:
    return np.full((2, 30, 50), value, dtype=np.uint8)


def batch_of(obs, actions, rewards, next_obs, dones) -> Batch:
    return Batch(
        obs=np.stack(obs),
        actions=np.asarray(actions, dtype=np.int64),
        rewards=np.asarray(rewards, dtype=np.float32),
        next_obs=np.stack(next_obs),
        dones=np.asarray(dones, dtype=np.float32),
    )


def constant_q(net: QNetwork, values: list[float]) -> None:
    """Make a real QNetwork output ``values`` for any input: output weights 0, bias = values."""
    with torch.no_grad():
        net.head[-1].weight.zero_()
        net.head[-1].bias.copy_(torch.tensor(values))


def params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_init_seeds_and_target_copy(paper: Config) -> None:
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b, c = DQNLearner(paper, seed=0), DQNLearner(paper, seed=0), DQNLearner(paper, seed=1)
    assert torch.equal(torch.rand(1), before)  # the global torch RNG was not used
    assert same(params(a.online), params(b.online))
    assert not same(params(a.online), params(c.online))
    assert same(params(a.online), params(a.target))
    assert all(not p.requires_grad for p in a.target.parameters())
    assert a.device == torch.device("cpu")
    assert DQNLearner(paper, seed=0, device="auto").device.type in ("cpu", "cuda")
    opt = a.engine.optimizer.param_groups[0]
    assert (opt["lr"], opt["alpha"], opt["eps"]) == (0.00025, 0.95, 0.01)


def test_td_target_vanilla_and_double_on_a_crafted_case(paper: Config) -> None:
    # online Q(s', .) = [1, 5, 2, 0], target Q-hat(s', .) = [3, 1, 4, 2]
    r = torch.tensor([0.5, 0.5])
    s2 = torch.as_tensor(np.stack([state(7), state(9)]))
    done = torch.tensor([0.0, 1.0])
    ys = {}
    for double in (False, True):
        learner = DQNLearner(cfg(paper, double_dqn=double, gamma=0.9), seed=0)
        constant_q(learner.online, [1, 5, 2, 0])
        constant_q(learner.target, [3, 1, 4, 2])
        ys[double] = learner.td_target(r, s2, done)
    # vanilla: 0.5 + 0.9 * max(Q-hat) = 0.5 + 0.9 * 4; double: Q-hat at argmax Q = a1 -> 1
    assert ys[False].tolist() == pytest.approx([0.5 + 0.9 * 4, 0.5])
    assert ys[True].tolist() == pytest.approx([0.5 + 0.9 * 1, 0.5])


@pytest.mark.parametrize(("loss", "expected"), [("mse", 3.1**2), ("huber", 3.1 - 0.5)])
def test_update_returns_the_loss_before_the_step(paper: Config, loss: str, expected: float) -> None:
    learner = DQNLearner(cfg(paper, loss=loss, gamma=0.9), seed=0)
    constant_q(learner.online, [1, 5, 2, 0])
    constant_q(learner.target, [3, 1, 4, 2])
    b = batch_of([state(1)], [0], [0.5], [state(2)], [0.0])
    # y = 0.5 + 0.9 * 4 = 4.1, Q(s, a0) = 1 -> error 3.1; max-Q of the online net = 5
    got_loss, max_q = learner.update(b)
    assert got_loss == pytest.approx(expected, rel=1e-5)
    assert max_q == pytest.approx(5.0)
    assert learner.updates == 1


def test_learns_a_one_step_problem_and_acts_greedily(paper: Config) -> None:
    # one state; action 2 ends the episode with reward 1, the others with 0 -> Q(s) = [0, 0, 1, 0]
    learner = DQNLearner(cfg(paper, learning_rate=1e-3), seed=0)
    s = state(100)
    b = batch_of([s] * 8, [0, 1, 2, 3] * 2, [0, 0, 1, 0] * 2, [s] * 8, [1.0] * 8)
    first, _ = learner.update(b)
    for _ in range(300):
        loss, _ = learner.update(b)
    assert loss < 1e-3 < first
    np.testing.assert_allclose(learner.q_values(s, net="online"), [0, 0, 1, 0], atol=0.05)
    assert learner.act(s, 0.0, np.random.default_rng(0)) == 2
    # the target was never synced, so it still has its initial (different) values
    assert np.abs(learner.q_values(s) - [0, 0, 1, 0]).max() > 0.1
    learner.sync_target()
    np.testing.assert_allclose(learner.q_values(s), [0, 0, 1, 0], atol=0.05)


def test_gamma_chain_reaches_the_fixed_point(paper: Config) -> None:
    # s0 -(r=-1)-> s1 -(r=1, terminal), gamma 0.9, every action alike:
    # Q(s1) = 1, Q(s0) = -1 + 0.9 * 1 = -0.1 (without bootstrapping it would be -1)
    learner = DQNLearner(cfg(paper, learning_rate=1e-3, gamma=0.9), seed=1)
    rng = np.random.default_rng(0)
    s0, s1 = rng.integers(0, 256, (2, 2, 30, 50), dtype=np.uint8)
    b = batch_of(
        [s0] * 4 + [s1] * 4, [0, 1, 2, 3] * 2, [-1] * 4 + [1] * 4, [s1] * 8, [0] * 4 + [1] * 4
    )
    for i in range(400):
        learner.update(b)
        if i % 30 == 29:
            learner.sync_target()
    np.testing.assert_allclose(learner.q_values(s1, net="online"), [1.0] * 4, atol=0.05)
    np.testing.assert_allclose(learner.q_values(s0, net="online"), [-0.1] * 4, atol=0.05)


def test_target_stays_fixed_between_syncs(paper: Config) -> None:
    learner = DQNLearner(cfg(paper, learning_rate=1e-3), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (8, 2, 30, 50), dtype=np.uint8)
    b = Batch(
        obs,
        rng.integers(0, 4, 8),
        rng.normal(size=8).astype(np.float32),
        obs[::-1].copy(),
        np.zeros(8, np.float32),
    )
    start = params(learner.target)
    for _ in range(5):
        learner.update(b)
    assert same(params(learner.target), start)
    assert not same(params(learner.online), start)
    learner.sync_target()
    assert same(params(learner.target), params(learner.online))
    synced = params(learner.target)
    learner.update(b)
    assert same(params(learner.target), synced)


def test_act_explores_with_epsilon(paper: Config) -> None:
    learner = DQNLearner(paper, seed=0)
    s = state(50)
    greedy = int(np.argmax(learner.q_values(s, net="online")))
    rng = np.random.default_rng(0)
    acts = [learner.act(s, 1.0, rng) for _ in range(400)]
    counts = np.bincount(acts, minlength=4)
    assert counts.min() > 70  # uniform: about 100 each
    same_rng = np.random.default_rng(0)
    assert acts[:50] == [learner.act(s, 1.0, same_rng) for _ in range(50)]
    rng = np.random.default_rng(1)
    state_before = rng.bit_generator.state
    assert all(learner.act(s, 0.0, rng) == greedy for _ in range(10))
    assert rng.bit_generator.state == state_before  # greedy draws nothing
    acts = [learner.act(s, 0.2, np.random.default_rng(i)) for i in range(500)]
    # greedy 80 % + a random pick of the greedy action 5 % -> about 85 %
    assert 0.80 < np.mean(np.asarray(acts) == greedy) < 0.90


def test_state_dict_round_trip_continues_identically(paper: Config) -> None:
    learner = DQNLearner(cfg(paper, learning_rate=1e-3), seed=0)
    rng = np.random.default_rng(0)
    batches = []
    for _ in range(6):
        obs = rng.integers(0, 256, (4, 2, 30, 50), dtype=np.uint8)
        nxt = rng.integers(0, 256, (4, 2, 30, 50), dtype=np.uint8)
        batches.append(
            Batch(
                obs,
                rng.integers(0, 4, 4),
                rng.normal(size=4).astype(np.float32),
                nxt,
                (rng.random(4) < 0.3).astype(np.float32),
            )
        )
    for b in batches[:3]:
        learner.update(b)
    learner.sync_target()
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    buf.seek(0)
    copy = DQNLearner(cfg(paper, learning_rate=1e-3), seed=5)
    copy.load_state_dict(torch.load(buf, weights_only=True))
    assert copy.updates == 3
    for b in batches[3:]:
        assert learner.update(b) == copy.update(b)  # RMSProp's running averages came along
    assert same(params(learner.online), params(copy.online))
    with pytest.raises(DqnRobotError, match="lacks"):
        copy.load_state_dict({"online": {}})


def test_bad_settings_and_inputs_raise(paper: Config) -> None:
    with pytest.raises(DqnRobotError, match="precision"):
        DQNLearner(cfg(paper, precision="fp16"), seed=0)  # bf16 and fp32 exist; fp16 does not
    learner = DQNLearner(paper, seed=0)
    with pytest.raises(ValueError, match="net must be"):
        learner.q_values(state(0), net="best")
    with pytest.raises(ValueError, match="epsilon"):
        learner.act(state(0), 1.5, np.random.default_rng(0))
    bad = batch_of([state(0)], [0, 1], [0.0], [state(0)], [0.0])
    with pytest.raises(ValueError, match="actions, rewards, dones"):
        learner.update(bad)
    assert learner.q_values(np.stack([state(0), state(9)])).shape == (2, 4)


def _random_batches(n: int, size: int = 8, seed: int = 0) -> list[Batch]:
    rng = np.random.default_rng(seed)
    return [
        Batch(
            rng.integers(0, 256, (size, 2, 30, 50), dtype=np.uint8),
            rng.integers(0, 4, size),
            rng.normal(size=size).astype(np.float32),
            rng.integers(0, 256, (size, 2, 30, 50), dtype=np.uint8),
            (rng.random(size) < 0.3).astype(np.float32),
        )
        for _ in range(n)
    ]


def test_one_flat_rmsprop_step_is_the_per_parameter_step(paper: Config) -> None:
    from dqnrobot.agent.engine.cpu import FlatParameters

    torch.manual_seed(0)
    per_param = QNetwork().to(memory_format=torch.channels_last)
    flat_net = copy.deepcopy(per_param)
    flat = FlatParameters(flat_net)
    opts = [
        torch.optim.RMSprop(ps, lr=1e-3, alpha=paper.rmsprop_alpha, eps=paper.rmsprop_eps)
        for ps in (list(per_param.parameters()), [flat.data])
    ]
    g = torch.Generator().manual_seed(1)
    for _ in range(4):
        for p, q in zip(per_param.parameters(), flat_net.parameters(), strict=True):
            p.grad = torch.randn(p.shape, generator=g).contiguous(memory_format=_layout(p))
            q.grad.copy_(p.grad)  # into the flat gradient
        for opt in opts:
            opt.step()
    assert same(params(per_param), params(flat_net))
    # every parameter is a view of the flat tensor, the gradient a view of the flat gradient
    start = 0
    for p in flat_net.parameters():
        n = p.numel()
        in_memory_order = p.grad.permute(*_memory_order(p)).reshape(-1)
        assert torch.equal(in_memory_order, flat.grad[start : start + n])
        start += n
    assert start == flat.data.numel() and flat.grad.abs().sum() > 0


def _layout(p: torch.Tensor) -> torch.memory_format:
    return torch.channels_last if p.dim() == 4 else torch.contiguous_format


def _memory_order(p: torch.Tensor) -> tuple[int, ...]:
    return (0, 2, 3, 1) if p.dim() == 4 and not p.is_contiguous() else tuple(range(p.dim()))


def test_a_gradient_cut_off_the_flat_tensor_is_an_error(paper: Config) -> None:
    learner = DQNLearner(paper, seed=0)
    batch = _random_batches(1)[0]
    learner.update(batch)
    learner.online.zero_grad(set_to_none=True)  # the new grads would no longer reach RMSProp
    with pytest.raises(RuntimeError, match="left the flat"):
        learner.update(batch)
