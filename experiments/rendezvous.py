"""A meeting of a multi-host job's processes at the coordinator's address, before JAX's own.

XLA's distributed client aborts the process (status 134 and a C++ stack trace) when the coordinator or a
peer does not come within its timeout. Meeting first over a plain socket on the same port, which JAX's
coordination service binds only afterwards, turns both cases into an error that says who is missing.
"""
from __future__ import annotations

import socket
import sys
import time

RETRY_S = 0.2  # between a peer's attempts to reach process 0, which may start later


class RendezvousError(Exception):
    pass


def meet(address: str, num_processes: int, process_id: int, timeout_s: float) -> None:
    """Return once all `num_processes` processes have met at `address` (HOST:PORT), within `timeout_s`."""
    host, _, port = address.rpartition(":")
    deadline = time.monotonic() + timeout_s
    whom = f"the other {num_processes - 1} process(es)" if process_id == 0 else "process 0"
    sys.stderr.write(f"process {process_id} of {num_processes}: waiting up to {timeout_s:g} s for {whom} at "
                     f"{address}\n")
    if process_id == 0:
        _host(int(port), num_processes, deadline, address, timeout_s)
    else:
        _join(host.strip("[]"), int(port), process_id, deadline, address, timeout_s)


def _host(port: int, num_processes: int, deadline: float, address: str, timeout_s: float) -> None:
    peers: dict[int, socket.socket] = {}
    try:
        server = _server(port)
    except OSError as err:
        raise RendezvousError(f"process 0 cannot listen on {address} ({err.strerror}); choose a free port") from None
    with server:
        try:
            while len(peers) < num_processes - 1:
                server.settimeout(max(deadline - time.monotonic(), 1e-3))
                try:
                    conn, _ = server.accept()
                except TimeoutError:
                    raise RendezvousError(
                        f"{len(peers)} of the {num_processes - 1} other processes reached {address} within "
                        f"{timeout_s:g} s; start the others (--process-id 1..{num_processes - 1}) with the same "
                        "--coordinator and --num-processes") from None
                conn.settimeout(max(deadline - time.monotonic(), 1e-3))
                peer = _read_id(conn)
                if peer is None or not 0 < peer < num_processes or peer in peers:
                    conn.close()
                    raise RendezvousError(f"a process reached {address} as process {peer}; expected each of "
                                          f"1..{num_processes - 1} once")
                peers[peer] = conn
            for conn in peers.values():
                conn.sendall(b"go\n")
            for conn in peers.values():  # the peers close first: the port is left free for JAX's service
                conn.recv(1)
        except OSError:
            pass  # a peer gone after the meeting: JAX's own start reports it
        finally:
            for conn in peers.values():
                conn.close()


def _server(port: int) -> socket.socket:
    if socket.has_dualstack_ipv6():
        return socket.create_server(("", port), family=socket.AF_INET6, dualstack_ipv6=True, reuse_port=False)
    return socket.create_server(("", port))


def _read_id(conn: socket.socket) -> int | None:
    try:
        line = conn.makefile("rb").readline(32)
        return int(line)
    except (OSError, ValueError):
        return None


def _join(host: str, port: int, process_id: int, deadline: float, address: str, timeout_s: float) -> None:
    missing = RendezvousError(f"process 0 did not answer at {address} within {timeout_s:g} s; start it (--process-id "
                              "0) with the same --coordinator and --num-processes, or check the address")
    while True:
        try:
            conn = socket.create_connection((host, port), timeout=max(deadline - time.monotonic(), 1e-3))
            break
        except OSError:
            if time.monotonic() + RETRY_S > deadline:
                raise missing from None
            time.sleep(RETRY_S)
    with conn:
        conn.settimeout(max(deadline - time.monotonic(), 1e-3))
        try:
            conn.sendall(f"{process_id}\n".encode())
            answer = conn.makefile("rb").readline(8)
        except OSError:
            answer = b""
    if answer != b"go\n":
        raise missing
