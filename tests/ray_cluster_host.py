"""A local two-node Ray cluster for tests/test_ray_cluster.py, run in its own process (under
``unshare --mount`` where the test can, so that the nodes cannot see the driver's results folder).

Usage: ``python ray_cluster_host.py HIDDEN PRIVATE``. With PRIVATE = 1 it first mounts an empty
tmpfs over HIDDEN (in its own mount namespace: the nodes see that, the driver the real folder).
Both nodes listen on loopback only (127.0.0.1), without a dashboard. Prints one JSON line
(address, head and worker node ids, the worker node's raylet pid), then
obeys lines on stdin: ``remove`` (kill the worker node's processes, all of them, as a machine
that dies takes them with it), ``ls`` (a JSON list of the files the nodes see under HIDDEN); end of
input shuts the cluster down.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any


def _remove(cluster: Any, worker: Any, raylet: int) -> None:
    """Kill the worker node's processes, all of them, as a machine that dies takes them along.

    ``remove_node`` kills the node's own Ray processes (its raylet first) but not the task workers
    under the raylet: a running worker exits by itself once it sees its raylet gone, but one the
    test has frozen (SIGSTOP) cannot. What killed such a worker was only the kernel's rule for an
    orphaned process group (each worker leads its own): when the raylet dies, a group with a
    member already *stopped* gets SIGHUP and SIGCONT. A SIGSTOP lands asynchronously, and on a
    loaded machine the worker's stop could still be under way when the raylet died: then no
    SIGHUP came, the worker stopped just after and lived on, frozen, with its sockets open, so
    that the driver's call to it neither failed nor answered and the driver never heard that its
    task was lost (seen: the test hung in 2 of 5 runs beside two trainings). So the rest of the
    node's processes are killed here too; psutil checks each one's start time first, so a
    reused pid is never hit."""
    import psutil  # ray's own copy (its thirdparty_files), on the path once ray is imported

    tree = psutil.Process(raylet).children(recursive=True)
    cluster.remove_node(worker, allow_graceful=False)
    for proc in tree:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()


def main() -> None:
    hidden, private = Path(sys.argv[1]), sys.argv[2] == "1"
    if private:
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(hidden)], check=True)
    from ray.cluster_utils import Cluster

    # Loopback only: the nodes' servers listen on 127.0.0.1, never on this machine's network
    # address (RayParams keeps it as given; `ray start --node-ip-address 127.0.0.1` would not).
    node = {"num_cpus": 1, "object_store_memory": 80 << 20, "node_ip_address": "127.0.0.1"}
    cluster = Cluster(
        initialize_head=True,
        head_node_args={**node, "include_dashboard": False},
        enable_token_auth=False,
    )
    worker = cluster.add_node(**node)
    cluster.wait_for_nodes()
    raylet = worker.all_processes["raylet"][0].process.pid
    ids = {"head": cluster.head_node.unique_id, "worker": worker.unique_id, "raylet": raylet}
    print(json.dumps({"address": cluster.address, **ids}), flush=True)
    try:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "remove":
                _remove(cluster, worker, raylet)
                print("removed", flush=True)
            elif cmd == "ls":
                print(json.dumps(sorted(str(p) for p in hidden.rglob("*"))), flush=True)
    finally:
        cluster.shutdown()


if __name__ == "__main__":
    main()
