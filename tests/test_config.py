"""The config layer: paper defaults, method chains, protocol overlays, --set, validation."""

import tomllib
from pathlib import Path

import pytest

from dqnrobot.config import Config, experiments_dir, known_methods, load_config, parse_set
from dqnrobot.errors import DqnRobotError


def test_paper_defaults_are_the_papers_values():
    c = load_config("method-b")
    assert (c.warmup_steps, c.test_interval, c.target_update_interval) == (10_000, 5_000, 5_000)
    assert (c.replay_capacity, c.batch_size, c.epsilon) == (100_000, 32, 0.2)
    assert (c.ps_k, c.ps_alpha, c.ps_reward, c.reuse_threshold) == (5, 0.7, -20.0, 0.3)
    assert c.total_steps == 10_000 + 50 * 5_000


def test_methods_switch_only_what_they_add():
    a, b, c, d = (load_config(f"method-{m}") for m in "abcd")
    assert (a.camera, b.camera) == ("nobody", "body")
    assert not b.best_target_reuse and c.best_target_reuse and d.best_target_reuse
    assert not c.profit_sharing and d.profit_sharing
    e, f = load_config("method-e"), load_config("method-f")
    assert e.double_dqn and e.profit_sharing and not d.double_dqn
    assert f.ps_until_test == 20 and d.ps_until_test == 0
    # everything a method does not name stays the paper's default
    assert {k: v for k, v in a.to_dict().items() if k != "camera"} == {
        k: v for k, v in b.to_dict().items() if k != "camera"
    }
    assert set(known_methods()) >= {f"method-{m}" for m in "abcdef"}


def test_protocol_overlay_and_set_apply_in_order():
    quick = tomllib.loads((experiments_dir() / "quick.toml").read_text())
    overlaid = load_config("method-d", "quick")
    assert overlaid.num_tests == quick["num_tests"] != load_config("method-d").num_tests
    c = load_config("method-d", "quick", ["num_tests=3", "camera=nobody", "gamma=0.5"])
    assert c.num_tests == 3 and c.camera == "nobody"  # --set after the overlay
    assert c.gamma == 0.5 and c.profit_sharing
    assert isinstance(load_config("method-d", None, ["learning_rate=1"]).learning_rate, float)


def test_a_user_method_file_extends_a_shipped_one(tmp_path: Path):
    p = tmp_path / "mine.toml"
    p.write_text('extends = "method-d"\nps_k = 3\n')
    c = load_config(str(p))
    assert c.ps_k == 3 and c.profit_sharing and c.best_target_reuse


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["gama=0.9"], "did you mean 'gamma'"),
        (["ps_alpha=1.0"], "ps_alpha"),
        (["ps_k=0"], "ps_k"),
        (["reuse_threshold=1.5"], "reuse_threshold"),
        (["warmup_steps=-5"], "warmup_steps"),
        (["batch_size=20000"], "batch_size"),
        (["camera=side"], "camera"),
        (["ps_k=2.5"], "ps_k must be int"),
        (["epsilon"], "KEY=VALUE"),
    ],
)
def test_bad_values_name_the_key(overrides, message):
    with pytest.raises(DqnRobotError, match=message):
        load_config("method-d", None, overrides)


def test_unknown_names_and_bad_files(tmp_path: Path):
    with pytest.raises(DqnRobotError, match="known: .*method-a"):
        load_config("method-z")
    bad = tmp_path / "bad.toml"
    bad.write_text("extends = 'method-d'\nps_k = = 3\n")
    with pytest.raises(DqnRobotError, match="malformed TOML"):
        load_config(str(bad))
    typo = tmp_path / "typo.toml"
    typo.write_text("extends = 'method-d'\nprofit_sharring = true\n")
    with pytest.raises(DqnRobotError, match="did you mean 'profit_sharing'"):
        load_config(str(typo))


def test_parse_set_reads_toml_values():
    assert parse_set("double_dqn=true") == ("double_dqn", True)
    assert parse_set("learning_rate=1e-4") == ("learning_rate", 1e-4)
    assert parse_set("camera=nobody") == ("camera", "nobody")


def test_config_is_frozen():
    c = load_config("method-a")
    assert isinstance(c, Config)
    with pytest.raises(AttributeError):
        c.gamma = 0.1  # type: ignore[misc]
