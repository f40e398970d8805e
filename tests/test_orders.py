"""`dqnrobot bench orders` (dqnrobot/agent/engine/orders/): on a CPU with AMX-BF16 the documented
order of each kernel family's sums gives oneDNN's bits on every probe output, and the rejected
orders do not; the fp32 model of one tile op is the one orders/arithmetic.py describes."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from dqnrobot.agent.engine import orders
from dqnrobot.cli import app
from dqnrobot.errors import DqnRobotError

WHY_NOT = orders.unavailable()
amx_only = pytest.mark.skipif(bool(WHY_NOT), reason=WHY_NOT or "-")


def test_a_tile_op_sums_the_even_and_the_odd_slots_apart_then_adds_them() -> None:
    # 1 + 2^-24 rounds back to 1 (a tie, to even), but 2^-24 + 2^-24 = 2^-23 is one ulp of 1:
    # the running sum loses both small terms, the tile op (odd slots together) keeps them.
    terms = {"a": np.float32(1.0), "b": np.float32(2.0**-24), "d": np.float32(2.0**-24)}
    slots = ("a", "b", None, "d")
    tile = orders.evaluate([("tile", slots)], terms.__getitem__, ())
    run = orders.evaluate(orders.running(slots), terms.__getitem__, ())
    assert tile == np.float32(1.0 + 2.0**-23) and run == np.float32(1.0)
    # "part": the steps from zero, then added; a start value is the accumulator's first value
    part = orders.evaluate([("add", "a"), ("part", orders.running("bd"))], terms.__getitem__, ())
    assert part == tile
    start = orders.evaluate(orders.running("bd"), terms.__getitem__, (), start=np.float32(1.0))
    assert start == run


def test_tiles_pads_the_last_op_with_zero_slots() -> None:
    assert orders.tiles([1, 2, 3], 2) == [("tile", (1, 2)), ("tile", (3, None))]


def test_an_unknown_family_is_one_clear_error() -> None:
    with pytest.raises(DqnRobotError, match="unknown kernel families"):
        orders.bench_orders(only=["conv3 forward"])
    result = CliRunner().invoke(app, ["bench", "orders", "--only", "conv3 forward"])
    assert result.exit_code == 2 and "unknown kernel families" in result.output


# The cheap families at the paper's shapes (a few seconds together), the rest too: every family
# the AMX kernels cover. Small batches where the family's outputs are many.
SIZES = {
    "conv2 forward": {"batch": 8},
    "conv2 input gradient": {"batch": 8},
    "linear forward": {"rounds": 8},
    "linear weight gradient": {"rounds": 4},
    "linear input gradient": {"rounds": 8},
}


@amx_only
@pytest.mark.parametrize("family", list(orders.FAMILIES))
def test_the_documented_order_gives_onednns_bits_and_the_rejected_ones_do_not(
    family: str,
) -> None:
    result = orders.FAMILIES[family](**SIZES.get(family, {}))
    assert result.family == family
    documented = [c for c in result.candidates if c.documented]
    assert len(documented) == 1
    line = orders.describe(result)
    assert result.confirmed, line
    assert any(c.mismatches > 0 for c in result.candidates if not c.documented), line
    # the orders belong to oneDNN's AMX kernels: the operator ran those
    assert result.onednn and all("amx" in impl for impl in result.onednn), result.onednn


@amx_only
def test_the_command_prints_one_line_per_family_and_exits_0_when_all_match() -> None:
    result = CliRunner().invoke(
        app, ["bench", "orders", "--only", "linear forward", "--only", "linear input gradient"]
    )
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[0].startswith("torch ") and len(lines) == 3
    assert lines[1].startswith("linear forward ") and " OK " in lines[1]
    assert "matches: ascending chunks of 32" in lines[1] and "chunks of 16: " in lines[1]


@amx_only
def test_a_documented_order_that_differs_is_said_and_fails_the_command(monkeypatch) -> None:
    real = orders.FAMILIES["linear forward"]

    def swapped(**kwargs: object) -> orders.FamilyResult:
        result = real(rounds=4)
        for c in result.candidates:  # pretend the docs named chunks of 16
            c.documented = c.label == "chunks of 16"
        return result

    monkeypatch.setitem(orders.FAMILIES, "linear forward", swapped)
    assert not orders.bench_orders(only=["linear forward"])
    result = CliRunner().invoke(app, ["bench", "orders", "--only", "linear forward"])
    assert result.exit_code == 1
    assert "DIFFERS  documented (chunks of 16) differs in" in result.output
    assert "matches instead: ascending chunks of 32" in result.output
