"""Rewrite published train logs (``train.csv.xz``) written before the loop kept float32 digits.

Until 2026-12-16 the loop wrote a train log's ``mean_loss`` and ``mean_max_q`` with float64's
17 digits and ``wall_time`` with a clock's; it now writes ``layout.as_float32`` digits and
milliseconds (``layout.WALL_TIME_DECIMALS``). This gives an older published log the same form,
halving it (62 -> 34 KB for a 110,000-step run), for the 60 MB of published results. Nothing a
report, a figure or ``evaluate`` reads comes from a train log; every other column stays byte for
byte, and a log already in the new form is left as it is.

    .venv/bin/python scripts/compact_train_logs.py results/studies/era   # any folder of runs
"""

from __future__ import annotations

import csv
import io
import lzma
import sys
from pathlib import Path

from dqnrobot import layout
from dqnrobot.experiment import store

FLOAT32_COLUMNS = ("mean_loss", "mean_max_q")


def compact(text: str) -> str:
    """The same log with float32 digits and millisecond wall times."""
    rows = list(csv.reader(io.StringIO(text)))
    header = rows[0]
    if tuple(header) != layout.TRAIN_COLUMNS:
        raise SystemExit(f"not a train log: header {header}")
    f32 = [header.index(c) for c in FLOAT32_COLUMNS]
    wall = header.index("wall_time")
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for row in rows[1:]:
        for i in f32:
            row[i] = repr(layout.as_float32(float(row[i]))) if row[i] else ""
        row[wall] = repr(round(float(row[wall]), layout.WALL_TIME_DECIMALS))
        writer.writerow(row)
    return out.getvalue()


def main(folders: list[str]) -> None:
    for folder in folders:
        for path in sorted(Path(folder).rglob(layout.TRAIN_CSV + ".xz")):
            if path.parent.is_symlink():
                continue  # a linked run is compacted where it lives
            text = lzma.decompress(path.read_bytes()).decode()
            new = compact(text)
            if new == text:
                continue
            kept = [
                i
                for i, c in enumerate(layout.TRAIN_COLUMNS)
                if c not in (*FLOAT32_COLUMNS, "wall_time")
            ]
            old_rows, new_rows = text.splitlines(), new.splitlines()
            assert len(old_rows) == len(new_rows), path
            for a, b in zip(old_rows, new_rows, strict=True):
                assert [a.split(",")[i] for i in kept] == [b.split(",")[i] for i in kept], path
            store.atomic_write_bytes(path, lzma.compress(new.encode(), preset=9))
            print(f"{path}: {len(text):,} -> {len(new):,} characters")


if __name__ == "__main__":
    main(sys.argv[1:])
