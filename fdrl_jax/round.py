"""The federated round as one compiled step (design.md §1, §3).

`make_round_fn(config, env, strategy)` returns a pure `round_fn(state, round_index) -> (state, metrics)`
that, for all clients at once (vmapped leading axis), runs N_c local env steps with one update each,
drop/grow on schedule, upload, aggregation (+ top-k pruning under ST), broadcast, evaluation of the
global model on every client's environment, and communication accounting.
`make_chunk_fn` scans a chunk of rounds of all runs (seeds) into one call; the caller jits.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.dynamic import DynamicEnv
from fdrl_jax.client import ClientFns, ClientState, make_client_update
from fdrl_jax.communication import payload_bytes
from fdrl_jax.config import Config, local_steps
from fdrl_jax.evaluation import evaluate
from fdrl_jax.strategies.base import Strategy


@struct.dataclass
class FedState:
    clients: ClientState  # every leaf has a leading clients axis K
    server: Any
    key: jax.Array  # the run's key; fold_in(round) gives each round's evaluation key


class Federation(NamedTuple):
    client: ClientFns
    init: Callable[[jax.Array], FedState]
    round: Callable[[FedState, jax.Array], tuple[FedState, dict]]


def make_federation(config: Config, env: DynamicEnv, strategy: Strategy) -> Federation:
    client = make_client_update(config, env, strategy)
    n_local = local_steps(config)
    k = config.clients

    def init(key: jax.Array, obs_noise: jax.Array | None = None) -> FedState:
        """One run: shared initial weights (the server's model), per-client masks, physics and streams.
        `obs_noise`: the run's psi when the env keeps it as a leaf (`DynamicEnv.noise_leaf`)."""
        k_weights, k_clients, k_centres, k_run = jax.random.split(key, 4)
        clients = jax.vmap(client.init, in_axes=(None, 0, 0, None))(
            k_weights, jax.random.split(k_clients, k), jax.random.split(k_centres, k), obs_noise
        )
        clients = strategy.init_clients(clients)
        return FedState(clients, strategy.init_server(clients), k_run)

    def round_fn(state: FedState, round_index: jax.Array) -> tuple[FedState, dict]:
        t0 = round_index * n_local
        clients, train = jax.vmap(client.local_phase, in_axes=(0, None), axis_name="clients")(state.clients, t0)
        payloads = jax.vmap(strategy.upload, in_axes=(0, None))(clients, state.server)
        server, global_payload = strategy.aggregate(state.server, payloads, strategy.weights(clients))
        server, global_payload = strategy.commit(server, global_payload, payloads)
        clients = jax.vmap(strategy.download, in_axes=(0, None, None))(clients, global_payload, server)
        if strategy.after_download is not None:
            clients = jax.vmap(strategy.after_download, in_axes=(0, None, None))(clients, global_payload, server)

        eval_key = jax.random.fold_in(state.key, round_index)
        actors = strategy.eval_actor(server, clients)
        returns = jax.vmap(
            lambda a, c, kk, like: evaluate(client.td3, env, a, c, kk, config.env.eval_episodes, like)
        )(actors, clients.centre, jax.random.split(eval_key, k), clients.eval_env)

        up_dense, up_sparse = jax.vmap(payload_bytes)(payloads)
        down_dense, down_sparse = payload_bytes(global_payload)
        metrics = {
            "eval_return": returns,  # (K,)
            **{name: v for name, v in train.items()},  # (K,) each
            "upload_bytes_dense": up_dense,
            "upload_bytes_sparse": up_sparse,
            "download_bytes_dense": jnp.broadcast_to(down_dense, (k,)),
            "download_bytes_sparse": jnp.broadcast_to(down_sparse, (k,)),
        }
        return FedState(clients, server, state.key), metrics

    return Federation(client, init, round_fn)


def make_round_fn(config: Config, env: DynamicEnv, strategy: Strategy):
    return make_federation(config, env, strategy).round


def make_chunk_fn(round_fn, chunk_rounds: int, total_rounds: int):
    """`chunk(states, start_round) -> (states, metrics)` for states with a leading runs axis (seeds,
    batched hyperparameters): a scan over `chunk_rounds` rounds of the round vmapped over runs; metrics
    come back as (runs, chunk_rounds, ...). Rounds at or past `total_rounds` are skipped by a real cond
    (the start index is unbatched), so a last partial chunk reuses the same compiled program.

    The runs vmap sits inside the cond, not around it: JAX cannot vmap a cond whose branches call the
    host (the gymnasium tasks' `io_callback`)."""
    runs_round = jax.vmap(round_fn, in_axes=(0, None))

    def chunk(states, start_round):
        def body(s, r):
            traced = {}  # the run branch's metric shapes, so that skip need not trace the round again

            def run(s):
                s, metrics = runs_round(s, r)
                traced["metrics"] = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), metrics)
                return s, metrics

            def skip(s):
                shapes = traced.get("metrics") or jax.eval_shape(runs_round, s, r)[1]
                return s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

            return jax.lax.cond(r < total_rounds, run, skip, s)

        states, metrics = jax.lax.scan(body, states, start_round + jnp.arange(chunk_rounds))
        return states, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metrics)

    return chunk
