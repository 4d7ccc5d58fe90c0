"""A client's messages handled by a long-lived process of its SuperNode's machine.

Flower starts a fresh ClientApp process for every message (`flwr-clientapp`): on its own, each message
would pay for importing JAX, building and tracing the client's programs and reading them back from the
compilation cache, and for carrying the client's whole state (its replay buffer) in and out of the
node's context. Instead the ClientApp hands each message to the worker of its node, a process that keeps
the compiled programs and the clients' states in memory between messages, over a Unix socket
(`multiprocessing.connection`, authenticated by a key only the user can read) in `FDRL_WORKER_DIR`
(default `~/.cache/fdrl_jax/flower-workers`). The first message of a node starts its worker; the worker
exits when the process that started the ClientApps (its node's) is gone, or after `FDRL_WORKER_IDLE`
seconds without a message (default 3600). `FDRL_FLOWER_WORKER=0` handles every message in the ClientApp
process itself, its state in the node's context, as does a ClientApp process that handles several
messages (Flower's simulation runtime).

`handle(request, store)` is one message on either path: `request` holds the run's flags, the client's
index, the round, the run's ID, whether it is the final message, the broadcast's arrays and aliases and
the `client-state` folder; the reply holds the upload's arrays and the metrics, with the seconds each
part of the message took (`seconds-*`).
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import secrets
import subprocess
import sys
import threading
import time
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Listener
from pathlib import Path
from typing import Any, Callable

STARTUP_S = 300.0  # the longest a new worker may take to listen (it imports JAX)
KEEP_RUNS = 2  # the runs whose client states a worker keeps (the newest)


class WorkerError(RuntimeError):
    """A message its worker could not handle; the reason is the worker's."""


class Clock:
    """Seconds per named part of a message, read off one monotonic clock."""

    def __init__(self):
        self.t, self.seconds = time.perf_counter(), {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[f"seconds-{name}"] = now - self.t
        self.t = now


def handle(request: dict, store: Callable[[], dict]) -> dict:
    """One message of a client: restore its state after the round before (`store()`: {(run ID, index):
    (round, saved arrays)}, else the client's `client-state` files), adopt, evaluate, train, keep the new
    state; returns the reply."""
    clock = Clock()
    from fdrl_jax.config import local_steps
    from fdrl_jax.flags import parse_config
    from fdrl_jax.flower.continuation import load_client, save_client
    from fdrl_jax.flower.exchange import Broadcast, client_message
    from fdrl_jax.flower.roles import make_client_role

    index, round_index, run_id = request["index"], request["round"], request["run_id"]
    role = make_client_role(parse_config(request["flags"], prog="flags"), index)
    clock.lap("setup")
    states, kept = store(), request["kept"] and Path(request["kept"]).expanduser()
    held = states.get((run_id, index))  # (the round it is the state after, the state)
    saved = held[1] if held is not None and held[0] == round_index - 1 else None  # a continued run resends one
    if saved is None and kept and round_index > 0:  # a continued run's client: what it kept on this machine
        saved = load_client(kept, run_id, index, round_index - 1)
    fresh = saved is None and round_index > 0
    message = Broadcast(request["arrays"], request["aliases"]) if request["arrays"] is not None else None
    clock.lap("state")
    saved, reply = client_message(role, saved, round_index, message, request["final"])
    clock.lap("work")
    states[(run_id, index)] = (round_index, saved)
    if kept and not request["final"]:
        save_client(kept, run_id, index, round_index, saved)
    clock.lap("keep")
    metrics = {**reply.metrics, "index": reply.index, "num-examples": local_steps(role.program.config),
               "fresh": float(fresh), **clock.seconds}
    return {"arrays": reply.arrays, "metrics": metrics}


def compile_cache() -> None:
    """The programs of every process of the app (ServerApp, worker, ClientApp) are compiled once per machine
    and read back from JAX's persistent cache by the later processes (fdrl_jax.compile_cache)."""
    from fdrl_jax import compile_cache as cache

    cache.use(every_program=True)


def folder() -> Path:
    path = Path(os.environ.get("FDRL_WORKER_DIR", Path.home() / ".cache" / "fdrl_jax" / "flower-workers"))
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    return path


def _paths(node: int) -> tuple[Path, Path, Path, Path]:
    base = folder() / f"node-{node}"
    return (base.with_suffix(".sock"), base.with_suffix(".key"), base.with_suffix(".lock"),
            base.with_suffix(".log"))


def _try_connect(sock: Path, keyfile: Path):
    try:
        return Client(str(sock), family="AF_UNIX", authkey=keyfile.read_bytes())
    except (OSError, EOFError):  # no worker (yet), a stale socket, a key of an older worker
        return None


def connect(node: int, parent: int | None = None):
    """A connection to node `node`'s worker, started first where none listens (ending with process `parent`,
    by default this one's parent: the node's); WorkerError if it cannot start."""
    sock, keyfile, lockfile, log = _paths(node)
    if (conn := _try_connect(sock, keyfile)) is not None:
        return conn
    with open(lockfile, "w") as lock:  # one ClientApp of the node starts the worker; another waits for it
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (conn := _try_connect(sock, keyfile)) is not None:
            return conn
        sock.unlink(missing_ok=True)
        keyfile.touch(mode=0o600)
        keyfile.write_bytes(secrets.token_bytes(32))
        with open(log, "a") as out:
            proc = subprocess.Popen([sys.executable, "-m", "fdrl_jax.flower.worker", str(sock), str(keyfile),
                                     str(parent or os.getppid())], stdin=subprocess.DEVNULL, stdout=out, stderr=out,
                                    start_new_session=True)
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise WorkerError(f"the worker of node {node} exited with status {proc.returncode}; see {log}")
            if sock.exists() and (conn := _try_connect(sock, keyfile)) is not None:
                return conn
            time.sleep(0.1)
        proc.kill()
        raise WorkerError(f"the worker of node {node} did not listen within {STARTUP_S:.0f} s; see {log}")


def ask(node: int, request: dict, parent: int | None = None) -> dict:
    """`request` handled by node `node`'s worker (see `connect`)."""
    with contextlib.closing(connect(node, parent)) as conn:
        try:
            conn.send(request)
            reply = conn.recv()
        except (EOFError, OSError) as err:  # the worker died mid-message (killed, out of memory)
            raise WorkerError(f"the worker of node {node} stopped while handling round {request['round'] + 1} "
                              f"({type(err).__name__}); see {_paths(node)[3]}") from None
    if "error" in reply:
        raise WorkerError(reply["error"])
    return reply


def _watch(parent: int, idle_s: float, last: list) -> None:
    """Ends the worker once `parent` is gone, or when no message was handled for `idle_s` seconds (`last`:
    [when the last one ended, whether one is under way])."""
    while True:
        time.sleep(1.0)
        try:
            os.kill(parent, 0)
        except ProcessLookupError:
            os._exit(0)
        except PermissionError:  # alive, another user's: cannot happen for our parent, so keep going
            pass
        if not last[1] and time.monotonic() - last[0] > idle_s:
            os._exit(0)


def serve(sock: str, keyfile: str, parent: int) -> None:
    """The worker's loop: one message per connection, handled in turn."""
    compile_cache()
    states: dict[tuple[str, int], Any] = {}
    last = [time.monotonic(), False]
    threading.Thread(target=_watch, args=(parent, float(os.environ.get("FDRL_WORKER_IDLE", 3600)), last),
                     daemon=True).start()
    with Listener(sock, family="AF_UNIX", authkey=Path(keyfile).read_bytes()) as listener:
        while True:
            try:
                conn = listener.accept()
            except (EOFError, OSError, AuthenticationError):  # a peer that left, or one without the key
                continue
            with contextlib.closing(conn):
                try:
                    request = conn.recv()
                except (EOFError, OSError):  # a peer that left without a request
                    continue
                last[1] = True
                try:
                    reply = handle(request, lambda: states)
                except (Exception, SystemExit) as err:  # the ClientApp raises it; Flower reports the client failed
                    reply = {"error": f"{type(err).__name__}: {err}"}
                with contextlib.suppress(OSError):  # a ClientApp that is gone: its node learns it from Flower
                    conn.send(reply)
            _forget_old_runs(states)
            last[0], last[1] = time.monotonic(), False


def _forget_old_runs(states: dict) -> None:
    runs = list(dict.fromkeys(run for run, _ in states))  # in the order first seen
    for run in runs[:-KEEP_RUNS]:
        for key in [k for k in states if k[0] == run]:
            del states[key]


if __name__ == "__main__":
    serve(sys.argv[1], sys.argv[2], int(sys.argv[3]))
