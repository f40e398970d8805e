"""A run's precision: ``precision = "auto"`` pinned to one engine for the whole life of a run.

"auto" means this machine's choice (agent/engine/select.py) for a run that starts here. A run
that already began keeps the precision its config.json records, wherever it is resumed, skipped
or checked: a run must not switch engines halfway, and a finished run (the published ones among
them, bf16 on an AMX machine) stays the same run for "auto" on any CPU.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dqnrobot.config import Config
from dqnrobot.experiment.record import read_config_record


def recorded_precision(run_dir: Path) -> str | None:
    """The precision the run in ``run_dir`` was made with (its config.json), or None."""
    record = read_config_record(run_dir)
    if record is None:
        return None
    precision = record.get("config", {}).get("precision")
    return precision if isinstance(precision, str) else None


def pin_precision(config: Config, run_dir: Path, device_type: str | None = None) -> Config:
    """``config`` with precision "auto" replaced by the run's own precision.

    Args:
        config: the run's config; returned unchanged unless its precision is "auto".
        run_dir: the run's folder; its config.json, if any, decides.
        device_type: where the run computes (``"cpu"``, ``"cuda"``): with no record, "auto"
            becomes this machine's choice for it; None leaves "auto" for the machine that trains
            (the driver of a Ray cluster plans runs that other machines train).
    """
    if config.precision != "auto":
        return config
    precision = recorded_precision(run_dir)
    if precision == "auto":  # a record written with "auto" itself (by hand): it stays so
        return config
    if precision is None and device_type is not None:
        from dqnrobot.agent.engine.select import resolve_precision

        precision = resolve_precision("auto", device_type).precision
    return dataclasses.replace(config, precision=precision) if precision else config
