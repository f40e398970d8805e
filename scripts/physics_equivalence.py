"""Does this checkout's pymunk physics move the robot exactly as another revision's did?

A change to dqnrobot/world/physics.py that should keep every published run's bits (a faster
reset, a tidier substep) is checked here against the revision before it: both Physics classes
drive the same random actions from the same starts, with resets, snapshot restores in contact
with walls, and the era's slipping wheels, and every pose, velocity, contact flag and remembered
wall normal must agree bit for bit. Run from the repository root:

    .venv/bin/python scripts/physics_equivalence.py f63f555          # against that revision
    .venv/bin/python scripts/physics_equivalence.py HEAD --episodes 50
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np

from dqnrobot.world import physics as ours
from dqnrobot.world.track import load_track

#: (wheel_slip, wall_contact): ours as published, the era's wheels and walls, slip alone.
WHEELS = [(0.0, "slide"), (0.1, "stop"), (0.1, "slide")]


def physics_at(rev: str) -> ModuleType:
    """dqnrobot/world/physics.py as it was at git revision ``rev``, imported as a module."""
    source = subprocess.run(
        ["git", "show", f"{rev}:dqnrobot/world/physics.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp()) / "physics_then.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("dqnrobot.world.physics_then", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def compare(then: ModuleType, course: str, slip: float, contact: str, episodes: int) -> str:
    """Drive both physics side by side; raise at the first difference, else a one-line tally."""
    track = load_track(course)
    a = then.Physics(track.walls, wheel_slip=slip, wall_contact=contact)
    b = ours.Physics(track.walls, wheel_slip=slip, wall_contact=contact)
    rng = np.random.default_rng(1)
    slip_a, slip_b = np.random.default_rng(2), np.random.default_rng(2)
    steps = contacts = doubles = restores = 0
    for episode in range(episodes):
        pose = track.train_starts[int(rng.integers(len(track.train_starts)))]
        a.reset(*pose)
        b.reset(*pose)
        for k in range(int(rng.integers(1, 60))):
            action = int(rng.integers(4))
            hit = a.step(action, rng=slip_a)
            if hit != b.step(action, rng=slip_b) or a.state() != b.state():
                raise SystemExit(f"{course} {slip} {contact}: differ at episode {episode} step {k}")
            if a.contact_normals != b.contact_normals:
                raise SystemExit(f"{course} {slip} {contact}: normals differ, episode {episode}")
            steps, contacts = steps + 1, contacts + hit
            doubles += len(a.contact_normals) >= 2
            if k % 17 == 5:  # a restore, often in contact with a wall
                state, normals = a.state(), a.contact_normals
                for p in (a, b):
                    p.set_state(state)
                    p.contact_normals = normals
                restores += 1
    return (
        f"{course:8s} slip {slip} {contact:5s}: {steps} steps, {contacts} in contact "
        f"({doubles} with two walls), {restores} restores: identical"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the git revision to compare with")
    parser.add_argument("--episodes", type=int, default=300, help="episodes per course and wheels")
    args = parser.parse_args()
    then = physics_at(args.rev)
    for slip, contact in WHEELS:
        for course in ("figure8", "concave"):
            print(compare(then, course, slip, contact, args.episodes), flush=True)


if __name__ == "__main__":
    main()
