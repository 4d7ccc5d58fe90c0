"""The federated round as one compiled step (docs/design.md §1, §3). Public through
`fdrl_jax.make_program`, which makes the choices among the variants here; only `FedState` is exported.

`_make_federation(config, env, strategy).round` is a pure `round(state, round_index) -> (state, metrics)`
that, for all clients at once (vmapped leading axis), runs N_c local env steps with one update each,
drop/grow on schedule, upload, aggregation (+ top-k pruning under ST), broadcast, evaluation of the
global model on every client's environment, and communication accounting.
`runs_round` is the same round over a leading runs axis (seeds, batched cells), with the per-client work
vmapped once over runs x clients, whose env steps share one reset conditional; `runs_init` makes its
initial state the same way. `_make_chunk` scans a chunk of rounds of all runs into one call.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.dynamic import DynamicEnv
from fdrl_jax import diagnostics
from fdrl_jax.client import ClientFns, ClientState, make_client_update
from fdrl_jax.communication import payload_bytes
from fdrl_jax.config import Config, local_steps
from fdrl_jax.evaluation import stops_early
from fdrl_jax.sharding import CLIENTS
from fdrl_jax.strategies.base import Strategy, is_network


@struct.dataclass
class FedState:
    clients: ClientState  # every leaf has a leading clients axis K
    server: Any
    key: jax.Array  # the run's key; fold_in(round) gives each round's evaluation key


class _Federation(NamedTuple):
    client: ClientFns
    init: Callable[[jax.Array], FedState]
    # one run; composes with any transformation (vmap over runs, clients sharded over devices)
    round: Callable[[FedState, jax.Array], tuple[FedState, dict]]
    # `round` over a leading runs axis, per-client work on one flat axis (for state on one device)
    runs_round: Callable[[FedState, jax.Array], tuple[FedState, dict]]
    # `init` over a leading runs axis (`jax.vmap(init)`'s values), the clients' on the same flat axis
    runs_init: Callable[..., FedState]


# Every per-client vmap (`_vmap_flat`) is named `CLIENTS`, which the shared reset conditional's `lax.psum`
# needs: JAX keys its trace caches on the named axes in scope, so a name on one vmap and not on another
# would trace MJX's inner jits (envs/mujoco.py) once more for each.
def _vmap_flat(fn: Callable, in_axes: tuple, lead: int) -> Callable:
    """`fn` vmapped over the `lead` leading axes of its batched arguments (in_axes 0), as ONE vmap over
    their flattened product, named `CLIENTS`, outputs reshaped back. Nested vmaps batch `fn`'s jaxpr
    (its while loops: MJX's solver, the local phase's segments) once per level; flattened, the runs x
    clients round traces in about 60% of the time. The reshapes are free on one device; a clients axis
    sharded over devices cannot be merged with the runs axis in front of it, so the sharded round keeps
    nested vmaps."""
    if lead == 1:
        return jax.vmap(fn, in_axes=in_axes, axis_name=CLIENTS)

    def flat_fn(*args):
        batched = [a for a, ax in zip(args, in_axes) if ax == 0]
        shape = jax.tree.leaves(batched)[0].shape[:lead]
        n = math.prod(shape)
        flat = lambda x: x.reshape((n,) + x.shape[lead:])
        args = [jax.tree.map(flat, a) if ax == 0 else a for a, ax in zip(args, in_axes)]
        out = jax.vmap(fn, in_axes=in_axes, axis_name=CLIENTS)(*args)
        return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), out)

    return flat_fn


def _flat_local_phase(client: ClientFns, lead: int) -> Callable:
    """`client.local_phase` over `lead` leading axes as one vmap, whose clients skip the MJX tasks'
    resets together on steps where none of them is done (`DynamicEnv.step`'s `reset_axis`)."""
    return _vmap_flat(functools.partial(client.local_phase, reset_axis=CLIENTS), (0, None), lead)


def _make_inits(client: ClientFns, strategy: Strategy, k: int) -> tuple[Callable, Callable]:
    """(init of one run, init of a leading runs axis with the clients on one flat axis)."""
    def run_keys(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """(the shared weights' key, the clients' keys (K,), their centres' keys (K,), the run's key)."""
        k_weights, k_clients, k_centres, k_run = jax.random.split(key, 4)
        return k_weights, jax.random.split(k_clients, k), jax.random.split(k_centres, k), k_run

    def init(key: jax.Array, obs_noise: jax.Array | None = None) -> FedState:
        """One run: shared initial weights (the server's model), per-client masks, physics and streams.
        `obs_noise`: the run's psi when the env keeps it as a leaf (`DynamicEnv.noise_leaf`)."""
        k_weights, k_clients, k_centres, k_run = run_keys(key)
        clients = _vmap_flat(client.init, (None, 0, 0, None), 1)(k_weights, k_clients, k_centres, obs_noise)
        clients = strategy.init_clients(clients)
        return FedState(clients, strategy.init_server(clients), k_run)

    def runs_init(keys: jax.Array, obs_noise: jax.Array | None = None) -> FedState:
        """`jax.vmap(init)(keys, obs_noise)`, the clients made on one flat runs x clients axis, as the
        runs round has them: the MJX reset of their first episodes is batched once, and traced once for
        the initial state and the round."""
        k_weights, k_clients, k_centres, k_run = jax.vmap(run_keys)(keys)
        per_client = lambda x: jnp.broadcast_to(x[:, None], k_clients.shape[:2] + x.shape[1:])
        noise, noise_axis = (None, None) if obs_noise is None else (per_client(jnp.asarray(obs_noise)), 0)
        clients = _vmap_flat(client.init, (0, 0, 0, noise_axis), 2)(per_client(k_weights), k_clients, k_centres, noise)
        clients = jax.vmap(strategy.init_clients)(clients)
        return FedState(clients, jax.vmap(strategy.init_server)(clients), k_run)

    return init, runs_init


def _make_federation(config: Config, env: DynamicEnv, strategy: Strategy) -> _Federation:
    client = make_client_update(config, env, strategy)
    n_local = local_steps(config)
    k = config.clients

    init, runs_init = _make_inits(client, strategy, k)
    exchange = _make_exchange(strategy, k, config.diagnose_returns)

    def make_round(lead: int, shared_reset: bool):
        """The round over `lead` leading axes: 1 = one run's clients, 2 = runs x clients. `shared_reset`:
        the clients' env steps share one reset conditional, and their evaluation ends with the last
        episode's end where that pays (`stops_early`). Not for `round`: under an outer vmap over runs the
        conditional becomes a select (no saving, and a host call refuses a while loop's), and with the
        clients sharded its predicate would be an all-reduce on every env step."""
        per_run = (lambda f: f) if lead == 1 else jax.vmap
        local = _flat_local_phase(client, lead) if shared_reset else _vmap_flat(client.local_phase, (0, None), lead)
        stop_axis = CLIENTS if shared_reset and stops_early(env) else None
        evaluate = _vmap_flat(functools.partial(client.evaluate, stop_axis=stop_axis), (0, 0, 0, 0), lead)

        def round_fn(state: FedState, round_index: jax.Array) -> tuple[FedState, dict]:
            t0 = round_index * n_local
            clients, train = local(state.clients, t0)
            # the global model and the diagnostic ones play the same episodes (same keys), for paired returns
            eval_keys = per_run(lambda key: jax.random.split(jax.random.fold_in(key, round_index), k))(state.key)
            if config.diagnose_returns:
                own = evaluate(clients.agent.actor.variables, clients.centre, eval_keys, clients.eval_env)
                train = {**train, "client_return": own}
            clients, server, actors, comm = per_run(exchange)(clients, state.server)
            unpruned = comm.pop(UNPRUNED_ACTORS, None)
            returns = evaluate(actors, clients.centre, eval_keys, clients.eval_env)
            if unpruned is not None:
                comm["eval_return_unpruned"] = evaluate(unpruned, clients.centre, eval_keys, clients.eval_env)
            metrics = {"eval_return": returns, **train, **comm}  # (K,) each, after any runs axis
            return FedState(clients, server, state.key), metrics

        return round_fn

    return _Federation(client, init, make_round(1, shared_reset=False), make_round(2, shared_reset=True), runs_init)


def aggregate_and_prune(strategy: Strategy, server: Any, payloads: dict, weights: jax.Array
                        ) -> tuple[Any, dict, dict]:
    """Aggregation of the stacked uploads, then ST's top-k pruning where the strategy has it; returns
    (server, global payload, the aggregate before pruning)."""
    server, aggregate = strategy.aggregate(server, payloads, weights)
    pruned = aggregate if strategy.prune is None else strategy.prune(aggregate, payloads)
    return server, pruned, aggregate


def server_step(strategy: Strategy, server: Any, payloads: dict, weights: jax.Array) -> tuple[Any, dict]:
    """The server's part of a round: `aggregate_and_prune` and the strategy's commit; returns (server,
    global payload)."""
    server, global_payload, _ = aggregate_and_prune(strategy, server, payloads, weights)
    return strategy.commit(server, global_payload, payloads)


def download_steps(strategy: Strategy) -> list[Callable]:
    """One client's steps after the server's, each `(client, global payload, server) -> client`: adopt the
    global payload (ST re-syncs masks and moments there), then the strategy's local steps on it (FRD's and
    SCCD's distillation)."""
    return [strategy.download] + ([strategy.after_download] if strategy.after_download is not None else [])


def client_download(strategy: Strategy, client: ClientState, global_payload: dict, server: Any) -> ClientState:
    """`download_steps` of one client, in turn."""
    for step in download_steps(strategy):
        client = step(client, global_payload, server)
    return client


UNPRUNED_ACTORS = "unpruned actors"  # the exchange's actors to evaluate before pruning, taken out by the round


def _make_exchange(strategy: Strategy, k: int, diagnose_returns: bool = False) -> Callable:
    def exchange(clients: ClientState, server):
        """One run's upload, aggregation (+ ST's pruning), broadcast and download; the actors to evaluate,
        and the metrics (communication, and ST's diagnostics)."""
        payloads = jax.vmap(strategy.upload, in_axes=(0, None))(clients, server)
        server_mid, pruned, aggregate = aggregate_and_prune(strategy, server, payloads, strategy.weights(clients))
        server, global_payload = strategy.commit(server_mid, pruned, payloads)
        for step in download_steps(strategy):  # one vmap each: one vmap of both fuses otherwise, an ulp apart
            clients = jax.vmap(step, in_axes=(0, None, None))(clients, global_payload, server)
        metrics = _communication(payloads, global_payload, k)
        pruned_networks = [n for n, e in payloads.items() if is_network(e)] if strategy.prune is not None else []
        if pruned_networks:
            metrics.update(_pruning_diagnostics(payloads, aggregate, pruned, pruned_networks, k))
            if diagnose_returns:  # the same strategy's server, had it committed the aggregate unpruned
                unpruned_server, _ = strategy.commit(server_mid, aggregate, payloads)
                metrics[UNPRUNED_ACTORS] = strategy.eval_actor(unpruned_server, clients)
        return clients, server, strategy.eval_actor(server, clients), metrics

    return exchange


def _communication(payloads: dict, global_payload: dict, k: int) -> dict:
    up_dense, up_sparse = jax.vmap(payload_bytes)(payloads)
    down_dense, down_sparse = payload_bytes(global_payload)
    return {
        "upload_bytes_dense": up_dense,
        "upload_bytes_sparse": up_sparse,
        "download_bytes_dense": jnp.broadcast_to(down_dense, (k,)),
        "download_bytes_sparse": jnp.broadcast_to(down_sparse, (k,)),
    }


def _pruning_diagnostics(payloads: dict, aggregate: dict, pruned: dict, names: list[str], k: int) -> dict:
    """ST's server-side diagnostics of each uploaded network (`fdrl_jax.diagnostics`), (K,) each."""
    out = {}
    for n in names:
        out[f"mask_overlap_clients/{n}"], out[f"mask_overlap_global/{n}"] = diagnostics.mask_overlaps(
            payloads[n]["masks"], pruned[n]["masks"])
        mass = diagnostics.pruned_mass(aggregate[n]["params"], pruned[n]["params"], pruned[n]["masks"])
        out[f"prune_mass/{n}"] = jnp.broadcast_to(mass, (k,))
    return out


def _make_chunk(round_fn, chunk_rounds: int, total_rounds: int, runs_round=None):
    """`chunk(states, start_round) -> (states, metrics)` for states with a leading runs axis (seeds,
    batched hyperparameters): a scan over `chunk_rounds` rounds of the round vmapped over runs; metrics
    come back as (runs, chunk_rounds, ...). Rounds at or past `total_rounds` are skipped by a real cond
    (the start index is unbatched), so a last partial chunk reuses the same compiled program.

    The runs vmap sits inside the cond, not around it: JAX cannot vmap a cond whose branches call the
    host (the gymnasium tasks' `io_callback`).

    `runs_round`: the round over runs x clients, by default `round_fn` vmapped over runs; pass
    `_Federation.runs_round` (the same values, a shorter trace) when the clients axis is not sharded."""
    runs_round = runs_round or jax.vmap(round_fn, in_axes=(0, None))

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
