"""A wheel (not an editable install) carries the paper's defaults, methods and protocols: installed
into a fresh venv, ``dqnrobot run method-d`` works from a folder that has no ``experiments/``."""

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--set", "warmup_steps=60", "--set", "test_interval=40", "--set", "num_tests=1",
    "--set", "test_max_steps=10", "--set", "replay_capacity=500", "--set", "batch_size=8",
    "--set", "train_max_steps=50",
]  # fmt: skip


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
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    subprocess.run(
        [*pip, "--python", venv / "bin" / "python", "install", "--no-deps", "-q", wheel], check=True
    )
    # The dependencies (torch, ...) come from this venv, after the fresh one's own packages
    purelib = Path(
        subprocess.check_output(
            [
                venv / "bin" / "python",
                "-c",
                "import sysconfig; print(sysconfig.get_paths()['purelib'])",
            ],
            text=True,
        ).strip()
    )
    (purelib / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "DQNROBOT_FUSED": "0"}  # no kernel build for this one run
    where = subprocess.check_output(
        [venv / "bin" / "python", "-c", "import dqnrobot; print(dqnrobot.__file__)"],
        cwd=elsewhere, env=env, text=True,
    )  # fmt: skip
    assert Path(where.strip()).is_relative_to(purelib)  # the wheel's copy, not the checkout
    subprocess.run(
        [venv / "bin" / "dqnrobot", "run", "method-d", "--seeds", "1", "--out", "out",
         "--no-progress", *TINY],
        cwd=elsewhere, env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    assert (elsewhere / "out" / "method-d" / "seed-0" / "DONE").is_file()
