"""One run's federated round cut into a client's part and the server's part, for a deployment in which
each client is its own process (the Flower app, `fdrl_jax.flower.apps`). Both parts are made from
`fdrl_jax.make_program` and call the very functions of its round: the client update, the strategy's
upload, aggregation (with ST's top-k pruning), commit and download, and the evaluation.

A round r of the program is, per client i of K: `local_phase` from step r·N_c, `upload`; on the server,
`aggregate` + `commit` (`round.server_step`); per client, `download` + `after_download`
(`round.client_download`) and the evaluation of `eval_actor` on its own environment with the round's
key. Here the same steps run as `ClientRole.train`, `ServerRole.step`, `ClientRole.adopt` and
`ClientRole.evaluate`. Every party derives the run's initial state from the config's seed as the program
does, so the clients start from the same shared weights and the server from the same state.

What differs from one program: each client's update runs on its own rather than vmapped with the others
(the same values up to float rounding of batched against single matmuls), and the server sees each client
only as its number of stored transitions (`ServerRole.weights`), which is all that any strategy's
aggregation weights read.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from fdrl_jax.client import ClientState
from fdrl_jax.communication import payload_bytes
from fdrl_jax.config import Config, local_steps, validate
from fdrl_jax.program import Program, make_program
from fdrl_jax.replay import ReplayBuffer
from fdrl_jax.round import client_download, server_step


class ClientRole(NamedTuple):
    index: int
    program: Program
    # init() -> (this client's initial state, the run's initial server state, the run's key)
    init: Callable[[], tuple[ClientState, Any, jax.Array]]
    # train(client, server, round) -> (client, payload, training metrics): the local phase and the upload
    train: Callable[[ClientState, Any, int], tuple[ClientState, dict, dict]]
    # adopt(client, global payload, server) -> client: download (ST's mask re-sync) and after_download
    adopt: Callable[[ClientState, dict, Any], ClientState]
    # evaluate(client, server, run key, round) -> the return of the model the strategy evaluates
    evaluate: Callable[[ClientState, Any, jax.Array, int], jax.Array]
    client_like: ClientState  # shapes and dtypes, to rebuild a client's saved state
    server_like: Any
    payload_like: dict
    global_like: dict


class ServerRole(NamedTuple):
    program: Program
    init: Callable[[], Any]  # () -> the run's initial server state
    # step(server, payloads stacked in client order, stored transitions per client) -> (server, global payload)
    step: Callable[[Any, dict, jax.Array], tuple[Any, dict]]
    server_like: Any
    payload_like: dict
    global_like: dict


def one_run(config: Config) -> Program:
    """The program of `config`'s first run (seed `config.seed`), whose parts both roles use."""
    return make_program(config.replace(seeds=1))


def _shapes(program: Program) -> tuple[ClientState, Any, dict, dict]:
    """(one client, the server, one upload, the global payload) as shapes and dtypes."""
    strategy = program.strategy
    client = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[2:], x.dtype), program.abstract.clients)
    server = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), program.abstract.server)
    payload = jax.eval_shape(strategy.upload, client, server)
    k = program.config.clients
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((k,) + x.shape, x.dtype), payload)
    weights = jax.ShapeDtypeStruct((k,), jnp.float32)
    _, global_payload = jax.eval_shape(lambda s, p, w: server_step(strategy, s, p, w), server, stacked, weights)
    return client, server, payload, global_payload


@functools.lru_cache(maxsize=4)
def _client_parts(config: Config) -> tuple:
    """The jitted parts that every client of `config` shares, the client index a traced argument: the
    clients of one process (tests, benchmarks) compile them once."""
    program = one_run(config)
    k, strategy, fns = program.config.clients, program.strategy, program.client
    key = program.init_args[0][0]

    @jax.jit
    def init(index):
        state = program.run_init(key)
        return jax.tree.map(lambda x: x[index], state.clients), state.server, state.key

    @jax.jit
    def evaluate(client, server, run_key, round_index, index):
        one = jax.tree.map(lambda x: x[None], client)  # eval_actor is written for the clients axis
        actor = jax.tree.map(lambda x: x[0], strategy.eval_actor(server, one))
        eval_key = jax.random.split(jax.random.fold_in(run_key, round_index), k)[index]
        return fns.evaluate(actor, client.centre, eval_key, client.eval_env)

    adopt = jax.jit(lambda client, global_payload, server: client_download(strategy, client, global_payload, server))
    return program, init, jax.jit(fns.local_phase), jax.jit(strategy.upload), adopt, evaluate, _shapes(program)


def make_client_role(config: Config, index: int) -> ClientRole:
    program, init, local, upload, adopt, evaluate, shapes = _client_parts(validate(config))
    k, n_local = program.config.clients, local_steps(program.config)
    if not 0 <= index < k:
        raise ValueError(f"client index: got {index}; a federation of {k} clients has indices 0..{k - 1}")

    def train(client, server, round_index):
        client, metrics = local(client, jnp.int32(round_index * n_local))
        return client, upload(client, server), metrics

    def evaluate_here(client, server, run_key, round_index):
        return evaluate(client, server, run_key, jnp.int32(round_index), jnp.int32(index))

    return ClientRole(index, program, lambda: init(jnp.int32(index)), train, adopt, evaluate_here, *shapes)


def make_server_role(config: Config) -> ServerRole:
    program = one_run(config)
    strategy, key = program.strategy, program.init_args[0][0]

    @jax.jit
    def step(server, payloads, stored):
        return server_step(strategy, server, payloads, strategy.weights(_as_clients(stored)))

    init = jax.jit(lambda: program.run_init(key).server)
    _, server, payload, global_payload = _shapes(program)
    return ServerRole(program, init, step, server, payload, global_payload)


def _as_clients(stored: jax.Array) -> ClientState:
    """The clients as the server sees them: their count and replay buffers' sizes, which is what the
    strategies' `weights` read (uniform 1/K; FRL's and FedKL's sample weights)."""
    buffer = ReplayBuffer(None, stored, stored)
    return ClientState(None, buffer, None, None, None, None, None, None)


def payload_sizes(payload: dict) -> dict[str, float]:
    """fdrl_jax's count of a payload's bytes, dense and sparse-encoded (`communication.payload_bytes`)."""
    dense, sparse = payload_bytes(payload)
    return {"dense": float(dense), "sparse": float(sparse)}
