"""The federated baselines: aggregations on hand-made inputs, client terms by hand, and end-to-end runs."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdrl_jax import sparse
from fdrl_jax.config import AuxConfig, SparseConfig, TD3Config
from fdrl_jax.round import _make_chunk, _make_federation
from fdrl_jax.strategies import make_afedpg, make_fedkl, make_frd, make_frl, make_strategy
from fdrl_jax.strategies.afedpg import alpha_at, server_steps
from fdrl_jax.strategies.fedkl import adapt, kl
from fdrl_jax.td3 import make_td3_for
from tests.helpers import index, make_env, small_config


def _net(kernel, bias):
    k = jnp.asarray(kernel, jnp.float32)
    return {"params": {"d": {"kernel": k, "bias": jnp.asarray(bias, jnp.float32)}}, "masks": {"d": {"kernel": k != 0}}}


def test_frl_sample_weighted_mean_of_online_networks_and_targets():
    # two clients with 1 and 3 samples: weights 1/4, 3/4 for every network, targets included
    payloads = {
        "actor": _net([[[1.0, 2.0]], [[5.0, 6.0]]], [[0.0], [4.0]]),
        "critic": _net([[[2.0]], [[6.0]]], [[1.0], [1.0]]),
        "actor_target": _net([[[0.0, 4.0]], [[4.0, 8.0]]], [[8.0], [0.0]]),
        "critic_target": _net([[[1.0]], [[1.0]]], [[0.0], [2.0]]),
    }
    strategy = make_frl()
    _, out = strategy.aggregate(None, payloads, jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(out["actor"]["params"]["d"]["kernel"], [[4.0, 5.0]])
    np.testing.assert_allclose(out["actor"]["params"]["d"]["bias"], [3.0])
    np.testing.assert_allclose(out["critic"]["params"]["d"]["kernel"], [[5.0]])
    np.testing.assert_allclose(out["actor_target"]["params"]["d"]["kernel"], [[3.0, 7.0]])
    np.testing.assert_allclose(out["actor_target"]["params"]["d"]["bias"], [2.0])
    np.testing.assert_allclose(out["critic_target"]["params"]["d"]["bias"], [1.5])


def test_fedkl_doubling_halving_rule_and_clamps():
    target = 1.0
    assert float(adapt(jnp.float32(4.0), 0.5, target, 1e-8)) == 2.0  # below target / 1.1: halve
    assert float(adapt(jnp.float32(4.0), 2.0, target, 1e-8)) == 8.0  # above target * 1.1: double
    assert float(adapt(jnp.float32(4.0), 1.05, target, 1e-8)) == 4.0  # within the band: keep
    assert float(adapt(jnp.float32(16.0), 2.0, target, 1e-8)) == 20.0  # clamp high
    assert float(adapt(jnp.float32(1.0), 0.0, target, 1.0)) == 1.0  # sigma never below its initial value
    assert float(adapt(jnp.float32(1.5e-8), 0.0, target, 1e-8)) == pytest.approx(1e-8)


def test_fedkl_penalty_by_hand_and_adaptation_after_an_actor_step():
    config = small_config(method="FedKL", td3=TD3Config(hidden=8, batch_size=4, warmup_steps=2))
    env = make_env(config)
    td3 = make_td3_for(config, env)
    strategy = make_fedkl(policy_std=0.5, kl_target=1e-4, global_target=2e-4, beta=2.0, sigma=3.0)
    fed_init = _make_federation(config, env, strategy)
    client = jax.tree.map(lambda x: x[0], fed_init.init(jax.random.key(0)).clients)
    agent, fed = client.agent, client.fed
    obs = jax.random.normal(jax.random.key(1), (4, env.obs_dim))
    moved = jax.tree.map(lambda p: p + 0.05, agent.actor.params)
    masks = agent.actor.masks
    mu0, _ = td3.actor.apply(agent.actor.variables, obs)
    mu1, _ = td3.actor.apply({"params": moved, "masks": masks}, obs)
    s = 0.5 * env.max_action
    kl_hand = np.sum((np.asarray(mu0) - np.asarray(mu1)) ** 2, axis=-1) / (2 * s**2)
    np.testing.assert_allclose(kl(td3, agent.actor.params, moved, masks, obs, 0.5), kl_hand, rtol=1e-5)
    assert kl_hand.mean() > 1.1 * 2e-4  # the move below is large against both targets
    batch = client.buffer.data.__class__(obs, None, None, None, None)  # only the states matter here
    penalty, _ = strategy.actor_terms(fed, td3, moved, masks, batch)
    expected = 2.0 * kl_hand.mean() + 3.0 * np.mean(np.sqrt(np.maximum(kl_hand, 1e-8)))
    assert float(penalty) == pytest.approx(expected, rel=1e-5)
    # after a step that moved the actor a lot: both KLs exceed their targets -> beta and sigma double
    stepped = agent.replace(actor=agent.actor.with_params(moved))
    fed2 = strategy.after_actor(fed, td3, stepped, batch)
    assert (float(fed2.beta), float(fed2.sigma), int(fed2.updates)) == (4.0, 6.0, 1)
    # no movement: both KLs ~0 -> beta halves, sigma stays at its floor (its initial value)
    fed3 = strategy.after_actor(fed, td3, agent, batch)
    assert (float(fed3.beta), float(fed3.sigma)) == (1.0, 3.0)


def test_frd_averages_actions_and_distillation_pulls_each_actor_to_them():
    config = small_config(method="FRD", td3=TD3Config(hidden=8, batch_size=4, warmup_steps=2))
    env = make_env(config)
    strategy = make_frd(config, env, public_states=64, distill_steps=30, distill_batch=32, coef=1.0)
    actions = jnp.array([[[1.0], [0.0]], [[3.0], [-2.0]], [[5.0], [2.0]]])  # 3 clients, 2 public states
    _, out = strategy.aggregate(None, {"actions": actions}, jnp.array([1.0, 1.0, 2.0]))
    np.testing.assert_allclose(out["actions"], [[3.5], [0.5]])  # weights 1/4, 1/4, 1/2

    fed = _make_federation(config, env, strategy)
    state = fed.init(jax.random.key(0))
    server = state.server
    assert server["public_states"].shape == (64, env.obs_dim)
    np.testing.assert_allclose(np.linalg.norm(server["public_states"][:, :2], axis=1), 1.0, rtol=1e-5)  # cos, sin
    payloads = jax.vmap(strategy.upload, in_axes=(0, None))(state.clients, server)
    _, target = strategy.aggregate(server, payloads, jnp.ones(config.clients))
    target = {"actions": jnp.full_like(target["actions"], 0.7)}  # a target none of the actors meets
    td3 = make_td3_for(config, env)

    def gap(client):
        mu, _ = td3.actor.apply(client.agent.actor.variables, server["public_states"])
        return float(jnp.mean((mu - 0.7) ** 2))

    client = jax.tree.map(lambda x: x[0], state.clients)
    after = strategy.after_download(strategy.download(client, target, server), target, server)
    assert gap(after) < 0.5 * gap(client)
    np.testing.assert_array_equal(after.agent.critic.params["SparseMLP_0"]["SparseDense_0"]["kernel"],
                                  client.agent.critic.params["SparseMLP_0"]["SparseDense_0"]["kernel"])  # local


def test_afedpg_normalised_momentum_steps_in_arrival_order():
    theta, zeros = {"w": jnp.zeros(2)}, {"w": jnp.zeros(2)}
    deltas = {"w": jnp.array([[3.0, 4.0], [0.0, 1.0]])}
    # version 0: alpha = 1, so d is the arriving update itself; client 1 arrives first
    out, prev, d, k = server_steps(theta, theta, zeros, jnp.int32(0), 1.0, deltas, jnp.array([1, 0]), 0)
    np.testing.assert_allclose(out["w"], [0.6, 1.8], rtol=1e-6)  # [0, 1] then + [3, 4] / 5
    np.testing.assert_allclose(prev["w"], [0.0, 1.0], rtol=1e-6)
    assert int(k) == 2
    # later version: alpha = 4^(-4/5) mixes the momentum; by hand in NumPy
    a = 4.0 ** -0.8
    assert float(alpha_at(3)) == pytest.approx(a)
    d0, t = np.array([1.0, 0.0]), np.array([0.0, 0.0])
    for g in (np.array([3.0, 4.0]), np.array([0.0, 1.0])):  # arrival order 0, 1
        d0 = (1 - a) * d0 + a * g
        t = t + 2.0 * d0 / np.linalg.norm(d0)
    out, _, d, _ = server_steps(theta, theta, {"w": jnp.array([1.0, 0.0])}, jnp.int32(3), 2.0, deltas,
                                jnp.array([0, 1]), 3)
    np.testing.assert_allclose(out["w"], t, rtol=1e-5)
    np.testing.assert_allclose(d["w"], d0, rtol=1e-5)


def test_afedpg_orders_by_compute_time_and_calibrates_eta_to_the_median_norm():
    strategy = make_afedpg()
    net = lambda p: {"params": {"w": p}, "masks": {"w": jnp.ones(p.shape, bool)}}
    server = {"global": {"actor": net(jnp.zeros(2)), "critic": net(jnp.zeros(1))}, "theta_prev": {"w": jnp.zeros(2)},
              "d": {"w": jnp.zeros(2)}, "k": jnp.int32(0), "eta": jnp.float32(0.0), "rounds": jnp.int32(0)}
    payloads = {"actor": net(jnp.array([[3.0, 4.0], [0.0, 1.0], [0.0, 2.0]])), "critic": net(jnp.ones((3, 1))),
                "compute_time": jnp.array([3.0, 1.0, 2.0])}
    server2, global_payload = strategy.aggregate(server, payloads, jnp.ones(3))
    assert float(server2["eta"]) == pytest.approx(2.0)  # median of the norms 5, 1, 2
    # arrivals 1, 2, 0 with alpha 1 and eta 2: [0, 2], then [0, 4], then + 2 [3, 4] / 5
    np.testing.assert_allclose(global_payload["actor"]["params"]["w"], [1.2, 5.6], rtol=1e-6)
    assert int(server2["k"]) == 3


# Each method with both modules (Ours+X): its aggregation and hooks (checked by hand above), ST's pruning of
# what it shares and AM inside the client, in one round. The fast tier runs Ours+AFedPG's (the asynchronous
# server); Ours+QAvg's, Ours+SCCD's and Ours+FRD's rounds are test_round.py's st_runs, test_sccd.py's
# sccd_round and the shared auxiliary model's test below. Ours+FedKL (its penalty checked by hand above),
# Ours+FRL (QAvg's path with a sample-weighted mean), plain X (the same path without the two wrappers) and
# the ablations ST+X and AM+X in the slow tier: each variant is a program of its own, 10-30 s of compiling
# on 2 cores.
FAST = {"Ours+AFedPG"}
VARIANTS = [prefix + base if prefix + base in FAST else pytest.param(prefix + base, marks=pytest.mark.slow)
            for base in ("QAvg", "FRL", "AFedPG", "SCCD", "FRD", "FedKL") for prefix in ("", "ST+", "AM+", "Ours+")]


@pytest.mark.parametrize("method", VARIANTS)
def test_every_variant_runs_on_pendulum_and_layer_budgets_stay_exact_every_round(method):
    # the method's own path, ST's pruning of what it shares, AM inside the client: one compiled round
    config = small_config(method=method, rounds=2, local_steps=8, td3=TD3Config(hidden=8, batch_size=4, warmup_steps=4),
                          sparse=SparseConfig(sparsity=0.5, topology_interval=3))
    env = make_env(config)
    fed = _make_federation(config, env, make_strategy(config, env))
    chunk = jax.jit(_make_chunk(fed.round, 1, config.rounds))
    state = jax.jit(jax.vmap(fed.init))(jax.random.split(jax.random.key(0), 1))
    nets = lambda s: {n: getattr(s.clients.agent, n).masks for n in ("actor", "critic", "aux")
                      if getattr(s.clients.agent, n) is not None}
    budgets = sparse.layer_counts(nets(state))
    assert ("aux" in budgets) == config.am
    for r in range(config.rounds):
        state, metrics = chunk(state, r)
        assert np.all(np.isfinite(np.asarray(metrics["eval_return"])))
        assert np.all(np.asarray(metrics["critic_loss_n"]) > 0)  # past warm-up: every client learned
        counts = sparse.layer_counts(nets(state))  # (runs, clients) per layer: exact, for every client
        jax.tree.map(np.testing.assert_array_equal, counts, budgets)
    if config.st:
        first = sparse.layer_counts(jax.tree.map(lambda x: x[0, 0], nets(state)))
        hidden = first["actor"]["SparseMLP_0"]["SparseDense_1"]["kernel"]
        assert int(hidden) == sparse.er_count(8, 8, sparse.er_xi(0.5, 8))  # 50% of the 8x8 hidden layer


@pytest.mark.parametrize("reset", [False, True])
def test_qavg_keeps_or_empties_the_replay_buffers_after_a_round(reset):
    config = small_config(method="QAvg", local_steps=6, td3=TD3Config(hidden=8, batch_size=4, warmup_steps=3))
    config = config.replace(qavg=dataclasses.replace(config.qavg, reset_buffers=reset))
    env = make_env(config)
    strategy = make_strategy(config, env)
    assert strategy.doc["replay"] == ("emptied after every round [code]" if reset else "kept across rounds [ours]")
    fed = _make_federation(config, env, strategy)
    state, _ = jax.jit(fed.round)(jax.jit(fed.init)(jax.random.key(0)), 0)
    np.testing.assert_array_equal(state.clients.buffer.size, 0 if reset else 6)


# Ours+FRD in the fast tier (also its one round of the test above); Ours+QAvg in the slow tier
@pytest.mark.parametrize("method", [pytest.param("Ours+QAvg", marks=pytest.mark.slow), "Ours+FRD"])
def test_a_shared_auxiliary_model_is_the_global_ones_after_each_round_where_weights_are_shared(method):
    config = small_config(method=method, rounds=2, local_steps=8, td3=TD3Config(hidden=8, batch_size=4, warmup_steps=4),
                          aux=AuxConfig(share="aggregate"))
    env = make_env(config)
    strategy = make_strategy(config, env)
    fed = _make_federation(config, env, strategy)
    state = jax.jit(fed.init)(jax.random.key(0))
    budgets = sparse.layer_counts(state.clients.agent.aux.masks)
    state, _ = jax.jit(fed.round)(state, 0)
    aux = state.clients.agent.aux.variables
    same = [bool(np.all(np.asarray(x) == np.asarray(x)[:1])) for x in jax.tree.leaves(aux)]
    if method == "Ours+FRD":  # FRD shares no weights: each client's auxiliary model stays its own
        assert not all(same) and "aux" not in jax.eval_shape(strategy.upload, index(state.clients, 0), state.server)
        return
    assert all(same)  # every client adopted the aggregate, pruned back to the layer budgets
    jax.tree.map(np.testing.assert_array_equal, sparse.layer_counts(aux["masks"]), budgets)
    assert strategy.doc["aux_model"].startswith("aggregated")
