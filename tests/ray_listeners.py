"""Which sockets a process tree listens on, and which of them are bound beyond loopback: the
check of tests/test_ray_loopback.py and tests/test_ray_cluster.py that Ray stays on 127.0.0.1.
Needs psutil (Ray brings it along): import it after ``pytest.importorskip("psutil")``."""

from __future__ import annotations

import ipaddress

import psutil


def is_loopback(ip: str) -> bool:
    a = ipaddress.ip_address(ip.split("%")[0])
    if isinstance(a, ipaddress.IPv6Address) and a.ipv4_mapped is not None:
        a = a.ipv4_mapped  # ::ffff:127.0.0.1
    return a.is_loopback


def listeners(*roots: int) -> list[tuple[int, str, str, int]]:
    """(pid, process name, address, port) of every TCP socket in LISTEN and every UDP socket
    bound without a peer, of the processes ``roots`` and everything under them."""
    found = []
    for root in roots:
        try:
            top = psutil.Process(root)
            procs = [top, *top.children(recursive=True)]
        except psutil.NoSuchProcess:
            continue
        for p in procs:
            try:
                conns, name = p.net_connections(kind="inet"), p.name()
            except (psutil.NoSuchProcess, psutil.ZombieProcess):
                continue
            for c in conns:
                if c.status == psutil.CONN_LISTEN or (c.type == 2 and not c.raddr):  # SOCK_DGRAM
                    found.append((p.pid, name, c.laddr.ip, c.laddr.port))
    return found


def beyond_loopback(*roots: int) -> list[tuple[int, str, str, int]]:
    """The ``listeners`` of ``roots`` bound to anything but loopback."""
    return [x for x in listeners(*roots) if not is_loopback(x[2])]
