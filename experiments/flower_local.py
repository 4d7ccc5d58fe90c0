"""A Flower deployment on this machine: one SuperLink and N SuperNodes as processes on loopback
(`--insecure`), and `flwr run` of fdrl_jax's Flower app against them. What the tests and the Flower
benchmark start; the README gives the same commands to type, on one machine or several.

    with LocalFederation(nodes=2, folder=tmp) as fed:
        result = fed.run({"flags": "--task pendulum --clients 2 --rounds 3", "out": str(tmp / "out")})
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

APP = Path(__file__).resolve().parents[1] / "flower"  # the app folder: flower/pyproject.toml
CONNECTION = "fdrl-local"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tool(name: str) -> str:
    """A Flower command of this Python's environment (its scripts may not be on PATH)."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else (shutil.which(name) or name)


class FlowerRun(NamedTuple):
    returncode: int
    output: str  # what `flwr run --stream` printed: the ServerApp's log lines
    seconds: float


class LocalFederation:
    """SuperLink + `nodes` SuperNodes, their logs and Flower's home (FLWR_HOME) in `folder`."""

    def __init__(self, nodes: int, folder: str | Path, env: dict[str, str] | None = None):
        """`env`: more environment variables of every process (FDRL_COMPILE_CACHE, JAX_PLATFORMS, ...)."""
        self.folder = Path(folder)
        self.port = _free_port()
        # Flower's SuperExec looks for a message to start a ClientApp for once a second by default: on one
        # machine, where a round's messages come seconds apart, every 50 ms costs nothing and saves ~0.5 s each
        self.env = {**os.environ, "FLWR_HOME": str(self.folder / "flwr-home"), "FLWR_SUPEREXEC_TASK_POLL_INTERVAL": "0.05",
                    **(env or {}), "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
        self.n_nodes = nodes
        self.link: subprocess.Popen | None = None
        self.nodes: list[subprocess.Popen] = []

    def _start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = (self.folder / f"{name}.log").open("w")
        return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True)

    def __enter__(self) -> "LocalFederation":
        home = self.folder / "flwr-home"
        home.mkdir(parents=True, exist_ok=True)
        (home / "config.toml").write_text(f'[superlink]\ndefault = "{CONNECTION}"\n\n[superlink.{CONNECTION}]\n'
                                          f'address = "127.0.0.1:{self.port}"\ninsecure = true\n')
        # the apps run in this environment, where fdrl_jax is installed: no per-run dependency install
        self.link = self._start("superlink", [_tool("flower-superlink"), "--insecure", "--port", str(self.port),
                                              "--database", str(self.folder / "superlink.db"),
                                              "--disable-runtime-dependency-installation"])
        self._wait_for_link()
        self.nodes = [self._node(i) for i in range(self.n_nodes)]
        return self

    def _node(self, index: int) -> subprocess.Popen:
        return self._start(f"supernode{index}", [_tool("flower-supernode"), "--insecure", "--superlink",
                                                 f"127.0.0.1:{self.port}", "--port", str(_free_port())])

    def restart_node(self, index: int) -> None:
        """A new SuperNode in the place of `index` (after `kill_node`): a machine back up, with a new node ID."""
        self.nodes[index] = self._node(index)

    def _wait_for_link(self, timeout_s: float = 60.0) -> None:
        """Until the SuperLink accepts connections on its port (a `flwr run` before that is refused)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.link.poll() is not None:
                raise RuntimeError(f"flower-superlink exited with status {self.link.returncode}; see "
                                   f"{self.folder / 'superlink.log'}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.2)
        raise RuntimeError(f"flower-superlink did not listen on port {self.port} within {timeout_s:.0f} s")

    def run(self, run_config: dict, timeout_s: float = 900) -> FlowerRun:
        """`flwr run flower` with `run_config` (values as TOML: strings quoted here), its logs streamed."""
        overrides = " ".join(f"{k}={_toml(v)}" for k, v in run_config.items())
        t0 = time.perf_counter()
        done = subprocess.run([_tool("flwr"), "run", str(APP), CONNECTION, "--run-config", overrides, "--stream"],
                              capture_output=True, text=True, env=self.env, timeout=timeout_s)
        return FlowerRun(done.returncode, done.stdout + done.stderr, time.perf_counter() - t0)

    def node_id(self, index: int) -> int | None:
        """SuperNode `index`'s node ID, as its log reports it once registered (None before)."""
        found = re.search(r"SuperNode ID: (\d+)", (self.folder / f"supernode{index}.log").read_text())
        return int(found.group(1)) if found else None

    def kill_node(self, index: int) -> None:
        """SIGKILL SuperNode `index` and the ClientApp processes it started (a machine that dies)."""
        os.killpg(self.nodes[index].pid, signal.SIGKILL)
        self.nodes[index].wait()

    def __exit__(self, *exc) -> None:
        for proc in [*self.nodes, self.link]:
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in [*self.nodes, self.link]:
            if proc is None:
                continue
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def _toml(value) -> str:
    if isinstance(value, str):
        return "'" + value.replace("'", "") + "'"
    return str(value).lower() if isinstance(value, bool) else str(value)
