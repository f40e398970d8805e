"""A run's networks and resume state on disk: the checkpoint a resume starts from
(``checkpoint.pt``) and the published final network (``target.pt``).

Both are read with ``torch.load(weights_only=True)``, which unpickles no code: a checkpoint's
numpy values are encoded as tensors (:func:`to_safe`) and decoded on reading (:func:`from_safe`).
Both are written atomically (:func:`dqnrobot.experiment.files.atomic_write`).
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.files import atomic_write, atomic_write_bytes


def _first_line(e: Exception) -> str:
    """The first line of what torch said about a file it could not read."""
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def atomic_torch_save(path: Path, obj: Any) -> None:
    """``torch.save`` to a temporary file, then moved over ``path``
    (:func:`dqnrobot.experiment.files.atomic_write`); streamed, so a large replay memory is not
    copied in memory."""
    atomic_write(path, lambda f: torch.save(obj, f))


# --- the final network -------------------------------------------------------------------------


def save_target_network(path: Path, state: Mapping[str, torch.Tensor]) -> None:
    """Write a run's final target network as its published form: the weights only, in bfloat16,
    in torch's zip format with every entry deflated (``torch.load(weights_only=True)`` reads it).

    Bfloat16 because the training's own test runs drive the target's bfloat16 copy (the CPU
    engine's ``.to(torch.bfloat16)``, the same bits), and it halves the file
    (docs/choices/analysis.md).

    Args:
        path: the file (``target.pt``).
        state: the network's ``state_dict()`` (float32 tensors).
    """
    half = {k: v.detach().to("cpu", torch.bfloat16).contiguous() for k, v in state.items()}
    raw = io.BytesIO()
    torch.save(half, raw)
    raw.seek(0)
    packed = io.BytesIO()
    with (
        zipfile.ZipFile(raw) as src,
        zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as dst,
    ):
        for item in src.infolist():
            # Keep the entry names and order torch wrote: its reader looks them up by name.
            dst.writestr(item.filename, src.read(item.filename))
    atomic_write_bytes(path, packed.getvalue())


def load_target_network_state(path: Path) -> dict[str, torch.Tensor]:
    """The float32 state dict of a ``target.pt`` (see :func:`save_target_network`).

    Raises:
        DqnRobotError: when the file is missing, unreadable or holds no tensors.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise DqnRobotError(f"missing network file: {path}") from None
    except Exception as e:  # torch raises several types for a truncated or foreign file
        raise DqnRobotError(f"cannot read {path}: {_first_line(e)}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DqnRobotError(f"{path} holds no network weights")
    return {k: v.float() for k, v in state.items()}


# --- checkpoints -------------------------------------------------------------------------------

_NP_TAG = "__ndarray__"


def to_safe(obj: Any) -> Any:
    """Make ``obj`` loadable by ``torch.load(weights_only=True)``: numpy arrays become tagged
    tensors, numpy scalars become Python scalars; dicts, lists, tuples and tensors pass through.

    Args:
        obj: nested dicts / lists / tuples of numbers, strings, None, tensors and numpy values.
    """
    if isinstance(obj, np.ndarray):
        # Copy, so the tensor never aliases a buffer that the caller keeps mutating.
        tensor = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {_NP_TAG: tensor, "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {k: to_safe(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(to_safe(v) for v in obj)
    if isinstance(obj, list):
        return [to_safe(v) for v in obj]
    return obj


def from_safe(obj: Any) -> Any:
    """The inverse of :func:`to_safe`: tagged tensors become numpy arrays again."""
    if isinstance(obj, Mapping):
        if _NP_TAG in obj:
            return obj[_NP_TAG].numpy().astype(obj["dtype"], copy=True)
        return {k: from_safe(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(from_safe(v) for v in obj)
    if isinstance(obj, list):
        return [from_safe(v) for v in obj]
    return obj


def save_checkpoint(path: Path, state: Mapping[str, Any]) -> None:
    """Write a resume state atomically (see :func:`to_safe` for what it may hold).

    Args:
        path: usually ``<run dir>/checkpoint.pt``.
        state: the resume state.
    """
    atomic_torch_save(path, to_safe(dict(state)))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        DqnRobotError: naming the file, when it is truncated, corrupt or not a checkpoint. A bad
            checkpoint is never a reason to start afresh silently: that would throw away a run.
    """
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ... here
        raise DqnRobotError(
            f"checkpoint {path} is corrupt or truncated ({_first_line(e)}); move it away to "
            f"restart the run from scratch, or use --force"
        ) from None
    if not isinstance(state, dict) or "step" not in state:
        raise DqnRobotError(f"checkpoint {path} is not a dqnrobot checkpoint")
    return from_safe(state)
