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


def _compile_cache() -> None:
    """Each message runs in a fresh ClientApp process: its programs are compiled once per machine and
    read back from JAX's persistent cache by the later messages."""
    import jax

    folder = os.environ.get("FDRL_COMPILE_CACHE", str(Path.home() / ".cache" / "fdrl_jax" / "xla"))
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def to_record(arrays: dict[str, np.ndarray]) -> ArrayRecord:
    return ArrayRecord({name: Array(np.asarray(x, order="C")) for name, x in arrays.items()})  # 0-d stays 0-d


def from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    return {name: array.numpy() for name, array in record.items()}


def _client(msg: Message, context: Context, final: bool) -> Message:
    from fdrl_jax.flower.continuation import load_client, save_client
    from fdrl_jax.flower.exchange import Broadcast, client_message
    from fdrl_jax.flower.roles import make_client_role

    _compile_cache()
    head = msg.content["fdrl"]
    index, round_index, run_id = int(head["index"]), int(head["round"]), str(head["run-id"])
    role = make_client_role(config_of(context), index)
    kept = _client_state_folder(context)
    if STATE in context.state:
        saved = from_record(context.state[STATE])
    else:  # this run's first message here: a continued run's client restores what it kept on this machine
        saved = load_client(kept, run_id, index, round_index - 1) if kept is not None and round_index > 0 else None
    message = None
    if "broadcast" in msg.content:
        message = Broadcast(from_record(msg.content["broadcast"]),
                            dict(zip(head["alias-names"], head["alias-targets"])))
    fresh = saved is None and round_index > 0
    saved, reply = client_message(role, saved, round_index, message, final)
    context.state[STATE] = to_record(saved)
    if kept is not None and not final:
        save_client(kept, run_id, index, round_index, saved)
    metrics = {**reply.metrics, "index": reply.index, "num-examples": local_steps(role.program.config),
               "fresh": float(fresh)}
    content = RecordDict({"metrics": MetricRecord(metrics)})
    if reply.arrays is not None:
        content["upload"] = to_record(reply.arrays)
    return Message(content, reply_to=msg)


def _client_state_folder(context: Context) -> Path | None:
    """The run config's `client-state`: where each client keeps its state after every message, on its
    own machine (None: not kept)."""
    folder = str(context.run_config.get("client-state", "")).strip()
    return Path(folder).expanduser() if folder else None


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
        sent = dict(zip(grid.push_messages(messages), range(len(nodes))))
        replies = _pull(grid, sent, timeout_s)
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
        return [_reply(msg, Reply) for msg in replies.values()]

    return send


def _pull(grid: Grid, sent: dict[str, int], timeout_s: float) -> dict[int, Message]:
    """{client index: reply} of the messages `sent` ({message ID: client index}) that came within `timeout_s`."""
    replies: dict[int, Message] = {}
    deadline = time.monotonic() + timeout_s
    while len(replies) < len(sent) and time.monotonic() < deadline:
        waiting = [m for m, i in sent.items() if i not in replies]
        for msg in grid.pull_messages(waiting):
            replies[sent[msg.metadata.reply_to_message_id]] = msg
        if len(replies) < len(sent):
            time.sleep(0.2)
    return replies


def _reply(msg: Message, reply_type):
    metrics = dict(msg.content["metrics"])
    arrays = from_record(msg.content["upload"]) if "upload" in msg.content else None
    return reply_type(int(metrics["index"]), arrays, metrics)


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    """The run: R rounds of the configured method over the first --clients SuperNodes; one JSON line per
    round in OUT/metrics.jsonl (each client's evaluation return, bytes per client dense, sparse and as
    sent, the round's wall time), the server's state after each committed round in OUT/server.npz (what
    `resume = true` continues from), and the final server state and global payload in OUT/global.npz."""
    from fdrl_jax.flower.codec import encode
    from fdrl_jax.flower.continuation import ServerCheckpoint, save_server
    from fdrl_jax.flower.exchange import serve
    from fdrl_jax.flower.roles import make_server_role

    _compile_cache()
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
    final = {**{f"global/{n}": a for n, a in encode(global_payload).items()},
             **{f"server/{n}": a for n, a in encode(server).items()}}
    np.savez(out / "global.npz", **final)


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
