"""The Flower ClientApp and ServerApp of fdrl_jax (`flower/pyproject.toml` names them as its components).

Both read the run config of `flwr run`: `flags`, the `fdrl run` flags of the configuration (`--task
pendulum --method Ours+QAvg --clients 2 --rounds 3 ...`); `out`, the folder where the server writes the
run's `metrics.jsonl`, its state after each committed round (`server.npz`) and final `global.npz`;
`resume`, to continue the run in `out`; `client-state`, a folder where each client keeps its state after
every message on its own machine (fdrl_jax.flower.continuation); `reply-timeout`, the seconds the server
waits for a round's replies; `nodes-timeout`, the seconds it waits for `--clients` SuperNodes to connect. The server assigns
the client indices 0..K−1 to the connected nodes in the order of their node IDs and tells each node its
index in every message; a node keeps its client's state between rounds in its stateful context
(`context.state`). What the messages hold is `fdrl_jax.flower.exchange`'s.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MessageType, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from fdrl_jax.config import Config, ConfigError, local_steps
from fdrl_jax.flags import parse_config

client_app = ClientApp()
server_app = ServerApp()

STATE = "fdrl.client"  # the key of the client's saved arrays in its context.state
ROUND = "fdrl.round"  # and of the round they are the state after


class FlowerRunError(RuntimeError):
    """The run cannot go on: a bad run config, nodes that do not connect, a client that does not reply."""


def config_of(context: Context) -> Config:
    """The validated Config of the run config's `flags`; FlowerRunError naming the bad flag."""
    flags = str(context.run_config.get("flags", ""))
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parse_config(shlex.split(flags), prog="flags")
    except SystemExit:
        raise FlowerRunError(f"run config 'flags' ({flags!r}): {err.getvalue().strip()}") from None
    except ConfigError as error:
        raise FlowerRunError(f"run config 'flags' ({flags!r}): {error}") from None


def to_record(arrays: dict[str, np.ndarray]) -> ArrayRecord:
    return ArrayRecord({name: Array(np.asarray(x, order="C")) for name, x in arrays.items()})  # 0-d stays 0-d


def from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    return {name: array.numpy() for name, array in record.items()}


def _client(msg: Message, context: Context, final: bool) -> Message:
    """One message: handed to the node's worker (fdrl_jax.flower.worker), or handled in this process."""
    entered, started = time.time(), _process_age()
    head = msg.content["fdrl"]
    config_of(context)  # a bad flag is refused here, in one line naming it
    request = {"flags": shlex.split(str(context.run_config.get("flags", ""))), "index": int(head["index"]),
               "round": int(head["round"]), "run_id": str(head["run-id"]), "final": final,
               "arrays": from_record(msg.content["broadcast"]) if "broadcast" in msg.content else None,
               "aliases": dict(zip(head["alias-names"], head["alias-targets"])),
               "kept": str(context.run_config.get("client-state", "")).strip() or None}
    t0 = time.perf_counter()
    if _use_worker():
        from fdrl_jax.flower.worker import ask

        reply = ask(context.node_id, request)
    else:
        from fdrl_jax.flower.worker import compile_cache, handle

        compile_cache()
        reply = handle(request, lambda: _ContextStore(context))
    metrics = reply["metrics"]
    metrics["seconds-exchange"] = time.perf_counter() - t0 - sum(v for k, v in metrics.items() if k.startswith("seconds-"))
    if started is not None:
        metrics["seconds-start"], metrics["clock-started"] = started, entered - started
    metrics["clock-replied"] = time.time()
    content = RecordDict({"metrics": MetricRecord(metrics)})
    if reply["arrays"] is not None:
        content["upload"] = to_record(reply["arrays"])
    return Message(content, reply_to=msg)


def _use_worker() -> bool:
    """Whether this message goes to the node's worker: by default where Flower starts a process per
    message (`flwr-clientapp`); `FDRL_FLOWER_WORKER` = 0 or 1 decides otherwise."""
    choice = os.environ.get("FDRL_FLOWER_WORKER", "auto")
    return sys.argv[0].endswith("flwr-clientapp") if choice == "auto" else choice != "0"


def _process_age() -> float | None:
    """Seconds since this process started (Linux), or None: Python's start, Flower's, the app's loading."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        return time.clock_gettime(time.CLOCK_BOOTTIME) - int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class _ContextStore:
    """The client's state in its node's stateful context, as `worker.handle` reads and writes states."""

    def __init__(self, context: Context):
        self.context = context

    def get(self, key):
        if STATE not in self.context.state:
            return None
        return int(self.context.state[ROUND]["round"]), from_record(self.context.state[STATE])

    def __setitem__(self, key, held) -> None:
        self.context.state[ROUND] = ConfigRecord({"round": held[0]})
        self.context.state[STATE] = to_record(held[1])


@client_app.train()
def client_train(msg: Message, context: Context) -> Message:
    """Round r: adopt and evaluate round r − 1's global model, run the local phase, reply with the upload."""
    return _client(msg, context, final=False)


@client_app.evaluate()
def client_evaluate(msg: Message, context: Context) -> Message:
    """After the last round: adopt and evaluate the last global model."""
    return _client(msg, context, final=True)


def _nodes(grid: Grid, k: int, timeout_s: float) -> list[int]:
    """The first `k` connected SuperNodes by node ID, waiting up to `timeout_s` for them."""
    deadline = time.monotonic() + timeout_s
    while len(nodes := sorted(grid.get_node_ids())) < k:
        if time.monotonic() > deadline:
            raise FlowerRunError(f"{len(nodes)} SuperNode(s) connected within {timeout_s:.0f} s; the run needs "
                                 f"--clients {k} (start more SuperNodes, or run with fewer clients)")
        time.sleep(1.0)
    return nodes[:k]


def _make_send(grid: Grid, nodes: list[int], timeout_s: float, run_id: str):
    """The exchange's `send` over Flower: one message per node, the replies within `timeout_s`; a node
    that fails or does not reply stops the run with a FlowerRunError naming it. `run_id` names the run
    to the clients (where they keep their state: fdrl_jax.flower.continuation)."""
    from fdrl_jax.flower.exchange import Reply

    def send(round_index, broadcast, final):
        messages = []
        for index, node in enumerate(nodes):
            head = {"round": round_index, "index": index, "run-id": run_id, "alias-names": [], "alias-targets": []}
            content = RecordDict()
            if broadcast is not None:
                content["broadcast"] = to_record(broadcast.arrays)
                head["alias-names"], head["alias-targets"] = list(broadcast.aliases), list(broadcast.aliases.values())
            content["fdrl"] = ConfigRecord(head)
            kind = MessageType.EVALUATE if final else MessageType.TRAIN
            messages.append(Message(content, dst_node_id=node, message_type=kind))
        pushed, arrived = time.time(), {}
        sent = dict(zip(grid.push_messages(messages), range(len(nodes))))
        replies = _pull(grid, sent, timeout_s, arrived)
        step = "the final evaluation" if final else f"round {round_index + 1}"
        if lost := [(i, nodes[i]) for i in sent.values() if i not in replies]:
            named = ", ".join(f"client {i} (node {n})" for i, n in lost)
            raise FlowerRunError(f"{step}: no reply from {named} within {timeout_s:.0f} s")
        for i, msg in sorted(replies.items()):
            if msg.has_error():  # e.g. the SuperLink's "Node Unavailable" for a node that stopped beating
                raise FlowerRunError(f"{step}: client {i} (node {nodes[i]}) failed: {msg.error.reason}")
        for i, msg in sorted(replies.items()):
            if msg.content["metrics"].get("fresh", 0.0):
                print(f"{step}: client {i} (node {nodes[i]}) had no state of the round before; it starts from "
                      "the global model with an empty replay buffer", flush=True)
        return [_reply(msg, Reply, _trip(msg, pushed, arrived[i])) for i, msg in replies.items()]

    return send


def _trip(msg: Message, pushed: float, arrived: float) -> dict[str, float]:
    """The seconds Flower took to bring a message to its ClientApp process's start (`deliver`) and its reply
    back (`return`), from the wall clocks of the two ends: meaningful where they share a machine."""
    metrics = msg.content["metrics"]
    if "clock-started" not in metrics:
        return {}
    return {"seconds-deliver": metrics["clock-started"] - pushed, "seconds-return": arrived - metrics["clock-replied"]}


def _pull(grid: Grid, sent: dict[str, int], timeout_s: float, arrived: dict[int, float]) -> dict[int, Message]:
    """{client index: reply} of the messages `sent` ({message ID: client index}) that came within `timeout_s`;
    `arrived` gets each one's wall-clock time of arrival."""
    replies: dict[int, Message] = {}
    deadline = time.monotonic() + timeout_s
    while len(replies) < len(sent) and time.monotonic() < deadline:
        waiting = [m for m, i in sent.items() if i not in replies]
        for msg in grid.pull_messages(waiting):
            index = sent[msg.metadata.reply_to_message_id]
            replies[index], arrived[index] = msg, time.time()
        if len(replies) < len(sent):
            time.sleep(0.05)  # a pull is one request to the SuperLink on its machine: cheap beside a round
    return replies


def _reply(msg: Message, reply_type, extra: dict | None = None):
    metrics = {**dict(msg.content["metrics"]), **(extra or {})}
    arrays = from_record(msg.content["upload"]) if "upload" in msg.content else None
    return reply_type(int(metrics["index"]), arrays, metrics)


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    """The run: R rounds of the configured method over the first --clients SuperNodes; one JSON line per
    round in OUT/metrics.jsonl (each client's evaluation return, bytes per client dense, sparse and as
    sent, the round's wall time), the server's state after each committed round in OUT/server.npz (what
    `resume = true` continues from), and the final server state and global payload in OUT/global.npz."""
    from fdrl_jax.flower.codec import encode_parts
    from fdrl_jax.flower.continuation import ServerCheckpoint, save_arrays, save_server
    from fdrl_jax.flower.exchange import serve
    from fdrl_jax.flower.roles import make_server_role
    from fdrl_jax.flower.worker import compile_cache

    compile_cache()
    config, flags = config_of(context), str(context.run_config.get("flags", ""))
    out = Path(str(context.run_config.get("out", "flower-runs")))
    role = make_server_role(config)
    start, run_id = _continued(out, role, flags, bool(context.run_config.get("resume", False)))
    out.mkdir(parents=True, exist_ok=True)
    nodes = _nodes(grid, config.clients, float(context.run_config.get("nodes-timeout", 120)))
    send = _make_send(grid, nodes, float(context.run_config.get("reply-timeout", 600)), run_id)
    rows = _open_rows(out, start)

    def on_round(r: int, row: dict) -> None:
        row = {**row, "eval_return_mean": float(np.mean(row["eval_return"]))}
        rows.write(json.dumps(row) + "\n")
        rows.flush()
        print(f"round {r + 1}/{config.rounds}: eval return {row['eval_return_mean']:.2f}, upload "
              f"{np.mean(row['upload_bytes_sent']):.0f} B per client, {row['wall_s']:.1f} s", flush=True)

    def on_commit(next_round: int, server, global_payload: dict, row: dict) -> None:
        save_server(out, ServerCheckpoint(next_round, server, global_payload, row, run_id), flags)

    status = out / "status.json"
    try:
        with rows:
            server, global_payload = serve(role, config.rounds, send, on_round, on_commit, start)
    except FlowerRunError as err:  # the run's end, in one line, where the caller of `flwr run` looks
        status.write_text(json.dumps({"status": "failed", "error": str(err)}) + "\n")
        print(f"fdrl flower: error: {err}", flush=True)
        raise
    status.write_text(json.dumps({"status": "finished", "rounds": config.rounds}) + "\n")
    save_arrays(out / "global.npz", encode_parts({"global": global_payload, "server": server}))


def _continued(out: Path, role, flags: str, resume: bool) -> tuple[tuple | None, str]:
    """(the state `serve` continues from, or None for a new run; the run's ID) of the run in `out`; a
    FlowerRunError where `out` holds a run and `resume` is off, or a finished run, or a state of another."""
    from fdrl_jax.flower.continuation import SERVER_FILE, ContinuationError, load_server, new_run_id

    status = out / "status.json"
    holds = status.exists() or (out / "metrics.jsonl").exists() or (out / SERVER_FILE).exists()
    if not resume:
        if holds:
            raise FlowerRunError(f"run config 'out' ({out}): holds a run already; give another folder, or "
                                 "resume = true continues it (nothing there is replaced)")
        return None, new_run_id()
    if status.exists() and json.loads(status.read_text()).get("status") == "finished":
        raise FlowerRunError(f"run config 'out' ({out}): holds a finished run; nothing to continue")
    if not (out / SERVER_FILE).exists():
        if holds:
            raise FlowerRunError(f"run config 'out' ({out}): holds rounds but no {SERVER_FILE} to continue from")
        print(f"resume: {out} holds no run yet; starting it", flush=True)
        return None, new_run_id()
    try:
        saved = load_server(out, role.server_like, role.global_like, flags)
    except ContinuationError as err:
        raise FlowerRunError(f"resume: {err}") from None
    print(f"resume: continuing the run in {out} at round {saved.next_round + 1}", flush=True)
    return (saved.next_round, saved.server, saved.global_payload, saved.row), saved.run_id


def _open_rows(out: Path, start: tuple | None):
    """metrics.jsonl for appending: new, or a continued run's with the rows it will write again removed
    (from the round whose evaluation returns the resent round brings)."""
    path = out / "metrics.jsonl"
    if start is None:
        return path.open("x")
    keep = [line for line in (path.read_text().split("\n")[:-1] if path.exists() else [])
            if line.strip() and json.loads(line)["round"] < start[0] - 1]
    tmp = out / ".metrics.jsonl.tmp"
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, path)
    return path.open("a")
