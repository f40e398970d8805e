import io

import numpy as np
import pytest
import torch

from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.agent.variants import BestTargetReuse, ProfitSharing, Transition

PAPER_SHARES = [-14.0, -9.8, -6.86, -4.802, -3.3614]  # SPEC §1: r_{t-1} .. r_{t-5}


def step(t: int, reward: float = 10.0, terminated: bool = False, truncated: bool = False):
    """A transition whose frames encode its time index t."""
    obs = np.full((2, 30, 50), t % 256, dtype=np.uint8)
    nxt = np.full((2, 30, 50), (t + 1) % 256, dtype=np.uint8)
    return Transition(obs, t % 4, reward, nxt, terminated, truncated)


def run(ps: ProfitSharing, steps: list[Transition]) -> list[Transition]:
    out = []
    for s in steps:
        out += ps.push(s)
    return out


def index(t: Transition) -> int:
    return int(t.obs[0, 0, 0])


def test_collision_rewrites_the_last_k_rewards() -> None:
    ps = ProfitSharing(k=5, alpha=0.7, trigger_reward=-20.0)
    steps = [step(t, reward=10.0 if t % 3 else -10.0) for t in range(12)]
    steps.append(step(12, reward=-20.0, terminated=True))
    released = []
    for i, s in enumerate(steps[:-1]):
        got = ps.push(s)
        # the FIFO fills up to K, then releases the oldest each step, unchanged
        assert [index(t) for t in got] == ([] if i < 5 else [i - 5])
        released += got
    assert len(ps) == 5
    last = ps.push(steps[-1])
    released += last
    assert [index(t) for t in last] == [7, 8, 9, 10, 11, 12]
    # r_{t-5} .. r_{t-1} replaced (step 9 had -10, the others 10: the old value goes) and r_t kept
    assert [t.reward for t in last[:5]] == pytest.approx(PAPER_SHARES[::-1])
    assert last[5].reward == -20.0 and last[5].terminated
    # order preserved, nothing lost, nothing twice, the released ones before untouched
    assert [index(t) for t in released] == list(range(13))
    assert [t.reward for t in released[:7]] == [s.reward for s in steps[:7]]
    assert len(ps) == 0 and ps.triggers == 1
    np.testing.assert_array_equal(last[0].obs, steps[7].obs)
    assert last[0].action == steps[7].action


def test_collision_after_fewer_than_k_steps() -> None:
    ps = ProfitSharing()
    out = run(ps, [step(0), step(1), step(2, reward=-20.0, terminated=True)])
    assert [index(t) for t in out] == [0, 1, 2]
    assert [t.reward for t in out] == pytest.approx([-9.8, -14.0, -20.0])
    # a collision on an episode's first step shares with nobody
    assert [t.reward for t in ps.push(step(3, reward=-20.0, terminated=True))] == [-20.0]


def test_episode_end_without_trigger_releases_unchanged() -> None:
    ps = ProfitSharing()
    out = run(ps, [step(t) for t in range(3)])
    assert out == [] and len(ps) == 3
    out = ps.push(step(3, truncated=True))
    assert [index(t) for t in out] == [0, 1, 2, 3]
    assert [t.reward for t in out] == [10.0] * 4
    # the next episode's collision cannot reach back into the previous one
    out = run(ps, [step(4), step(5, reward=-20.0, terminated=True)])
    assert [t.reward for t in out] == pytest.approx([-14.0, -20.0])
    # flush mid-episode releases unchanged
    run(ps, [step(6), step(7)])
    assert [(index(t), t.reward) for t in ps.flush()] == [(6, 10.0), (7, 10.0)]
    assert ps.flush() == []


def test_switching_off_mid_run_passes_through() -> None:
    ps = ProfitSharing()
    run(ps, [step(0), step(1)])
    ps.enabled = False
    out = ps.push(step(2))
    assert [(index(t), t.reward) for t in out] == [(0, 10.0), (1, 10.0), (2, 10.0)]
    out = run(ps, [step(3), step(4, reward=-20.0, terminated=True)])
    assert [t.reward for t in out] == [10.0, -20.0]
    assert ps.triggers == 0


def test_profit_sharing_state_dict_round_trip() -> None:
    ps = ProfitSharing(k=3, alpha=0.5, trigger_reward=-20.0)
    run(ps, [step(t) for t in range(5)])
    buf = io.BytesIO()
    torch.save(ps.state_dict(), buf)
    buf.seek(0)
    copy = ProfitSharing()
    copy.load_state_dict(torch.load(buf, weights_only=True))
    assert (copy.k, copy.alpha, len(copy)) == (3, 0.5, 3)
    a = ps.push(step(5, reward=-20.0, terminated=True))
    b = copy.push(step(5, reward=-20.0, terminated=True))
    assert [t.reward for t in b] == pytest.approx([-2.5, -5.0, -10.0, -20.0])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.obs, y.obs)
        np.testing.assert_array_equal(x.next_obs, y.next_obs)
        assert (x.action, x.reward, x.terminated) == (y.action, y.reward, y.terminated)


def nets(seed: int) -> QNetwork:
    torch.manual_seed(seed)
    return QNetwork()


def equal(net: torch.nn.Module, state: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(v, state[k]) for k, v in net.state_dict().items())


def test_best_target_reuse_fires_after_a_slump() -> None:
    reuse = BestTargetReuse(threshold=0.3)
    target = nets(0)
    w0 = {k: v.clone() for k, v in target.state_dict().items()}
    assert reuse.observe(500.0, target) is False  # first test: the best so far
    assert equal(target, reuse.best_state)
    target.load_state_dict(nets(1).state_dict())  # a sync brings new weights
    w1 = {k: v.clone() for k, v in target.state_dict().items()}
    assert reuse.observe(150.0, target) is False  # exactly 30 %: not below
    assert equal(target, w1) and not equal(target, w0)
    target.load_state_dict(nets(2).state_dict())
    assert reuse.observe(149.0, target) is True  # below 30 % of 500
    assert equal(target, w0)
    assert reuse.fired == 1 and reuse.best_reward == 500.0
    # a new best is stored (a copy, not a view of the live target)
    target.load_state_dict(nets(3).state_dict())
    w3 = {k: v.clone() for k, v in target.state_dict().items()}
    assert reuse.observe(900.0, target) is False
    with torch.no_grad():
        next(target.parameters()).add_(1.0)  # training the target afterwards must not leak
    assert all(torch.equal(reuse.best_state[k], w3[k]) for k in w3)
    assert reuse.observe(269.0, target) is True  # 269 < 0.3 * 900 = 270
    assert equal(target, w3)


def test_best_target_reuse_never_fires_without_a_positive_best() -> None:
    reuse = BestTargetReuse()
    target = nets(0)
    w0 = {k: v.clone() for k, v in target.state_dict().items()}
    assert reuse.observe(-100.0, target) is False
    target.load_state_dict(nets(1).state_dict())
    assert reuse.observe(-200.0, target) is False  # worse, but the best is not positive
    assert reuse.observe(0.0, target) is False  # a new best, 0
    assert reuse.observe(-20.0, target) is False
    assert not equal(target, w0) and reuse.fired == 0


def test_best_target_reuse_state_dict_round_trip() -> None:
    reuse = BestTargetReuse(threshold=0.3)
    target = nets(0)
    w0 = {k: v.clone() for k, v in target.state_dict().items()}
    reuse.observe(400.0, target)
    buf = io.BytesIO()
    torch.save(reuse.state_dict(), buf)
    buf.seek(0)
    copy = BestTargetReuse(threshold=0.9)
    copy.load_state_dict(torch.load(buf, weights_only=True))
    assert (copy.threshold, copy.best_reward) == (0.3, 400.0)
    other = nets(1)
    assert copy.observe(100.0, other) is True
    assert equal(other, w0)
    empty = BestTargetReuse()
    empty.load_state_dict(BestTargetReuse().state_dict())
    assert empty.best_reward is None and empty.best_state is None


def test_profit_sharing_feeds_the_replay_memory_in_order() -> None:
    def frame(n: int) -> np.ndarray:
        return np.full((30, 50), n, dtype=np.uint8)

    mem, ps, n = ReplayMemory(100), ProfitSharing(), 0
    expected: list[float] = []
    for length in (8, 3, 6):  # three episodes, each ending in a collision
        first = n
        for t in range(length):
            obs = np.stack([frame(first + max(t - 1, 0)), frame(first + t)])
            nxt = np.stack([frame(first + t), frame(first + t + 1)])
            hit = t == length - 1
            for tr in ps.push(Transition(obs, 0, -20.0 if hit else 10.0, nxt, hit, False)):
                mem.add(*tr)
        n += length + 1
        shares = [-20.0 * 0.7**i for i in range(min(length - 1, 5), 0, -1)]
        expected += [10.0] * (length - 1 - len(shares)) + shares + [-20.0]
    assert len(mem) == 17 == len(expected)
    got = [float(mem.transition(i).rewards[0]) for i in range(17)]
    assert got == pytest.approx(expected, rel=1e-6)
    assert [mem.transition(i).dones[0] for i in (7, 10, 16)] == [1.0, 1.0, 1.0]
