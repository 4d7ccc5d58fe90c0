"""A FLOP and byte model of one client update, and the roofline bound it puts on a card.

One client-update (experiments/bench.py) is one env step plus one critic update; every `policy_delay`
steps also the actor update, the soft target updates and (AM) the auxiliary model's meta-gradient; every
`topology_interval` steps (ST) drop/grow. Each piece is costed on its own for ONE client; the model is the
schedule-weighted sum:

    cost = env + act + critic + (actor + targets + aux) / policy_delay + drop_grow / topology_interval

FLOPs are XLA's cost analysis of the compiled piece: every operation, not only the matmuls (masks, Adam,
ReLUs, the TD target, the second-order terms of the meta-gradient). `matmul_flops` counts the dense
matmuls of plain TD3 by hand; the tests check XLA's count against it.

Bytes are the piece's compulsory traffic, read off its jaxpr: every input that some operation reads
(parameters, masks, optimizer moments, targets, the sampled batch) once, plus every output that is not an
input passed through (what the piece writes back), once. A piece cannot run without moving these between
device memory and the chip unless they stay in cache from the piece before; at large K the clients' state
(MBs each) far exceeds the L2 cache, so this is a lower bound on HBM traffic there. XLA's own "bytes
accessed" (every kernel's operands and results, no reuse) is kept as `kernel_bytes`: it is an upper bound
on traffic, not a floor: on an H100, measured rates exceeded the bound it gave.

Roofline: a client update cannot take less than max(FLOPs / peak FLOP/s, bytes / peak bandwidth). Peaks
are the vendor's dense figures: f32 matmuls run on TF32 tensor cores by default in JAX on these cards.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jax_core

from envs.dynamic import DynamicEnv
from fdrl_jax.auxiliary import update_aux
from fdrl_jax.client import drop_grow_agent
from fdrl_jax.config import Config
from fdrl_jax.replay import Batch
from fdrl_jax.sharding import CLIENTS
from fdrl_jax.td3 import init_agent, make_td3_for, update_actor, update_critic, update_targets

# device_kind fragment -> (dense TF32 tensor-core FLOP/s, memory bandwidth B/s), vendor datasheets (SXM)
PEAKS = {
    "H100": (494.7e12, 3.35e12),
    "H200": (494.7e12, 4.8e12),
    "A100": (156e12, 2.04e12),
}


def card_peaks(device_kind: str) -> tuple[float, float] | None:
    for name, peaks in PEAKS.items():
        if name in device_kind:
            return peaks
    return None


def _nbytes(var) -> int:
    aval = var.aval
    try:
        itemsize = np.dtype(aval.dtype).itemsize
    except TypeError:  # PRNG key arrays: their raw uint32 words
        itemsize = 8
    return int(np.prod(aval.shape, dtype=np.int64)) * itemsize


def _one_client(fn):
    """`fn` of one client's arguments, inside a clients vmap of one (the env piece's shared reset names it)."""
    lead = lambda x: x[None]
    return lambda *args: jax.tree.map(lambda x: x[0], jax.vmap(fn, axis_name=CLIENTS)(*jax.tree.map(lead, args)))


def traffic(fn, *args) -> int:
    """Compulsory bytes of `fn(*args)`: inputs read by some operation, plus outputs not passed through."""
    jaxpr = jax.make_jaxpr(fn, axis_env=[(CLIENTS, 1)])(*args).jaxpr
    read = {id(v): v for eqn in jaxpr.eqns for v in eqn.invars if isinstance(v, jax_core.Var)}
    inputs = {id(v) for v in (*jaxpr.invars, *jaxpr.constvars)}
    written = {id(v): v for v in jaxpr.outvars if isinstance(v, jax_core.Var) and id(v) not in inputs}
    return sum(_nbytes(v) for i, v in read.items() if i in inputs) + sum(_nbytes(v) for v in written.values())


def _cost(fn, *args) -> dict[str, float]:
    # donated, as in the round: state that a piece leaves alone is not copied, so not counted as traffic
    analysis = jax.jit(_one_client(fn), donate_argnums=tuple(range(len(args)))).lower(*args).compile().cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older jax: one dict per computation
        analysis = analysis[0]
    return {"flops": float(analysis.get("flops", 0.0)), "bytes": float(traffic(fn, *args)),
            "kernel_bytes": float(analysis.get("bytes accessed", 0.0))}


def update_pieces(config: Config, env: DynamicEnv) -> dict[str, tuple]:
    """Each piece of one client-update of `config` as (step, carry, weight): `step(carry) -> carry` is the
    piece for ONE client, and `weight` how often it runs per client-update (its schedule)."""
    td3 = make_td3_for(config, env)
    key = jax.random.key(0)
    agent = init_agent(td3, key, key)
    b = config.td3.batch_size
    # a batch of real-looking values: zeros can hide work (and run faster) on some kernels
    k_obs, k_act, k_next = jax.random.split(jax.random.key(1), 3)
    batch = Batch(jax.random.normal(k_obs, (b, env.obs_dim)), jax.random.uniform(k_act, (b, env.act_dim), minval=-1),
                  jnp.ones(b), jax.random.normal(k_next, (b, env.obs_dim)), jnp.zeros(b))
    centre = env.sample_centre(key)
    state = env.reset(key, centre)
    delay = 1 / config.td3.policy_delay

    def act(carry):  # the action feeds back into the observation so that the loop cannot hoist it
        a, obs = carry
        action, _ = td3.actor.apply(a.actor.variables, obs)
        return a, obs + 1e-6 * jnp.sum(action)

    def learner(update):  # the batch rides in the carry: each client learns from its own, as in the round
        return lambda carry: (update(*carry), carry[1])

    pieces = {
        # the round's env step: clients reset together, on steps where any is done (DynamicEnv.step)
        "env": (lambda s: env.step(key, s, jnp.zeros(env.act_dim), centre, reset_axis=CLIENTS)[0], state, 1.0),
        "act": (act, (agent, state.obs), 1.0),
        "critic": (learner(lambda a, bt: update_critic(td3, a, bt, key)[0]), (agent, batch), 1.0),
        "actor": (learner(lambda a, bt: update_actor(td3, a, bt)[0]), (agent, batch), delay),
        "targets": (lambda a: update_targets(td3, a), agent, delay),
    }
    if config.am:
        pieces["aux"] = (learner(lambda a, bt: update_aux(td3, a, bt, bt, key)[0]), (agent, batch), delay)
    if config.st and config.sparse.sparsity > 0 and config.sparse.drop_fraction > 0:
        pieces["drop_grow"] = (lambda a: drop_grow_agent(a, key, jnp.float32(0.1)), agent,
                               1 / config.sparse.topology_interval)
    return pieces


def update_cost(config: Config, env: DynamicEnv) -> dict:
    """FLOPs and bytes of one client-update of `config` (per piece and in total, schedule-weighted)."""
    parts = update_pieces(config, env)
    pieces = {name: _cost(step, carry) for name, (step, carry, _) in parts.items()}
    weights = {name: weight for name, (_, _, weight) in parts.items()}
    total = {m: sum(weights[p] * pieces[p][m] for p in pieces) for m in ("flops", "bytes", "kernel_bytes")}
    return {"pieces": pieces, "weights": weights, **total}


def roofline(cost: dict, device_kind: str) -> dict | None:
    """The bound in client-updates/s on this card, and which resource sets it; None for unknown cards."""
    peaks = card_peaks(device_kind)
    if peaks is None:
        return None
    flops_s, bytes_s = peaks
    compute, memory = flops_s / cost["flops"], bytes_s / cost["bytes"]
    return {"bound_updates_per_s": min(compute, memory), "compute_bound": compute, "memory_bound": memory,
            "limited_by": "compute" if compute < memory else "memory", "peak_flops": flops_s, "peak_bytes_s": bytes_s}


def matmul_flops(obs_dim: int, act_dim: int, hidden: int, batch: int) -> dict[str, int]:
    """Dense matmul FLOPs of plain TD3's critic and actor updates, by hand (2 per multiply-add).

    Forward of a layer n_in -> n_out on B rows: 2 B n_in n_out; its weight gradient the same; its input
    gradient the same, needed for every layer but a network's first (nothing upstream to differentiate)."""
    h = hidden
    actor = [(obs_dim, h), (h, h), (h, act_dim)]
    critic = [(obs_dim + act_dim, h), (h, h), (h, 1)]
    fwd = lambda layers: sum(2 * batch * i * o for i, o in layers)
    input_grads = lambda layers: sum(2 * batch * i * o for i, o in layers[1:])
    # critic update: target actor and both target critics forward, both critics forward and backward
    critic_update = fwd(actor) + 2 * fwd(critic) + 2 * (2 * fwd(critic) + input_grads(critic))
    # actor update: actor forward, Q1 forward, Q1 input gradients (down to the action input), actor backward
    q1_to_action = input_grads(critic) + 2 * batch * act_dim * h
    actor_update = 2 * fwd(actor) + input_grads(actor) + fwd(critic) + q1_to_action
    return {"critic": critic_update, "actor": actor_update}
