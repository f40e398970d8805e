"""Live curves of a run in TensorBoard (``dqnrobot run --tensorboard``), beside its CSV logs.

One event file per run, in the run folder itself (:data:`dqnrobot.layout.EVENTS_FILE`), so
``tensorboard --logdir results/`` shows every method and seed side by side, each run named
``<method>/seed-<k>``. Every point's step is the environment step (warm-up included), as the
CSVs count it:

* per learning episode (train.csv's row): ``rollout/ep_return``, ``rollout/ep_length``,
  ``rollout/ep_collisions``;
* per logging interval (every :data:`LOG_EVERY` steps and at each test): ``train/loss`` and
  ``train/mean_max_q`` (means over the interval's minibatch updates; none in the warm-up),
  ``rollout/exploration_rate`` (epsilon of the interval's last action: 1 in the warm-up, whose
  actions are uniform) and ``time/steps_per_s`` (environment steps, each with its update after
  the warm-up, per second of wall time, the tests and checkpoints left out);
* per test (evals.csv's row): ``test/reward`` (the paper's one-start test run), ``test/steps``,
  ``test/collided``, ``test/reuse_fired`` and, where the run probes, ``test/probe_mean`` (the
  probe's mean over the starts that need no reversing, the measure of claims C1-C4) and
  ``test/probe_mean_all`` (over every start).

Why it changes no bit of the run: the writer only reads numbers the loop has already computed;
it draws no random number, calls no network and changes no counter the checkpoint holds.

Why a resumed run continues the same curves: an interval also ends at every test, so a process
that resumes from a test's checkpoint starts a fresh interval exactly where the one before it
did; every point up to the test is on disk before the checkpoint is written (:meth:`flush`); and
on resume the event file is cut back after its last record at or before the checkpoint's step,
as the CSVs are cut to their recorded lengths (a killed process may have written points past it,
or half a record). The file is written record by record in this process (no writer thread), with
TensorBoard's own record format (:class:`tensorboard.summary.writer.record_writer.RecordWriter`).
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c
from tensorboard.summary.writer.record_writer import RecordWriter

from dqnrobot import layout

#: Steps per logging interval (CleanRL's dqn.py writes its losses every 100 steps).
LOG_EVERY = 100

# A record of the TFRecord format: uint64 length, uint32 masked CRC of the length, the data,
# uint32 masked CRC of the data (little-endian).
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")


def read_records(path: Path) -> list[tuple[int, event_pb2.Event]]:
    """Every whole, intact record of an event file with the byte offset where it ends.

    Reading stops at the first record that is cut short or fails its checksums (what a killed
    process leaves at the end), so what is returned is the part of the file worth keeping.

    Args:
        path: the event file.
    """
    data = Path(path).read_bytes()
    out: list[tuple[int, event_pb2.Event]] = []
    pos = 0
    while pos + _HEADER.size <= len(data):
        length, length_crc = _HEADER.unpack_from(data, pos)
        if masked_crc32c(data[pos : pos + 8]) != length_crc:
            break
        start, end = pos + _HEADER.size, pos + _HEADER.size + length
        if end + _FOOTER.size > len(data):
            break
        body = data[start:end]
        if masked_crc32c(body) != _FOOTER.unpack_from(data, end)[0]:
            break
        pos = end + _FOOTER.size
        out.append((pos, event_pb2.Event.FromString(body)))
    return out


def cut_back(path: Path, step: int) -> None:
    """Cut the event file ``path`` back to its records of steps ``<= step`` (the resume's).

    The points are written in the order of their steps, so this keeps a prefix of the file.

    Args:
        path: the event file; nothing happens when it does not exist.
        step: the step of the checkpoint the run resumes from.
    """
    path = Path(path)
    if not path.is_file():
        return
    keep = 0
    for end, event in read_records(path):
        if event.step > step:
            break
        keep = end
    if path.stat().st_size > keep:
        with open(path, "r+b") as f:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())


class LiveCurves:
    """The TensorBoard event file of one run (see the module's docstring for its scalars).

    Points are appended to the file as it is: the loop has removed it for a fresh run, or cut
    it back to the checkpoint's step for a resumed one (:func:`cut_back`), as it does its CSVs.

    Args:
        run_dir: the run folder; the file is :data:`dqnrobot.layout.EVENTS_FILE` in it.
        start_step: the step this process starts at (0, or the checkpoint's).
        warmup_steps: the config's warm-up (epsilon is 1 up to it).
        epsilon: the config's epsilon after the warm-up.
    """

    def __init__(self, run_dir: Path, start_step: int, warmup_steps: int, epsilon: float) -> None:
        self.path = Path(run_dir) / layout.EVENTS_FILE
        self.warmup_steps = warmup_steps
        self.epsilon = epsilon
        fresh = not self.path.is_file() or self.path.stat().st_size == 0
        self._file = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._writer = RecordWriter(self._file)
        if fresh:
            # Every event file starts with its version, as TensorBoard's own writers do.
            self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))
        self._start_interval(start_step)

    # --- what the loop calls -------------------------------------------------------------------

    def update(self, loss: float, max_q: float) -> None:
        """Count one minibatch update into the interval under way.

        Args:
            loss: the update's loss.
            max_q: its minibatch's mean max Q.
        """
        self._loss += loss
        self._max_q += max_q
        self._updates += 1

    def step(self, step: int) -> None:
        """Called after every environment step: ends the interval at each :data:`LOG_EVERY`.

        Args:
            step: the environment steps taken so far.
        """
        if step % LOG_EVERY == 0:
            self._end_interval(step)

    def episode(self, step: int, ep_return: float, length: int, collisions: int) -> None:
        """One learning episode (train.csv's row).

        Args:
            step: the step at which it ended.
            ep_return: its return.
            length: its steps.
            collisions: 1 when it ended on a wall, else 0.
        """
        self._scalars(
            step,
            {
                "rollout/ep_return": ep_return,
                "rollout/ep_length": length,
                "rollout/ep_collisions": collisions,
            },
        )

    def test(self, step: int, values: Mapping[str, float]) -> None:
        """One test (evals.csv's row): ends the interval, writes ``test/<name>`` for each of
        ``values`` and puts everything so far on disk, before the loop writes its checkpoint.

        Args:
            step: the test's step.
            values: ``reward``, ``steps``, ``collided``, ``reuse_fired`` and, with the probe,
                ``probe_mean`` and ``probe_mean_all``.
        """
        self._end_interval(step)
        self._scalars(step, {f"test/{k}": v for k, v in values.items()})
        self.flush()

    def restart_clock(self) -> None:
        """Start the interval's clock again after a test and its checkpoint, so that
        ``time/steps_per_s`` measures training steps only."""
        self._since_time = time.monotonic()

    def flush(self) -> None:
        """Put every point written so far on disk."""
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        """Flush and close the file (the loop's end, or an error on the way)."""
        if not self._file.closed:
            self.flush()
            self._file.close()

    def __enter__(self) -> LiveCurves:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- helpers -------------------------------------------------------------------------------

    def _start_interval(self, step: int) -> None:
        self._since_step, self._since_time = step, time.monotonic()
        self._loss, self._max_q, self._updates = 0.0, 0.0, 0

    def _end_interval(self, step: int) -> None:
        if step == self._since_step:
            return  # empty: the test of a step that also ended an interval
        values = {
            "rollout/exploration_rate": 1.0 if step <= self.warmup_steps else self.epsilon,
        }
        seconds = time.monotonic() - self._since_time
        if seconds > 0:
            values["time/steps_per_s"] = (step - self._since_step) / seconds
        if self._updates:
            values["train/loss"] = self._loss / self._updates
            values["train/mean_max_q"] = self._max_q / self._updates
        self._scalars(step, values)
        self._start_interval(step)

    def _scalars(self, step: int, values: Mapping[str, float]) -> None:
        summary = summary_pb2.Summary(
            value=[
                summary_pb2.Summary.Value(tag=k, simple_value=float(v)) for k, v in values.items()
            ]
        )
        self._write(event_pb2.Event(wall_time=time.time(), step=step, summary=summary))

    def _write(self, event: event_pb2.Event) -> None:
        self._writer.write(event.SerializeToString())
