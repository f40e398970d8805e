"""The run's record: config.json (the exact config a run was trained with, and what produced it),
its seal, the identity a checkpoint carries, and whether a run folder belongs to a config.

One digest recipe serves both the seal and the identity: :func:`sha256_json`, the sha256 of the
document as JSON with sorted keys (the form config.json is written in, without its indentation).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from dqnrobot.config import config_as_run
from dqnrobot.errors import DqnRobotError
from dqnrobot.layout import CONFIG_JSON, is_done

#: The key of config.json that holds :func:`sha256_json` of the rest of the document.
DIGEST_KEY = "digest"


def sha256_json(obj: Any) -> str:
    """The hex sha256 of ``obj`` as JSON with sorted keys (``json.dumps``' default separators).

    Args:
        obj: a JSON-able document (dicts, lists, strings, numbers, booleans, None).
    """
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode("utf-8")).hexdigest()


def _seal(record: Mapping[str, Any]) -> str:
    """The digest of a config record without its digest key."""
    return sha256_json({k: v for k, v in record.items() if k != DIGEST_KEY})


def config_record(
    config: dict[str, Any],
    method: str,
    seed: int,
    protocol: str | None,
    engine: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The content of config.json: the resolved config with what produced it, sealed.

    Args:
        config: ``Config.to_dict()``.
        method: the method's results-folder name.
        seed: the run's seed.
        protocol: the protocol overlay's name, or None.
        engine: what computed the networks (``learner.engine.describe()``), if known.
    """
    try:
        pkg_version = version("dqnrobot")
    except PackageNotFoundError:  # running from a checkout that was never installed
        pkg_version = "unknown"
    record = {
        "method": method,
        "seed": seed,
        "version": pkg_version,
        "protocol": protocol,
        "config": dict(config),
    }
    if engine is not None:
        record["engine"] = engine
    # A seal over the rest, so that a hand edit is refused (read_config_record).
    record[DIGEST_KEY] = _seal(record)
    return record


def read_config_record(rdir: Path) -> dict[str, Any] | None:
    """The config.json of a run folder, or None when there is none.

    A record without a digest (written before digests existed) is read as it is.

    Raises:
        DqnRobotError: when config.json exists but is not valid JSON, or was edited by hand (its
            content no longer matches its digest).
    """
    path = Path(rdir) / CONFIG_JSON
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DqnRobotError(f"{path} is not valid JSON ({e}); move the run folder away") from None
    if not isinstance(record, dict):
        raise DqnRobotError(f"{path} is not a run's config record; move the run folder away")
    digest = record.get(DIGEST_KEY)
    if digest is not None and digest != _seal(record):
        raise DqnRobotError(
            f"{path} was edited by hand (its content no longer matches the digest written with "
            f"it), so it no longer says what the run was trained with; put the original back, "
            f"or use --force to move the run aside and train afresh"
        )
    return record


def run_identity(method: str, seed: int, config: Mapping[str, Any]) -> dict[str, Any]:
    """What a checkpoint records of the run that wrote it: method, seed and a digest of the
    config (:func:`dqnrobot.experiment.faults.check_resume` compares it).

    Args:
        method: the method's results-folder name.
        seed: the run's seed.
        config: the config the run was made with (its config.json's ``"config"``).
    """
    return {"method": method, "seed": seed, "config": sha256_json(dict(config))}


def config_mismatch(rdir: Path, config: dict[str, Any], seed: int) -> str | None:
    """Why the run in ``rdir`` does not belong to ``config``, or None when it does.

    Resuming with other settings would mix two configs in one run's curves, and a finished run
    of another config must not be skipped as if it were this one.

    Args:
        rdir: the run folder (it need not exist).
        config: ``Config.to_dict()`` of the config asked for.
        seed: the seed asked for.

    Raises:
        DqnRobotError: :func:`read_config_record`'s.
    """
    record = read_config_record(rdir)
    if record is None:
        return None
    # A key added after the run was made did not exist then: the run ran with the behaviour
    # before it (config.BEFORE_THE_KEY), so it matches a config that asks for that.
    old = config_as_run(record.get("config", {}))
    diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
    if record.get("seed") != seed:
        diff.insert(0, "seed")
    if not diff:
        return None
    shown = ", ".join(f"{k} ({old.get(k)!r} -> {config.get(k)!r})" for k in diff[:3])
    more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
    state = "a finished" if is_done(rdir) else "an unfinished"
    return f"{rdir} holds {state} run with another config: {shown}{more}"
