"""The CPU engine (agent/engine/cpu.py): its update by hand is autograd's update, bit for bit (a
learner trained each way on the same minibatches keeps the same losses, weights, optimiser state
and Q-values), its forward by hand is the operators' forward, its flat parameters' bf16 copy
follows every write, and its one-pass RMSProp step is torch's."""

import dataclasses

import numpy as np
import pytest
import torch

from dqnrobot.agent.engine import checks, cpu, kernels
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.agent.network import QNetwork
from dqnrobot.bench.yardstick import random_memory
from dqnrobot.config import Config, load_config

amx_only = pytest.mark.skipif(
    not checks.ok(*cpu.BY_HAND_KERNELS),
    reason="the update by hand needs the AMX kernels: no AMX-BF16 here, or one failed its check",
)


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.detach().contiguous().view(torch.int32 if t.dtype == torch.float32 else torch.int16)


def _pair(config: Config, monkeypatch: pytest.MonkeyPatch) -> tuple[DQNLearner, DQNLearner]:
    hand = DQNLearner(config, seed=3)
    monkeypatch.setattr(cpu, "BY_HAND", False)
    auto = DQNLearner(config, seed=3)
    monkeypatch.setattr(cpu, "BY_HAND", True)
    assert hand.engine.by_hand and not auto.engine.by_hand
    return hand, auto


@amx_only
@pytest.mark.parametrize(
    ("loss", "double_dqn", "batch_size"),
    [("mse", False, 32), ("huber", False, 32), ("mse", True, 32), ("mse", False, 1)],
)
def test_by_hand_trains_like_autograd_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch, loss: str, double_dqn: bool, batch_size: int
) -> None:
    config = dataclasses.replace(
        load_config("method-d", overrides=["precision='bf16'"]), loss=loss, double_dqn=double_dqn
    )
    hand, auto = _pair(config, monkeypatch)
    memory = random_memory(2_000, 600)
    probe = memory.sample(8).obs
    rng_hand, rng_auto = np.random.default_rng(0), np.random.default_rng(0)
    for i in range(150):
        if i % 50 == 0:  # new target: the cache fills the whole memory again
            hand.sync_target()
            auto.sync_target()
        batch = memory.sample(batch_size)
        assert hand.update(batch, memory) == auto.update(batch, memory)
        assert torch.equal(_bits(hand.engine.flat.data), _bits(auto.engine.flat.data))
        # the next act reads the weights this update wrote (the bf16 copy follows them)
        state = batch.obs[0]
        assert np.array_equal(hand.q_values(state, "online"), auto.q_values(state, "online"))
        assert hand.act(state, 0.2, rng_hand) == auto.act(state, 0.2, rng_auto)
    sq_hand = hand.engine.optimizer.state[hand.engine.flat.data]["square_avg"]
    sq_auto = auto.engine.optimizer.state[auto.engine.flat.data]["square_avg"]
    assert torch.equal(_bits(sq_hand), _bits(sq_auto))
    for net in ("online", "target"):
        assert np.array_equal(hand.q_values(probe, net), auto.q_values(probe, net))
    # the weights really moved, so the comparison means something
    assert not torch.equal(hand.engine.flat.data, DQNLearner(config, seed=3).engine.flat.data)


def _network(seed: int = 0) -> QNetwork:
    torch.manual_seed(seed)
    return QNetwork().to(memory_format=torch.channels_last)


@amx_only
@pytest.mark.parametrize("batch", [1, 7, 32, 128])
def test_the_forward_by_hand_is_the_operators_forward(
    batch: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    net = _network(batch)
    with torch.no_grad():  # weights of a trained network's spread, not just the initial ones
        for p in net.parameters():
            p.mul_(1.0 + torch.rand_like(p))
    flat = cpu.FlatParameters(net)
    x = torch.randint(0, 256, (batch, 2, 30, 50), dtype=torch.uint8)
    q, tape = cpu.forward(flat.bf16(), x)
    monkeypatch.setattr(checks, "AMX_ENABLED", False)  # the layers as oneDNN's operators
    with torch.no_grad():
        want = cpu.layers(flat.bf16(), x)
    assert tape is None and q.dtype == torch.float32 and q.shape == (batch, 4)
    assert torch.equal(_bits(q), _bits(want))


def test_the_bf16_network_computes_the_fp32_networks_function() -> None:
    net = _network()
    x = torch.randint(0, 256, (16, 2, 30, 50), dtype=torch.uint8)
    with torch.no_grad():
        want = net(x)
        got = cpu.layers([p.to(torch.bfloat16) for p in net.parameters()], x)
    assert got.dtype == torch.float32 and got.shape == want.shape
    assert torch.allclose(got, want, atol=0.05, rtol=0.05)


def test_the_bf16_copy_follows_every_write_to_the_weights() -> None:
    net = _network()
    flat = cpu.FlatParameters(net)

    def same() -> bool:
        return all(
            torch.equal(_bits(c), _bits(p.detach().to(torch.bfloat16))) and c.stride() == p.stride()
            for c, p in zip(flat.bf16(), net.parameters(), strict=True)
        )

    assert same()
    # load_state_dict writes through the parameters
    net.load_state_dict({k: v + 0.25 for k, v in net.state_dict().items()})
    assert same()
    # torch's optimiser writes the flat tensor
    optimizer = torch.optim.RMSprop([flat.data], lr=0.1)
    flat.grad.normal_()
    optimizer.step()
    assert same()
    # so does the one-pass kernel, which bumps the version counter as ATen's in-place ops do
    if checks.ok("rmsprop"):
        before = flat.data._version
        kernels.module().rmsprop_step(flat.data, flat.grad, flat.grad.abs(), 0.1, 0.9, 0.01)
        assert flat.data._version > before
        assert same()


def test_by_hand_only_where_the_amx_kernels_run(monkeypatch: pytest.MonkeyPatch) -> None:
    paper = load_config("method-d", overrides=["precision='bf16'"])
    fp32 = DQNLearner(dataclasses.replace(paper, precision="fp32"), seed=0)
    assert fp32.engine.describe()["name"] == "plain"
    monkeypatch.setattr(cpu, "BY_HAND", False)
    assert not DQNLearner(paper, seed=0).engine.by_hand
    monkeypatch.setattr(cpu, "BY_HAND", True)
    monkeypatch.setattr(checks, "AMX_ENABLED", False)
    assert not DQNLearner(paper, seed=0).engine.by_hand
    monkeypatch.setattr(checks, "AMX_ENABLED", True)
    by_hand = DQNLearner(paper, seed=0).engine.by_hand
    assert by_hand == checks.ok(*cpu.BY_HAND_KERNELS)


@pytest.mark.skipif(
    not checks.ok("rmsprop_bf16_grads"),
    reason="the one-pass RMSProp from bf16 gradients is not used here (not built or check failed)",
)
def test_the_one_pass_step_from_bf16_gradients_is_add_then_step_then_cast() -> None:
    def setup() -> cpu.CpuEngine:
        torch.manual_seed(0)
        engine = cpu.CpuEngine(
            QNetwork(),
            QNetwork(),
            load_config("method-d", overrides=["precision='bf16'"]),
            by_hand=False,
        )
        flat = engine.flat
        with torch.no_grad():  # awkward weights: denormals, exact zeros of both signs
            flat.data[:50] = 1e-39
            flat.data[50:60] = -0.0
            flat.data[60:70] = 0.0
        flat.grad.normal_(generator=torch.Generator().manual_seed(1))
        engine.optimizer.step()  # torch makes its state
        return engine

    g = torch.Generator().manual_seed(2)
    grads = []
    for p in setup().flat.params:
        grad = torch.randn(p.shape, generator=g) * 10.0 ** torch.randint(
            -8, 3, p.shape, generator=g
        )
        grad.view(-1)[:5] = -0.0  # AccumulateGrad's 0 + (-0) is +0
        grad.view(-1)[5:10] = 0.0
        grads.append(grad.to(torch.bfloat16).contiguous(memory_format=_layout(p)))
    engine = setup()
    one, opt_one = engine.flat, engine.optimizer
    engine._step_from_grads(grads)
    assert one._bf16_version == one._version()  # the one pass ran: it wrote the bf16 copy too
    ref_engine = setup()
    ref, opt_ref = ref_engine.flat, ref_engine.optimizer
    ref.zero_grad()
    for p, grad in zip(ref.params, grads, strict=True):
        p.grad.add_(grad)
    opt_ref.step()
    assert torch.equal(_bits(one.data), _bits(ref.data))
    assert torch.equal(_bits(one.grad), _bits(ref.grad))
    assert (one.grad.view(torch.int32) == torch.tensor(-0.0).view(torch.int32)).sum() == 0
    sq_one, sq_ref = (o.state[f.data]["square_avg"] for o, f in ((opt_one, one), (opt_ref, ref)))
    assert torch.equal(_bits(sq_one), _bits(sq_ref))
    # the bf16 copy the pass wrote is the cast of the new weights, and bf16() hands it out as is
    assert torch.equal(_bits(one.bf16_buffer()), _bits(ref.data.to(torch.bfloat16)))
    written = one.bf16_buffer().clone()
    assert all(
        torch.equal(_bits(c), _bits(p.detach().to(torch.bfloat16)))
        for c, p in zip(one.bf16(), one.params, strict=True)
    )
    assert torch.equal(one.bf16_buffer(), written)


def _layout(p: torch.Tensor) -> torch.memory_format:
    return (
        torch.channels_last if p.dim() == 4 and not p.is_contiguous() else torch.contiguous_format
    )


@pytest.mark.parametrize("precision", ["fp32", "fp32-fast", "bf16"])
def test_every_engine_is_an_engine(precision: str) -> None:
    """``engine.choose`` returns an ``Engine``: what the learner and the loop call is there."""
    from dqnrobot.agent.engine import Engine, PlainEngine

    learner = DQNLearner(load_config("method-d", overrides=[f"precision='{precision}'"]), seed=0)
    assert isinstance(learner.engine, Engine)
    assert isinstance(learner.engine, PlainEngine if precision == "fp32" else cpu.CpuEngine)


def test_the_switches_old_names_still_work_with_one_warning(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dqnrobot.agent.engine import switches

    for new, old in switches.RENAMED.items():
        monkeypatch.delenv(new, raising=False)
        monkeypatch.delenv(old, raising=False)
        assert switches.on(new)
        monkeypatch.setenv(new, "0")
        assert not switches.on(new)
        monkeypatch.delenv(new)
        monkeypatch.setenv(old, "0")
        with pytest.warns(FutureWarning, match=f"{old} is deprecated.*set {new} instead"):
            assert not switches.on(new)
        monkeypatch.setenv(new, "1")  # the new name wins
        with pytest.warns(FutureWarning, match=f"{new} is set and wins"):
            assert switches.on(new)
