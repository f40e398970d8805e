import io

import numpy as np
import pytest
import torch

from dqnrobot.agent.replay import Batch, ReplayMemory
from dqnrobot.errors import DqnRobotError

H, W = 30, 50


def frame(n: int) -> np.ndarray:
    """A frame whose pixels encode the number n exactly (n < 65,536)."""
    f = np.full((H, W), n % 256, dtype=np.uint8)
    f[0, 0] = n // 256
    return f


def code(f: np.ndarray) -> int:
    return int(f[0, 0]) * 256 + int(f[0, 1])


def codes(stack: np.ndarray) -> tuple[int, ...]:
    return tuple(code(f) for f in stack)


def episode(first: int, length: int, end: str) -> list[tuple]:
    """Transitions of one episode over frames first..first+length, as gymnasium's FrameStack
    gives them (the reset state repeats the first frame). end: 'terminated', 'truncated' or
    'open' (the episode goes on)."""
    out = []
    for t in range(length):
        prev = first + max(t - 1, 0)
        obs = np.stack([frame(prev), frame(first + t)])
        nxt = np.stack([frame(first + t), frame(first + t + 1)])
        last = t == length - 1
        out.append(
            (
                obs,
                t % 4,
                float(first + t),
                nxt,
                last and end == "terminated",
                last and end == "truncated",
            )
        )
    return out


def fill(mem: ReplayMemory, lengths_and_ends: list[tuple[int, str]]) -> list[tuple]:
    added, first = [], 0
    for length, end in lengths_and_ends:
        for tr in episode(first, length, end):
            mem.add(*tr)
            added.append(tr)
        first += length + 1 + 10  # a gap so frame codes of different episodes never meet
    return added


def assert_same(got: Batch, tr: tuple) -> None:
    obs, action, reward, nxt, terminated, _ = tr
    np.testing.assert_array_equal(got.obs[0], obs)
    np.testing.assert_array_equal(got.next_obs[0], nxt)
    assert got.actions[0] == action
    assert got.rewards[0] == reward
    assert got.dones[0] == float(terminated)


def test_frames_are_stored_once_and_memory_is_small() -> None:
    mem = ReplayMemory(1000)
    fill(mem, [(40, "terminated")])
    # one episode of 40 steps touches 41 distinct frames: the padded reset frame is kept once
    assert mem._frames_written == 41
    assert mem.bytes_per_transition() <= 1600
    # the paper's 100,000 transitions (numpy allocates lazily, so this costs no RAM here)
    big = ReplayMemory(100_000)
    assert big.nbytes < 160e6
    # frames with 5 % headroom, three int32 frame numbers, action, reward, terminated flag
    assert big.nbytes == pytest.approx(100_000 * (1.05 * 1500 + 4 * 3 + 1 + 4 + 1), rel=1e-3)


def test_stacks_rebuilt_across_episode_boundaries() -> None:
    mem = ReplayMemory(1000)
    plan = [(3, "terminated"), (1, "terminated"), (4, "truncated"), (2, "open")]
    added = fill(mem, plan)
    assert len(mem) == len(added) == 10
    for i, tr in enumerate(added):
        assert_same(mem.transition(i), tr)
    # first transition of the second episode: its state is (f14, f14), not the first episode's
    assert codes(mem.transition(3).obs[0]) == (14, 14)
    assert codes(mem.transition(3).next_obs[0]) == (14, 15)
    assert codes(mem.transition(2).next_obs[0]) == (2, 3)
    assert mem.transition(2).dones[0] == 1.0
    assert mem.transition(7).dones[0] == 0.0  # truncated is not terminal
    assert [mem.transition(i).dones[0] for i in range(10)] == [0, 0, 1, 1, 0, 0, 0, 0, 0, 0]


def test_sampled_batches_hold_exactly_the_added_transitions() -> None:
    mem = ReplayMemory(1000, seed=3)
    added = fill(mem, [(5, "terminated"), (7, "truncated"), (6, "open")])
    by_obs = {codes(tr[0]): tr for tr in added}
    assert len(by_obs) == len(added)  # every state distinct, so a lookup identifies it
    b = Batch(*(np.concatenate(x) for x in zip(*(mem.sample(18) for _ in range(16)), strict=True)))
    assert b.obs.shape == b.next_obs.shape == (288, 2, H, W)
    assert b.obs.dtype == b.next_obs.dtype == np.uint8
    assert b.actions.dtype == np.int64 and b.rewards.dtype == np.float32
    assert b.dones.dtype == np.float32
    for j in range(288):
        tr = by_obs[codes(b.obs[j])]
        np.testing.assert_array_equal(b.next_obs[j], tr[3])
        assert (b.actions[j], b.rewards[j], b.dones[j]) == (tr[1], tr[2], float(tr[4]))
    # uniform: all 18 transitions appear in 288 draws
    assert len({codes(o) for o in b.obs}) == 18


def test_capacity_eviction_and_wrap_around() -> None:
    mem = ReplayMemory(7)
    added = fill(mem, [(5, "terminated"), (9, "truncated"), (4, "terminated"), (8, "open")])
    assert len(mem) == 7
    assert mem._frames_written > 2 * mem.frame_capacity  # both rings wrapped at least twice
    for i, tr in enumerate(added[-7:]):
        assert_same(mem.transition(i), tr)
    # episodes start at frames 0, 16, 36, 51; the oldest one alive is step 1 of the last one
    assert codes(mem.transition(0).obs[0]) == (51, 52)


def test_short_episodes_evict_by_frames() -> None:
    # one-step episodes use 2 frames each; without headroom 13 frames hold only 6 of them
    mem = ReplayMemory(10, frame_headroom=0.0)
    assert mem.frame_capacity == 13
    added = fill(mem, [(1, "terminated")] * 20)
    assert len(mem) == 6
    for i, tr in enumerate(added[-6:]):
        assert_same(mem.transition(i), tr)


def test_zero_padded_first_state() -> None:
    mem = ReplayMemory(10)
    zero = np.zeros((H, W), np.uint8)
    mem.add(np.stack([zero, frame(5)]), 1, 0.0, np.stack([frame(5), frame(6)]), False, False)
    mem.add(np.stack([frame(5), frame(6)]), 2, 10.0, np.stack([frame(6), frame(7)]), True, False)
    assert mem._frames_written == 4
    assert codes(mem.transition(0).obs[0]) == (0, 5)
    assert codes(mem.transition(1).next_obs[0]) == (6, 7)


def test_broken_order_and_bad_input_raise() -> None:
    mem = ReplayMemory(10)
    tr = episode(0, 3, "open")
    mem.add(*tr[0])
    with pytest.raises(ValueError, match="in order"):
        mem.add(*tr[2])  # skips tr[1]
    with pytest.raises(ValueError, match="slides by one"):
        mem.add(tr[1][0], 0, 0.0, tr[2][3], False, False)
    with pytest.raises(ValueError, match="uint8"):
        mem.add(tr[1][0].astype(np.float32), 0, 0.0, tr[1][3], False, False)
    with pytest.raises(ValueError, match="only 1 stored"):
        mem.sample(2)
    mem.add(*tr[1])  # the right one is still accepted
    assert len(mem) == 2


def test_sampling_is_deterministic_per_seed() -> None:
    plan = [(6, "terminated"), (30, "open")]
    a, b, c = ReplayMemory(100, seed=1), ReplayMemory(100, seed=1), ReplayMemory(100, seed=2)
    for m in (a, b, c):
        fill(m, plan)
    ba, bb, bc = a.sample(32), b.sample(32), c.sample(32)
    np.testing.assert_array_equal(ba.obs, bb.obs)
    np.testing.assert_array_equal(ba.rewards, bb.rewards)
    assert not np.array_equal(ba.rewards, bc.rewards)


def test_state_dict_round_trip_continues_identically() -> None:
    mem = ReplayMemory(20, seed=5)
    added = fill(mem, [(9, "terminated"), (30, "open")])  # wrapped, episode still open
    mem.sample(8)  # move the RNG on
    buf = io.BytesIO()
    torch.save(mem.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    copy = ReplayMemory(20, seed=99)
    copy.load_state_dict(state)
    assert len(copy) == len(mem) == 20
    for i in range(20):
        assert_same(copy.transition(i), added[-20 + i])
    for _ in range(3):
        x, y = mem.sample(16), copy.sample(16)
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)
    # the open episode continues in the copy exactly as in the original
    nxt = episode(20, 32, "open")[30:]  # the open episode started at frame 20
    for m in (mem, copy):
        for tr in nxt:
            m.add(*tr)
    for i in range(20):
        for u, v in zip(mem.transition(i), copy.transition(i), strict=True):
            np.testing.assert_array_equal(u, v)


def test_state_dict_of_other_shape_is_refused() -> None:
    mem = ReplayMemory(20)
    with pytest.raises(DqnRobotError, match="does not fit"):
        ReplayMemory(30).load_state_dict(mem.state_dict())


def test_transition_ids_name_each_transition_for_its_whole_life() -> None:
    # A small memory that wraps and evicts by frames: the id of a sampled transition must still
    # be the number of the add that stored it, also after a checkpoint round trip.
    mem = ReplayMemory(9, seed=1)
    added = fill(mem, [(5, "terminated"), (9, "truncated"), (4, "terminated"), (8, "open")])
    by_obs = {codes(tr[0]): n for n, tr in enumerate(added)}
    alive = {by_obs[codes(mem.transition(i).obs[0])] for i in range(len(mem))}
    assert alive == set(range(len(added) - len(mem), len(added)))  # the newest ones, numbered
    for _ in range(20):
        b = mem.sample(8)
        assert b.transition_ids.dtype == np.int64
        assert [by_obs[codes(o)] for o in b.obs] == b.transition_ids.tolist()
    assert mem.transition(-1).transition_ids.tolist() == [len(added) - 1]

    buf = io.BytesIO()
    torch.save(mem.state_dict(), buf)
    buf.seek(0)
    again = ReplayMemory(9)
    again.load_state_dict(torch.load(buf, weights_only=True))
    b1, b2 = mem.sample(8), again.sample(8)
    np.testing.assert_array_equal(b1.transition_ids, b2.transition_ids)


def test_next_states_by_number_are_those_the_transitions_were_added_with() -> None:
    mem = ReplayMemory(9, seed=1)
    added = fill(mem, [(5, "terminated"), (9, "truncated"), (4, "terminated"), (8, "open")])
    ids = mem.transition_ids()
    assert ids.tolist() == list(range(len(added) - len(mem), len(added)))
    got = mem.next_states(ids[::-1])
    assert [codes(s) for s in got] == [codes(added[n][3]) for n in ids[::-1]]
    for b in (mem.sample(8) for _ in range(5)):
        np.testing.assert_array_equal(mem.next_states(b.transition_ids), b.next_obs)
    with pytest.raises(IndexError, match="transition numbers"):
        mem.next_states(np.array([ids[0] - 1]))  # evicted
    with pytest.raises(IndexError, match="transition numbers"):
        mem.next_states(np.array([len(added)]))  # not added yet
