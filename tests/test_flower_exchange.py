"""The client's and the server's parts of a deployed round (fdrl_jax.flower: roles, exchange, codec),
driven in one process through the arrays that Flower's records carry: the same global model as the
compiled program's round, and payloads that decode to what was encoded."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdrl_jax import Config, SparseConfig, TD3Config, make_program, validate
from fdrl_jax.communication import payload_bytes
from fdrl_jax.flower.codec import CodecError, decode, encode, named_leaves, wire_bytes
from fdrl_jax.flower.continuation import ServerCheckpoint, load_client, load_server, save_client, save_server
from fdrl_jax.flower.exchange import broadcast, client_message, read_broadcast, serve
from fdrl_jax.flower.roles import make_client_role, make_server_role
from tests.helpers import key_data

SMALL = dict(task="pendulum", clients=2, rounds=3, local_steps=12,
             td3=TD3Config(hidden=8, batch_size=8, warmup_steps=6), sparse=SparseConfig(topology_interval=6))


def _clients_send(config, clients, kept=None, die_at=None):
    """The exchange's `send` with every client's messages handled in this process. `kept`: a folder where
    each client keeps its state after each message, as the ClientApp does with `client-state`, and
    restores it from at its first message; `die_at`: the round at which the server dies, once the
    clients have answered it."""
    saved = [None] * config.clients

    def send(round_index, message, final):
        replies = []
        for i in reversed(range(config.clients)):  # replies come in any order
            if saved[i] is None and kept is not None and round_index > 0:
                saved[i] = load_client(kept, "run", i, round_index - 1)
            saved[i], reply = client_message(clients[i], saved[i], round_index, message, final)
            if kept is not None and not final:
                save_client(kept, "run", i, round_index, saved[i])
            replies.append(reply)
        if round_index == die_at:
            raise ConnectionError("the server died")
        return replies

    return send


def _deployed(config):
    """`serve` with every client's messages handled in this process: (server, global payload, rows, roles)."""
    clients = [make_client_role(config, i) for i in range(config.clients)]
    rows = []
    server, global_payload = serve(make_server_role(config), config.rounds, _clients_send(config, clients),
                                   lambda r, row: rows.append(row))
    return server, global_payload, rows, clients


def _program_rounds(config):
    program = make_program(config.replace(seeds=1))
    state, returns = jax.jit(program.run_init)(program.init_args[0][0]), []
    for r in range(config.rounds):
        state, metrics = jax.jit(program.run_round)(state, r)
        returns.append(np.asarray(metrics["eval_return"]))
    return state, np.stack(returns), metrics


# Ours+X through ST's sparse payloads; a dense method with sample weights in the slow tier
@pytest.mark.parametrize("method", ["Ours+QAvg", pytest.param("FedKL", marks=pytest.mark.slow)])
def test_deployed_rounds_give_the_programs_global_model(method):
    config = validate(Config(method=method, **SMALL))
    server, global_payload, rows, _ = _deployed(config)
    state, returns, last = _program_rounds(config)
    # each client's update runs alone here and vmapped with the others there: float rounding apart
    for ours, theirs in zip(jax.tree.leaves(key_data(server)), jax.tree.leaves(key_data(state.server))):
        np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-6)
    assert [row["round"] for row in rows] == [0, 1, 2]
    np.testing.assert_allclose([row["eval_return"] for row in rows], returns, rtol=1e-4, atol=1e-3)
    # bytes: fdrl_jax's own count of each payload, and what was sent
    assert rows[-1]["upload_bytes_sparse"] == pytest.approx(np.asarray(last["upload_bytes_sparse"]).tolist())
    assert rows[-1]["download_bytes_dense"] == pytest.approx(float(last["download_bytes_dense"][0]))
    sent, counted = rows[-1]["upload_bytes_sent"][0], rows[-1]["upload_bytes_sparse"][0]
    if config.st:  # kept weights and their positions only: within rounding of fdrl_jax's count
        assert sent < rows[-1]["upload_bytes_dense"][0] and abs(sent - counted) <= 0.02 * counted
    else:  # dense: the parameters, no mask (fdrl_jax's sparse count adds positions even for full masks)
        assert sent == rows[-1]["upload_bytes_dense"][0] < counted


def test_payloads_decode_to_what_was_encoded_and_bad_records_are_named():
    config = Config(method="Ours+QAvg", **SMALL)
    role = make_client_role(config, 1)
    client, server, run_key = role.init()
    client, payload, _ = role.train(client, server, 0)
    for sparse in (False, True):
        arrays = encode(payload, sparse)
        back = decode(arrays, role.payload_like)
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), back, payload)
        assert wire_bytes(arrays) <= float(payload_bytes(payload)[0]) + 1024  # masks at most as bits
    sparse_arrays = encode(payload, True)
    kernel = "actor/params/SparseMLP_0/SparseDense_0/kernel"
    kept = int(np.asarray(payload["actor"]["masks"]["SparseMLP_0"]["SparseDense_0"]["kernel"]).sum())
    assert sparse_arrays[f"{kernel}#values"].shape == (kept,) and kernel not in sparse_arrays
    with pytest.raises(CodecError, match=f"^{kernel}#values: {kept - 1} values for {kept} kept positions"):
        decode({**sparse_arrays, f"{kernel}#values": sparse_arrays[f"{kernel}#values"][1:]}, role.payload_like)
    with pytest.raises(CodecError, match="^critic/params/.*: missing"):
        decode({n: a for n, a in sparse_arrays.items() if not n.startswith("critic/params")}, role.payload_like)
    with pytest.raises(CodecError, match="^stray: not part of the expected tree"):
        decode({**sparse_arrays, "stray": np.zeros(1)}, role.payload_like)
    # the server's broadcast: QAvg's server state is the global model itself, sent once
    message = broadcast(payload, {"global": payload, "k": jnp.int32(3)}, sparse=True)
    assert message.aliases and set(message.aliases.values()) <= set(named_leaves(payload))
    assert not any(n.startswith("server/global") for n in message.arrays) and "server/k" in message.arrays
    got, got_server = read_broadcast(message, role.payload_like, jax.eval_shape(lambda: {"global": payload,
                                                                                          "k": jnp.int32(0)}))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), got_server["global"], got)
    assert int(got_server["k"]) == 3


def test_a_client_index_outside_the_federation_is_refused():
    with pytest.raises(ValueError, match=r"^client index: got 2; a federation of 2 clients has indices 0..1$"):
        make_client_role(Config(method="QAvg", **SMALL), 2)


def _without_wall(rows):
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


@pytest.mark.slow  # a second deployment of Ours+QAvg; the one above is the fast tier's
def test_a_run_continued_from_the_servers_saved_state_equals_the_uninterrupted_one(tmp_path):
    """The server dies in round 2, after its clients answered it: the continued run resends round 2 from
    server.npz, clients that kept their state restore it, and every row and the global model are those of
    the run never stopped. Clients that kept nothing start from the global model, and the run goes on."""
    config = validate(Config(method="Ours+QAvg", **SMALL))
    server_ref, global_ref, rows_ref, clients = _deployed(config)
    role, flags = make_server_role(config), "--the-run's flags"
    rows = []

    def on_commit(next_round, server, global_payload, row):
        save_server(tmp_path, ServerCheckpoint(next_round, server, global_payload, row, "run"), flags)

    with pytest.raises(ConnectionError):
        serve(role, config.rounds, _clients_send(config, clients, tmp_path / "kept", die_at=2),
              lambda r, row: rows.append(row), on_commit)
    saved = load_server(tmp_path, role.server_like, role.global_like, flags)
    assert saved.next_round == 2 and saved.row["round"] == 1 and "eval_return" not in saved.row
    assert sorted(p.name for p in (tmp_path / "kept" / "run").iterdir()) == [
        f"client-{i}-round-{r}.npz" for i in range(2) for r in (1, 2)]  # the last two rounds of each
    start = (saved.next_round, saved.server, saved.global_payload, saved.row)
    kept = [r for r in rows if r["round"] < saved.next_round - 1]  # what the ServerApp keeps of metrics.jsonl
    server, global_payload = serve(role, config.rounds, _clients_send(config, clients, tmp_path / "kept"),
                                   lambda r, row: kept.append(row), start=start)
    assert _without_wall(kept) == _without_wall(rows_ref)
    for ours, theirs in zip(jax.tree.leaves(key_data((server, global_payload))),
                            jax.tree.leaves(key_data((server_ref, global_ref)))):
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))

    lost = []  # no client kept its state: each starts round 2 from the global model, with an empty buffer
    server, _ = serve(role, config.rounds, _clients_send(config, clients), lambda r, row: lost.append(row), start=start)
    assert [r["round"] for r in lost] == [1, 2] and np.all(np.isfinite([r["eval_return"] for r in lost]))
    assert lost[0]["eval_return"] == rows_ref[1]["eval_return"]  # round 1's model, evaluated before training
    assert not all(np.array_equal(np.asarray(a), np.asarray(b))
                   for a, b in zip(jax.tree.leaves(key_data(server)), jax.tree.leaves(key_data(server_ref))))
    with pytest.raises(Exception, match="flags"):
        load_server(tmp_path, role.server_like, role.global_like, "--other flags")


def _request(index, round_index, message=None, final=False):
    flags = ["--task", "pendulum", "--method", "Ours+QAvg", "--clients", "2", "--rounds", "3", "--local-steps", "12",
             "--td3.hidden", "8", "--td3.batch-size", "8", "--td3.warmup-steps", "6", "--sparse.topology-interval", "6"]
    return {"flags": flags, "index": index, "round": round_index, "run_id": "run", "final": final,
            "arrays": None if message is None else message.arrays, "aliases": {} if message is None else message.aliases,
            "kept": None}


def test_a_nodes_worker_answers_as_the_client_itself_and_ends_with_its_node(tmp_path, monkeypatch):
    """Two rounds of client 0 through a worker process (fdrl_jax.flower.worker) give the uploads of the
    same messages handled here; a bad request is its own error; the worker ends once its node does."""
    import subprocess
    import time

    from flwr.app import Context, RecordDict

    from fdrl_jax.flower import worker
    from fdrl_jax.flower.apps import _ContextStore

    monkeypatch.setenv("FDRL_WORKER_DIR", str(tmp_path))
    config = validate(Config(method="Ours+QAvg", **SMALL))
    here, node = {}, subprocess.Popen(["sleep", "600"])  # `node`: the process whose end ends the worker
    try:
        first = [worker.handle(_request(i, 0), lambda: here) for i in range(2)]
        role = make_server_role(config)
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *[decode(r["arrays"], role.payload_like) for r in first])
        server, global_payload = role.step(role.init(), stacked, np.array([r["metrics"]["stored"] for r in first],
                                                                          np.int32))
        message = broadcast(global_payload, server, config.st)
        second = worker.handle(_request(0, 1, message), lambda: here)
        # the same messages in the worker, and here with the state in a node's context (FDRL_FLOWER_WORKER=0)
        context = Context(run_id=1, node_id=7, node_config={}, state=RecordDict(), run_config={})
        for request, expected in ((_request(0, 0), first[0]), (_request(0, 1, message), second)):
            for got in (worker.ask(7, request, parent=node.pid), worker.handle(request, lambda: _ContextStore(context))):
                assert got["arrays"].keys() == expected["arrays"].keys()
                for name, array in expected["arrays"].items():
                    np.testing.assert_array_equal(got["arrays"][name], array, err_msg=name)
                assert {k: v for k, v in got["metrics"].items() if not k.startswith("seconds-")} == \
                    {k: v for k, v in expected["metrics"].items() if not k.startswith("seconds-")}
        assert second["metrics"]["fresh"] == 0.0 and "eval_return" in second["metrics"]
        with pytest.raises(worker.WorkerError, match="client index: got 5"):
            worker.ask(7, _request(5, 0), parent=node.pid)
    finally:
        node.kill()
        node.wait()
    def listening():
        conn = worker._try_connect(tmp_path / "node-7.sock", tmp_path / "node-7.key")
        if conn is not None:
            conn.close()
        return conn is not None

    deadline = time.monotonic() + 30
    while listening() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not listening()
