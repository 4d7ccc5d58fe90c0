"""The library's entry point: one configuration's whole compiled program.

`make_program(config)` makes every wiring choice that a run needs and returns them made: the environment
and strategy (unless given), the runs × clients vmaps (one flat axis on one device; nested when the clients
are sharded over a mesh, whose axis cannot merge with the runs axis in front of it), the clients' shared
reset conditional, the shardings, and the donation of the round state. `fdrl run`, `fdrl table` and
`fdrl bench` all build their programs here.

    program = make_program(Config(task="pendulum", rounds=20))
    state = program.init(*program.init_args)          # (runs, clients, ...) leaves
    for start in range(0, 20, program.chunk_rounds):
        state, metrics = program.chunk(state, start)  # metrics["eval_return"]: (runs, chunk rounds, clients)
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from envs.dynamic import DynamicEnv
from fdrl_jax import sharding
from fdrl_jax.config import Config, validate
from fdrl_jax.client import ClientFns
from fdrl_jax.round import FedState, _flat_local_phase, _make_chunk, _make_federation
from fdrl_jax.strategies.base import Strategy


class Program(NamedTuple):
    config: Config
    env: DynamicEnv
    strategy: Strategy
    # init(*init_args) -> the round state of len(keys) runs (leaves (runs, clients, ...)), jitted and sharded
    init: Callable[..., FedState]
    init_args: tuple  # (keys,), or (keys, each run's psi) for an env that keeps psi as a leaf
    # chunk(state, start_round) -> (state, metrics): `chunk_rounds` rounds, the state donated; metrics
    # are (runs, chunk_rounds, clients) arrays, and rounds at or past `config.rounds` are skipped
    chunk: Callable[[FedState, Any], tuple[FedState, dict]]
    chunk_rounds: int
    abstract: FedState  # init's result as shapes and dtypes: sized and compiled against before any state is made
    shardings: Any  # of the round state over the mesh's clients axis; None on one device
    # local(clients, t0) -> (clients, metrics): the clients' local phase over runs x clients, as the round
    # runs it (what `fdrl bench` times)
    local: Callable
    # the pure, unjitted functions the program is made of, for transformations of one's own: ONE run's
    # run_init(key, obs_noise=None) -> state (leaves (clients, ...)) and run_round(state, round_index) ->
    # (state, metrics (clients,)); client: one client's init, step, local phase and TD3 update functions
    run_init: Callable[..., FedState]
    run_round: Callable[[FedState, Any], tuple[FedState, dict]]
    client: ClientFns


def make_program(config: Config, env: DynamicEnv | None = None, strategy: Strategy | None = None,
                 mesh: Mesh | None = None, keys: jax.Array | None = None,
                 obs_noise: jax.Array | None = None) -> Program:
    """`config`'s program for `keys` (default: `config.seeds` runs from `config.seed`). `env`, `strategy`:
    made from the config unless given. `mesh`: shard the clients over its devices
    (`fdrl_jax.sharding.client_mesh`). `obs_noise`: each run's psi, for an env with `noise_leaf` (runs of
    different noise levels in one program)."""
    config = validate(config)
    if env is None:
        from envs import make_env

        env = make_env(config.task, config.env, config.clients * config.seeds)
    if strategy is None:
        from fdrl_jax.strategies import make_strategy

        strategy = make_strategy(config, env)
    fed = _make_federation(config, env, strategy)
    if keys is None:
        keys = jax.random.split(jax.random.key(config.seed), config.seeds)
    init_args = (keys,) if obs_noise is None else (keys, jnp.asarray(obs_noise))
    chunk_rounds = min(config.chunk_rounds, config.rounds)
    # one flat runs x clients axis on one device; nested vmaps where the clients axis is sharded
    chunk_fn = _make_chunk(fed.round, chunk_rounds, config.rounds, None if mesh else fed.runs_round)
    init_fn = jax.vmap(fed.init) if mesh else fed.runs_init  # the same values (tests/test_round.py)
    if mesh is None:
        local = _flat_local_phase(fed.client, 2)
    else:
        local = jax.vmap(jax.vmap(fed.client.local_phase, in_axes=(0, None)), in_axes=(0, None))
    chunk, init, shardings = sharding.jit_sharded(chunk_fn, init_fn, init_args, mesh)
    return Program(config, env, strategy, init, init_args, chunk, chunk_rounds,
                   jax.eval_shape(init_fn, *init_args), shardings, local, fed.init, fed.round, fed.client)
