"""A local two-node Ray cluster for tests/test_ray_cluster.py, run in its own process (under
``unshare --mount`` where the test can, so that the nodes cannot see the driver's results folder).

Usage: ``python ray_cluster_host.py HIDDEN PRIVATE``. With PRIVATE = 1 it first mounts an empty
tmpfs over HIDDEN (in its own mount namespace: the nodes see that, the driver the real folder).
Both nodes listen on loopback only (127.0.0.1), without a dashboard. Prints one JSON line
(address, head and worker node ids, the worker node's raylet pid), then
obeys lines on stdin: ``remove`` (kill the worker node's processes), ``ls`` (a JSON list of the
files the nodes see under HIDDEN); end of input shuts the cluster down.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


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
                cluster.remove_node(worker, allow_graceful=False)
                print("removed", flush=True)
            elif cmd == "ls":
                print(json.dumps(sorted(str(p) for p in hidden.rglob("*"))), flush=True)
    finally:
        cluster.shutdown()


if __name__ == "__main__":
    main()
