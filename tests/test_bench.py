"""`dqnrobot bench train --quick`: the numbers exist, are positive and agree with each other, the
update is held against a ceiling measured in the same run (no share above 100 % without its
reason), and the yardstick is the paper's DQN update."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dqnrobot.agent.engine import cpuinfo, select
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.bench import table
from dqnrobot.bench.ceiling import (
    Ceiling,
    above_ceiling_reason,
    ceiling_share,
    gemm_ceiling,
    layer_macs,
    update_flops,
)
from dqnrobot.bench.table import targets
from dqnrobot.bench.train import bench_train, ceiling_keys, loop_steps
from dqnrobot.bench.update import DRAWS_PER_TARGET, update_counts, update_sides
from dqnrobot.bench.yardstick import YardstickUpdate, random_memory
from dqnrobot.config import experiments_dir, load_config

KEYS = {
    "baseline_update_ms",
    "plain_update_ms",
    "update_ms",
    "update_speedup",
    "default_vs_plain",
    "update_gflop",
    "update_gflops",
    "act_ms",
    "env_steps_per_s",
    "train_steps_per_s",
    "replay_bytes_per_transition",
    "peak_rss_mb",
    "threads",
    "torch",
    "cpu",
    "cpu_features",
    "resolved_precision",
}
#: engine.describe()["name"] of each resolved precision on a CPU
ENGINE_NAMES = {"bf16": "cpu-bf16", "fp32-fast": "cpu-fp32", "fp32": "plain"}
PAPER = str(experiments_dir() / "paper.toml")


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    path = tmp_path_factory.mktemp("bench") / "train.json"
    out = bench_train(json_path=path, quick=True)
    return out, json.loads(Path(path).read_text())


def test_quick_bench_numbers_are_complete_and_consistent(quick: tuple[dict, dict]) -> None:
    out, written = quick
    assert set(out) >= KEYS
    assert written == json.loads(json.dumps(out))  # the JSON holds what was returned
    assert not out["update_errors"]  # every engine it meant to time was built and timed
    for key in KEYS - {"torch", "cpu", "threads", "cpu_features", "resolved_precision"}:
        assert out[key] is not None and out[key] > 0, key
    assert out["update_speedup"] == pytest.approx(out["baseline_update_ms"] / out["update_ms"])
    assert out["default_vs_plain"] == pytest.approx(out["plain_update_ms"] / out["update_ms"])
    assert out["threads"] == 1
    assert out["torch"] == torch.__version__
    assert out["cpu"] == cpuinfo.cpu_model() and out["cpu_features"] == cpuinfo.cpu_features()
    paper = load_config(PAPER)
    assert out["precision"] == paper.precision
    resolution = select.resolve_precision(paper.precision, "cpu")
    assert out["resolved_precision"] == resolution.precision
    assert out["resolution_why"] == resolution.why
    # the default that was timed is the engine "auto" resolves to, as a run builds it
    assert out["engine"]["name"] == ENGINE_NAMES[resolution.precision]
    assert isinstance(out["engine"]["kernels"], list)
    engines = out["engines"]
    sides, skipped, _ = update_sides(dataclasses.replace(paper, device="cpu"))
    assert set(engines) == set(sides) and out["not_timed"] == skipped
    if not out["cpu_features"]["AMX-BF16"]:  # emulated or by autograd there: never timed
        assert "bf16" not in engines and "bf16" in out["not_timed"]
    for side, e in engines.items():
        assert e["update_ms"] > 0 and e["update_wall_ms"] > 0, side
        assert e["speedup"] == pytest.approx(out["baseline_update_ms"] / e["update_ms"])
        assert e["gflops"] == pytest.approx(e["gflop_per_update"] * 1e3 / e["update_ms"])
        if side != "baseline":
            assert e["resolved"] == (resolution.precision if side == "default" else e["precision"])
            assert e["engine"]["name"] == ENGINE_NAMES[e["resolved"]], side
    assert engines["baseline"]["target_forwards_per_update"] == 32  # no cache: next states
    assert engines["plain"]["engine"]["name"] == "plain"
    # the achieved rate is the hand-counted FLOPs over the measured time
    assert out["update_gflop"] == pytest.approx(
        update_flops(32, out["target_forwards_per_update"]) / 1e9
    )
    assert out["update_gflops"] == pytest.approx(out["update_gflop"] * 1e3 / out["update_ms"])
    # the ceiling: a 1024 x 1024 fp32 GEMM on one thread, before and after the updates, the
    # better kept; every engine's nominal rate is held against it
    ceiling = out["ceiling_gflops"]
    assert ceiling == max(out["ceiling_runs"].values()) > 0
    assert set(out["ceiling_runs"]) == {"before", "after"}
    assert (out["ceiling"]["n"], out["ceiling"]["threads"]) == (1024, 1)
    assert out["flop_count"].startswith("nominal")
    default = "default" if "default" in engines else "plain"
    for side, e in engines.items():
        assert e["ceiling_share"] == pytest.approx(e["gflops"] / ceiling), side
    assert out["update_ceiling_share"] == engines[default]["ceiling_share"]
    shares = {k: v for k, v in out.items() if k.endswith("_ceiling_share")}
    # a share above 100 % is printed with its reason, and only such a share
    assert set(out["above_ceiling"]) == {k for k, v in shares.items() if v > 1}
    text = table.render(out)
    for key, why in out["above_ceiling"].items():
        assert f"* {key} above 100 %: {why}" in text
    assert "ceiling   torch.mm of two 1024 x 1024 fp32 matrices, 1 thread" in text
    assert "peak" not in text.split("\n\n")[0]  # no nominal-clock peak any more
    # the targets are this CPU's, each judged on its measured value
    assert written["targets"] == json.loads(json.dumps(targets(out["cpu_features"])))
    for key, (op, bound, _) in out["targets"].items():
        assert out["targets_met"][key] == (out[key] >= bound if op == ">=" else out[key] <= bound)
    # the paper's memory: 100,000 transitions of 30x50 uint8 frames, each frame stored once
    assert out["replay_transitions"] == 100_000
    assert 1500 <= out["replay_bytes_per_transition"] < 6000
    # a run holds at least the memory's frames (150 MB) and less than the whole machine
    assert 150 < out["peak_rss_mb"] < 24_000
    # an update is milliseconds, a greedy action (batch of one, forward only) is cheaper
    assert 0.1 < out["update_ms"] < 1000
    assert out["act_ms"] < out["update_ms"]
    # one learning step is at least an update: steps/s cannot beat 1000 / update_ms. The two are
    # timed at different moments of a shared machine (a busy moment can double one of them), so
    # the bound has room: it catches a loop that skips its updates, not timing noise.
    assert out["train_steps_per_s"] < 3 * 1000 / out["update_ms"]
    if out["engine"]["target_cache"]:
        # Every round is one target's life: its first minibatch misses and fills the whole
        # memory, which holds as many transitions as the round draws / 1.6 (the paper's full
        # memory over C steps): 20 target forwards per update, as in a paper run, and the
        # other minibatches hit.
        _, _, per_round = update_counts(quick=True)
        assert out["target_forwards_per_update"] == pytest.approx(32 / DRAWS_PER_TARGET, rel=0.05)
        assert out["target_cache_hit_rate"] == pytest.approx(1 - 1 / per_round)
    assert sum(out["seconds"].values()) <= out["bench_seconds"]


def test_update_flops_is_the_hand_count() -> None:
    """conv1: 32 maps of 23 x 43 outputs, each 2 x 8 x 8 multiply-adds; pool -> 11 x 21; conv2:
    32 of 4 x 14, each 32 x 8 x 8; pool -> 2 x 7 x 32 = 448; fc1 448 x 256; fc2 256 x 4."""
    assert layer_macs() == {
        "conv1": 4_050_944,
        "conv2": 3_670_016,
        "fc1": 114_688,
        "fc2": 1_024,
    }
    forward = 7_836_672  # the four above
    # online forward F + backward 2F - conv1 (no input gradient for the observation) per state,
    # the target's forward F per target state; 2 FLOPs per multiply-add
    assert update_flops(32, 32) == 2 * (32 * (3 * forward - 4_050_944) + 32 * forward)
    assert update_flops(32, 32) == 1_746_927_616
    assert update_flops(32, 20) == 1_558_847_488  # the issue's ~1.5 GFLOP with the cache
    assert update_flops(32, 0) == pytest.approx(update_flops(32, 20) - 20 * 2 * forward)


def test_the_ceiling_is_a_measured_gemm() -> None:
    c = gemm_ceiling(n=256, reps=2)
    assert (c.n, c.reps, c.threads) == (256, 2, torch.get_num_threads())
    assert c.gflops > 0 and c.wall_gflops > 0
    assert c.as_dict()["gflops"] == c.gflops
    assert ceiling_share(50.0, 100.0) == 0.5
    assert ceiling_share(None, 100.0) is None and ceiling_share(50.0, None) is None


def test_a_share_above_the_ceiling_names_its_reason() -> None:
    """A nominal rate above the measured ceiling is flagged with why it can be: bf16 products,
    or pooled_grads skipping the zero gradients the dense count includes."""
    fp32 = {"name": "cpu-fp32", "kernels": ["pool_relu", "pooled_grads", "rmsprop"]}
    bf16 = {"name": "cpu-bf16", "kernels": ["first_layer_amx"]}
    out = {
        "engines": {
            "baseline": {"gflops": 40.0},
            "plain": {"gflops": 60.0, "engine": {"name": "plain", "kernels": []}},
            "default": {"gflops": 120.0, "engine": fp32},
            "bf16": {"gflops": 300.0, "engine": bf16},
        }
    }
    before = Ceiling(gflops=90.0, wall_gflops=80.0, n=1024, reps=5, threads=1)
    after = Ceiling(gflops=100.0, wall_gflops=95.0, n=1024, reps=5, threads=1)
    keys = ceiling_keys(out, before, after)
    assert keys["ceiling_gflops"] == 100.0  # the better of the two
    assert keys["ceiling_runs"] == {"before": 90.0, "after": 100.0}
    assert keys["update_ceiling_share"] == pytest.approx(1.2)
    assert keys["bf16_ceiling_share"] == pytest.approx(3.0)
    assert out["engines"]["baseline"]["ceiling_share"] == pytest.approx(0.4)
    assert "plain_ceiling_share" not in keys  # the plain engine is a row of its own only
    assert keys["above_ceiling"] == {
        "update_ceiling_share": above_ceiling_reason(fp32),
        "bf16_ceiling_share": above_ceiling_reason(bf16),
    }
    out["engines"]["default"]["gflops"] = 99.0
    assert "update_ceiling_share" not in ceiling_keys(out, before, after)["above_ceiling"]
    assert "nominal" in above_ceiling_reason(fp32) and "bf16" in above_ceiling_reason(bf16)
    assert above_ceiling_reason(None).startswith("unexplained")


def test_targets_are_per_cpu() -> None:
    none = dict.fromkeys(cpuinfo.FEATURES.values(), False)
    avx2 = {**none, "AVX2": True, "FMA": True}
    amx = {**avx2, "AVX-512": True, "AVX512-BF16": True, "AMX-BF16": True}
    assert targets(amx)["update_ms"][:2] == ("<=", 3.5)
    assert "update_speedup" not in targets(amx)
    assert targets(avx2)["update_speedup"][:2] == (">=", 2.5)
    assert "update_ms" not in targets(avx2)
    assert not {"update_ms", "update_speedup"} & set(targets({**avx2, "AVX-512": True}))
    for features in (none, avx2, amx):
        assert targets(features)["default_vs_plain"][:2] == (">=", 1.0)


def test_loop_is_sized_to_its_time_budget() -> None:
    assert loop_steps(quick=False, update_ms=4.0) == (1_000, 2_000)  # AMX: the most
    warmup, steps = loop_steps(quick=False, update_ms=35.0)  # an AVX2-only core
    assert 1_000 <= steps < 2_000 and steps * 36.5e-3 <= 45.0
    assert loop_steps(quick=False, update_ms=500.0)[1] == 300  # never fewer
    assert loop_steps(quick=True, update_ms=35.0)[1] <= 300


def test_bf16_is_not_timed_without_amx(monkeypatch: pytest.MonkeyPatch) -> None:
    """With AMX capped away (as on a CPU without it) the default is the fp32 engine, bf16 is left
    out with the reason, and the plain engine and the yardstick are timed."""
    paper = load_config(PAPER)
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")  # select reads it: an AVX2-only CPU
    sides, skipped, res = update_sides(dataclasses.replace(paper, precision="auto"))
    assert res.precision == "fp32-fast"
    assert sides == {"baseline": None, "plain": "fp32", "default": "auto"}
    assert "emulated" in skipped["bf16"]
    sides, skipped, _ = update_sides(dataclasses.replace(paper, precision="fp32"))
    assert sides == {"baseline": None, "plain": "fp32", "fp32-fast": "fp32-fast"}
    assert set(skipped) == {"default", "bf16"}


def test_the_yardstick_is_the_papers_update() -> None:
    """The yardstick computes the same loss and step as the project's fp32 learner."""
    paper = load_config(str(experiments_dir() / "paper.toml"))
    learner = DQNLearner(dataclasses.replace(paper, precision="fp32"), seed=0)
    yardstick = YardstickUpdate(paper, seed=3)
    with torch.no_grad():  # same parameter order in both: conv1, conv2, fc1, fc2 (w, b)
        for dst, src in zip(
            yardstick.online.parameters(), learner.online.parameters(), strict=True
        ):
            dst.copy_(src)
        for dst, src in zip(
            yardstick.target.parameters(), learner.target.parameters(), strict=True
        ):
            dst.copy_(src)
    assert sum(p.numel() for p in yardstick.online.parameters()) == 185_668
    memory = random_memory(500, 500)
    assert len(memory) == 500
    with torch.random.fork_rng(devices=[]):
        for _ in range(3):
            batch = memory.sample(32)
            want, _ = learner.update(batch)
            got = yardstick.update(batch)
            assert got == pytest.approx(want, rel=1e-5)
    probe = torch.as_tensor(memory.sample(8).obs)
    np.testing.assert_allclose(
        yardstick.online(probe.float() / 255.0).detach().numpy(),
        learner.online(probe).detach().numpy(),
        rtol=1e-5,
        atol=1e-6,
    )
