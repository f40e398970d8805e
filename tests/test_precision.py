"""``precision = "auto"``: the engine chosen per CPU, recorded in config.json, and pinned for the
whole life of a run (a run made with one precision is skipped or resumed with it, wherever)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from protocols import ONE_TEST_NO_PROBE

from dqnrobot import layout
from dqnrobot.agent.engine import cpuinfo, select
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.config import load_config
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.loop import train_seed
from dqnrobot.experiment.precision import pin_precision
from dqnrobot.experiment.runner import run_methods

TINY = ONE_TEST_NO_PROBE


def _record(rdir: Path) -> dict:
    return json.loads((rdir / layout.CONFIG_JSON).read_text())


def test_auto_is_bf16_exactly_where_its_update_runs_natively() -> None:
    native, why = select.native_bf16_update()
    got = select.resolve_precision("auto")
    assert got.precision == ("bf16" if native else "fp32-fast") and got.why == why
    assert select.resolve_precision("auto", "cuda").precision == "fp32"
    for forced in ("bf16", "fp32-fast", "fp32"):
        assert select.resolve_precision(forced).precision == forced
    with pytest.raises(ValueError, match="fp16"):
        select.resolve_precision("fp16")


@pytest.mark.parametrize(
    "env",
    [
        {"ONEDNN_MAX_CPU_ISA": "AVX2"},
        {"ATEN_CPU_CAPABILITY": "avx2"},
        {"DQNROBOT_AMX": "0"},
    ],
)
def test_a_capped_isa_counts_as_a_cpu_without_amx(monkeypatch, env: dict[str, str]) -> None:
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert not cpuinfo.cpu_features()["AMX-BF16"]
    got = select.resolve_precision("auto")
    assert got.precision == "fp32-fast" and "AMX-BF16" in got.why
    learner = DQNLearner(load_config("method-d"), seed=0)
    assert learner.config.precision == "fp32-fast"
    assert learner.engine.describe()["name"] == "cpu-fp32"


def test_a_run_records_what_auto_gave_it(tmp_path: Path) -> None:
    config = load_config("method-b", None, TINY)
    assert config.precision == "auto"  # the default (experiments/paper.toml)
    rdir = train_seed(config, 0, tmp_path / "method-b" / "seed-0")
    record = _record(rdir)
    want = select.resolve_precision("auto")
    assert record["config"]["precision"] == want.precision
    engine = record["engine"]
    assert engine["requested"] == "auto" and engine["precision"] == want.precision
    assert engine["why"] == want.why
    assert engine["name"] == {"bf16": "cpu-bf16", "fp32-fast": "cpu-fp32"}[want.precision]


def test_auto_keeps_the_precision_a_run_began_with(tmp_path: Path) -> None:
    # A finished run of another precision than this machine's choice (as the published bf16
    # runs are on a CPU without AMX): "auto" skips it as its own, an explicit other precision
    # is refused, and pinning reads the record without touching the folder.
    other = "fp32" if select.resolve_precision("auto").precision != "fp32" else "fp32-fast"
    run_methods(["method-b"], [0], out=tmp_path, overrides=[*TINY, f"precision={other!r}"])
    rdir = layout.run_dir(tmp_path, "method-b", 0)
    before = {p.name: p.read_bytes() for p in rdir.iterdir() if p.is_file()}
    assert _record(rdir)["config"]["precision"] == other

    assert run_methods(["method-b"], [0], out=tmp_path, overrides=TINY, progress=False) == []
    auto = load_config("method-b", None, TINY)
    assert pin_precision(auto, rdir).precision == other
    assert pin_precision(auto, tmp_path / "nowhere").precision == "auto"
    assert pin_precision(auto, tmp_path / "nowhere", "cpu").precision == (
        select.resolve_precision("auto").precision
    )
    forced = "bf16" if other != "bf16" else "fp32"
    with pytest.raises(DqnRobotError, match=rf"precision \('{other}' -> '{forced}'\)"):
        run_methods(["method-b"], [0], out=tmp_path, overrides=[*TINY, f"precision={forced!r}"])
    assert {p.name: p.read_bytes() for p in rdir.iterdir() if p.is_file()} == before


def test_the_quick_runs_seeds_follow_the_engine_this_cpu_runs(monkeypatch) -> None:
    import subprocess
    import sys

    from dqnrobot.experiment import quick_seeds

    here = select.resolve_precision("auto").precision
    seeds, why = quick_seeds.quick_seeds()
    assert seeds == (5 if here == "bf16" else 1) and here in why
    # what the Makefile reads: the number alone on standard output, the reason on standard error
    done = subprocess.run(
        [sys.executable, "-m", "dqnrobot.experiment.quick_seeds"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert done.stdout == f"{seeds}\n" and why in done.stderr
    # and on the other kind of CPU, the other number
    other = "fp32-fast" if here == "bf16" else "bf16"
    monkeypatch.setattr(
        quick_seeds, "resolve_precision", lambda *a: select.Resolution(other, "auto", "a test")
    )
    assert quick_seeds.quick_seeds()[0] == (1 if other == "fp32-fast" else 5)
