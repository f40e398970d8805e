"""Ray on loopback only: every TCP or UDP socket that a Ray process started by the project (the
backend's local ``ray.init``) or by its tests (tests/ray_cluster_host.py) listens on is bound to
127.0.0.1 or ::1, never to this machine's network address nor to all of its addresses. The test
cluster's own check is in tests/test_ray_cluster.py; the helpers are in tests/ray_listeners.py."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")  # ray brings psutil along (its thirdparty_files)
psutil = pytest.importorskip("psutil")

from ray_listeners import is_loopback, listeners  # noqa: E402 (it needs psutil)

from dqnrobot.experiment.backends import ray as backend  # noqa: E402

#: The backend's local Ray in a process of its own, with one task run (so a worker has started).
LOCAL = """
import sys
from dqnrobot.experiment.backends import ray as backend
assert backend.init(None)
import ray
assert ray.get(ray.remote(num_cpus=0)(lambda: 1).remote()) == 1
print(ray.util.get_node_ip_address(), flush=True)
sys.stdin.read()
ray.shutdown()
"""


def test_the_loopback_check_itself_tells_loopback_from_the_rest() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("::ffff:127.0.0.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("192.0.2.2")


def test_a_cluster_address_on_loopback_is_told_from_the_others() -> None:
    on = ["127.0.0.1:6379", "localhost:6379", "ray://127.0.0.1:10001", "[::1]:6379"]
    off = ["192.0.2.2:6379", "head-node:6379", "auto", "ray://10.0.0.1:10001"]
    assert [backend._on_loopback(a) for a in on + off] == [True] * len(on) + [False] * len(off)


@pytest.mark.slow
def test_the_backends_local_ray_listens_on_loopback_only(tmp_path: Path) -> None:
    log = tmp_path / "local.err"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", LOCAL],
            env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},  # a local one
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
    try:
        line = proc.stdout.readline().strip()
        assert line == "127.0.0.1", line or log.read_text()
        # Ray's processes open their ports while they start: look until the set holds still.
        seen, still = listeners(proc.pid), 0
        for _ in range(120):  # a minute at most: then what is there is checked
            time.sleep(0.5)
            now = listeners(proc.pid)
            still = still + 1 if now == seen else 0
            seen = now
            if still == 3:
                break
        names = {name for _, name, _, _ in seen}
        # the check saw Ray's servers (it would pass on a process that listens on nothing)
        assert {"gcs_server", "raylet"} <= names, seen
        assert [x for x in seen if not is_loopback(x[2])] == [], seen
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
