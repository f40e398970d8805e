"""A wheel (not an editable install) carries the paper's defaults, methods and protocols and
declares its dependencies: installed with them into a fresh venv, which borrows nothing from the
checkout's, ``dqnrobot run method-d`` works from a folder that has no ``experiments/``."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from protocols import ONE_SHORT_TEST, as_sets

ROOT = Path(__file__).resolve().parents[1]


def _torch_pin() -> str:
    """The Makefile's torch requirement (a CPU build here): installed first, as ``make install``
    does, so that the wheel's "torch" range is met and pip never resolves a CUDA build of
    several GB."""
    found = re.search(r"^TORCH\s*:=\s*(\S+)", (ROOT / "Makefile").read_text(), re.MULTILINE)
    assert found, "the Makefile names no TORCH pin"
    return found.group(1)


@pytest.mark.skipif(sys.platform == "win32", reason="venv layout of POSIX")
def test_a_wheel_in_a_fresh_venv_runs_a_method_from_another_folder(tmp_path: Path) -> None:
    # Build from a copy, so the checkout gets no build/ folder
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        symlinks=True,
        ignore=shutil.ignore_patterns(
            ".venv", ".git", "build", "results", "*.egg-info", "__pycache__"
        ),
    )
    pip = [sys.executable, "-m", "pip"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", tmp_path / "wheel", src],
        check=True,
    )
    (wheel,) = (tmp_path / "wheel").glob("dqnrobot-*.whl")
    venv = tmp_path / "venv"
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    # This venv's pip installs into the fresh one (no pip of its own to install first), from the
    # same indexes and cache; --no-compile: no .pyc for torch's thousands of modules (Python
    # compiles what it imports).
    install = [*pip, "--python", python, "install", "-q", "--no-compile"]
    subprocess.run([*install, _torch_pin()], check=True)
    subprocess.run([*install, wheel], check=True)  # the wheel and its declared dependencies
    purelib = Path(
        subprocess.check_output(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True
        ).strip()
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "DQNROBOT_KERNELS": "0"}  # no kernel build for this one run
    where = subprocess.check_output(
        [python, "-c", "import dqnrobot, torch; print(dqnrobot.__file__); print(torch.__file__)"],
        cwd=elsewhere, env=env, text=True,
    ).split()  # fmt: skip
    # the wheel's copy, not the checkout; and torch of the fresh venv's own, not this venv's
    assert all(Path(w).is_relative_to(purelib) for w in where), where
    subprocess.run(
        [venv / "bin" / "dqnrobot", "run", "method-d", "--seeds", "1", "--out", "out",
         "--no-progress", *as_sets(ONE_SHORT_TEST)],
        cwd=elsewhere, env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    assert (elsewhere / "out" / "method-d" / "seed-0" / "DONE").is_file()
