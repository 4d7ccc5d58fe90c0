"""The meeting of a multi-host job's processes before JAX's own (experiments/rendezvous.py): a coordinator
or a peer that does not come is an error within the timeout, not an abort of the process."""
import socket
import threading
import time

import pytest

from experiments.cli import main
from experiments.rendezvous import RendezvousError, meet


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_three_processes_meet_and_leave_the_port_free():
    port, errors = _free_port(), []

    def peer(i):
        try:
            meet(f"localhost:{port}", 3, i, 10)
        except RendezvousError as err:
            errors.append(err)

    peers = [threading.Thread(target=peer, args=(i,)) for i in (1, 2)]
    for t in peers:
        t.start()
    meet(f"localhost:{port}", 3, 0, 10)
    for t in peers:
        t.join(10)
    assert errors == [] and not any(t.is_alive() for t in peers)
    with socket.create_server(("", port)):  # JAX's coordination service binds it next
        pass


def test_a_missing_coordinator_or_peer_is_an_error_within_the_timeout():
    port = _free_port()
    start = time.monotonic()
    with pytest.raises(RendezvousError, match=rf"process 0 did not answer at localhost:{port} within 0.5 s; start it"):
        meet(f"localhost:{port}", 2, 1, 0.5)
    with pytest.raises(RendezvousError, match=r"0 of the 2 other processes reached .* within 0.5 s; start the others "
                                              r"\(--process-id 1..2\)"):
        meet(f"localhost:{port}", 3, 0, 0.5)
    assert time.monotonic() - start < 5
    with socket.create_server(("", port)), pytest.raises(RendezvousError, match="cannot listen on .*; choose a free port"):
        meet(f"localhost:{port}", 2, 0, 0.5)


def test_fdrl_run_without_its_coordinator_says_so_in_one_line(capsys):
    port = _free_port()
    assert main(["run", "--rounds", "1", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                 "--process-id", "1", "--coordinator-timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert err == (f"process 1 of 2: waiting up to 1 s for process 0 at localhost:{port}\n"  # said once, first
                   f"fdrl run: error: coordinator: process 0 did not answer at localhost:{port} within 1 s; start it "
                   "(--process-id 0) with the same --coordinator and --num-processes, or check the address\n")
