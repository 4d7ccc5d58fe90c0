"""What the client and the server of a deployed run do with each message, apart from how messages travel.

The Flower app (`fdrl_jax.flower.apps`) carries these arrays and metrics in Flower's records; a test
drives the same functions in one process. Round r's message to a client holds round r − 1's global
payload and server state (none in round 0). The client adopts them (download), evaluates the model the
strategy evaluates, runs its local phase of round r and replies with its upload. After the last round a
final message lets the clients adopt and evaluate the last global model. So a run of R rounds is R + 1
messages per client, and round r's evaluation return arrives with the reply to message r + 1.

A client's state between messages (its agent, replay buffer, environment, keys, and the server state it
last adopted) is the `saved` arrays, which the Flower app keeps in the client's stateful context.
"""
from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from fdrl_jax.flower.codec import decode, encode, encode_parts, host_array, is_key, named_leaves, part_of, wire_bytes
from fdrl_jax.flower.roles import ClientRole, ServerRole, payload_sizes


class Reply(NamedTuple):
    """A client's reply: its index, its upload's arrays (None for the final message) and its metrics."""

    index: int
    arrays: dict[str, np.ndarray] | None
    metrics: dict[str, float]


class Broadcast(NamedTuple):
    """What the server sends to every client: the global payload and server state as arrays, and the
    server-state leaves that equal a global-payload leaf, sent once as `{server leaf: global leaf}`."""

    arrays: dict[str, np.ndarray]
    aliases: dict[str, str]


def broadcast(global_payload: dict, server: Any, sparse: bool) -> Broadcast:
    """`global_payload` encoded (sparse under ST) and `server` dense, each leaf of `server` that equals
    a leaf of the global payload sent as an alias of it (QAvg's server holds the global model itself)."""
    arrays = encode_parts({"global": global_payload}, sparse)
    sent = {n: host_array(x) for n, x in named_leaves(global_payload).items()}
    aliases, rest = {}, {}
    for name, leaf in named_leaves(server).items():
        x = host_array(leaf)
        same = next((g for g, y in sent.items()
                     if y.shape == x.shape and y.dtype == x.dtype and np.array_equal(x, y)), None)
        if same is not None and not is_key(leaf):
            aliases[name] = same
        else:
            rest[name] = leaf
    arrays.update(encode_parts({"server": rest}))
    return Broadcast(arrays, aliases)


def read_broadcast(message: Broadcast, global_like: dict, server_like: Any) -> tuple[dict, Any]:
    """(global payload, server state) from a `broadcast`, rebuilt on the shapes of the two templates."""
    global_payload = decode(part_of(message.arrays, "global"), global_like)
    adopted = named_leaves(global_payload)
    template = named_leaves(server_like)
    rest = decode(part_of(message.arrays, "server"), {n: t for n, t in template.items() if n not in message.aliases})
    leaves = [adopted[message.aliases[n]].astype(t.dtype) if n in message.aliases else rest[n]
              for n, t in template.items()]
    return global_payload, jax.tree.unflatten(jax.tree.structure(server_like), leaves)


def _saved(client: Any, server: Any, run_key: jax.Array) -> dict[str, np.ndarray]:
    return {**encode_parts({"client": client, "server": server}), **encode({"run": run_key})}


def _restore(role: ClientRole, saved: dict) -> tuple[Any, Any, jax.Array]:
    client = decode(part_of(saved, "client"), role.client_like)
    server = decode(part_of(saved, "server"), role.server_like)
    key_like = jax.eval_shape(lambda: jax.random.key(0))
    return client, server, decode({"run#key": saved["run#key"]}, {"run": key_like})["run"]


def client_message(role: ClientRole, saved: dict | None, round_index: int, message: Broadcast | None,
                   final: bool) -> tuple[dict, Reply]:
    """One message of round `round_index` to client `role.index`: (its saved state after it, its reply).
    `saved` None: the client's first message, whose state is the run's initial one."""
    if saved is None:
        client, server, run_key = role.init()
    else:
        client, server, run_key = _restore(role, saved)
    metrics: dict[str, float] = {}
    if message is not None:  # round r - 1's global model: adopt it and evaluate it, as the round does
        global_payload, server = read_broadcast(message, role.global_like, role.server_like)
        client = role.adopt(client, global_payload, server)
        metrics["eval_return"] = float(role.evaluate(client, server, run_key, round_index - 1))
    arrays = None
    if not final:
        client, payload, train = role.train(client, server, round_index)
        arrays = encode(payload, sparse=role.program.config.st)
        sizes = payload_sizes(payload)
        metrics.update({k: float(v) for k, v in train.items()})
        metrics.update(upload_bytes_dense=sizes["dense"], upload_bytes_sparse=sizes["sparse"],
                       upload_bytes_sent=float(wire_bytes(arrays)), stored=float(client.buffer.size))
    return _saved(client, server, run_key), Reply(role.index, arrays, metrics)


# send(round_index, broadcast or None, final) -> the clients' replies, in any order
Send = Callable[[int, Broadcast | None, bool], list[Reply]]


def _stack(role: ServerRole, replies: list[Reply]) -> tuple[dict, np.ndarray]:
    k = role.program.config.clients
    by_index = {r.index: r for r in replies}
    if sorted(by_index) != list(range(k)):
        missing = sorted(set(range(k)) - set(by_index))
        raise RuntimeError(f"replies from clients {sorted(by_index)}; clients {missing} did not reply")
    payloads = [decode(by_index[i].arrays, role.payload_like) for i in range(k)]
    stored = np.asarray([by_index[i].metrics["stored"] for i in range(k)], np.int32)
    return jax.tree.map(lambda *xs: np.stack(xs), *payloads), stored


def _row(r: int, seconds: float, replies: list[Reply], global_payload: dict, message: Broadcast) -> dict:
    """Round r's metrics, but for the evaluation returns that come with the next round's replies."""
    ordered = sorted(replies, key=lambda m: m.index)
    down = payload_sizes(global_payload)
    timed = sorted({name for m in ordered for name in m.metrics if name.startswith("seconds-")})
    return {"round": r, "wall_s": seconds, "download_bytes_dense": down["dense"],
            "download_bytes_sparse": down["sparse"], "download_bytes_sent": wire_bytes(message.arrays),
            **{name: [m.metrics[name] for m in ordered]
               for name in ("upload_bytes_dense", "upload_bytes_sparse", "upload_bytes_sent", "critic_loss")},
            # where each client's message went (the Flower app's parts: fdrl_jax.flower.worker)
            **({"client_seconds": {name[len("seconds-"):]: [m.metrics.get(name) for m in ordered] for name in timed}}
               if timed else {})}


def serve(role: ServerRole, rounds: int, send: Send, on_round: Callable[[int, dict], None] | None = None,
          on_commit: Callable[[int, Any, dict, dict], None] | None = None,
          start: tuple[int, Any, dict, dict | None] | None = None) -> tuple[Any, dict]:
    """The server's side of `rounds` rounds: each round's message, aggregation and commit; returns the
    final (server state, global payload). `on_round(r, row)` gets each round's row of metrics (the
    clients' evaluation returns, bytes, and `wall_s`: the seconds from sending round r's message to its
    global payload) as soon as it is complete; `on_commit(next round, server, global payload, row)` each
    committed round's state, `row` still without its evaluation returns; `start` = such a state continues
    a run from it (fdrl_jax.flower.continuation)."""
    first, server, global_payload, row = start if start is not None else (0, role.init(), None, None)
    message = None if start is None else broadcast(global_payload, server, role.program.config.st)
    for r in range(first, rounds + 1):
        t0 = time.perf_counter()
        replies = send(r, message, r == rounds)
        if row is not None and on_round is not None:
            row["eval_return"] = [m.metrics["eval_return"] for m in sorted(replies, key=lambda m: m.index)]
            on_round(r - 1, row)
        if r == rounds:
            return server, global_payload
        payloads, stored = _stack(role, replies)
        server, global_payload = role.step(server, payloads, stored)
        message = broadcast(global_payload, server, role.program.config.st)
        row = _row(r, time.perf_counter() - t0, replies, global_payload, message)
        if on_commit is not None:
            on_commit(r + 1, server, global_payload, dict(row))
    return server, global_payload
