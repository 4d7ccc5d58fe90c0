"""SCCD: the split critic, the pseudo-feature Gaussian, server distillation, the client's critic round and
what is sent."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from fdrl_jax import sparse
from fdrl_jax.communication import payload_bytes
from fdrl_jax.config import SparseConfig, TD3Config
from fdrl_jax.networks import Features, SparseMLP
from fdrl_jax.round import _make_federation, aggregate_and_prune
from fdrl_jax.strategies import make_strategy
from fdrl_jax.strategies.sccd import head_variables, make_sccd, pseudo_features
from fdrl_jax.td3 import make_td3_for
from tests.helpers import index, make_env, small_config


def test_pseudo_features_have_the_sample_mean_and_covariance_and_are_clipped():
    f = jax.random.uniform(jax.random.key(0), (12, 3), minval=5.0, maxval=9.0)  # far from 0: no clipping
    draws = np.asarray(pseudo_features(jax.random.key(1), f, 200_000), np.float64)
    f64 = np.asarray(f, np.float64)
    np.testing.assert_allclose(draws.mean(0), f64.mean(0), atol=0.02)
    np.testing.assert_allclose(np.cov(draws.T), np.cov(f64.T), atol=0.03)
    shifted = pseudo_features(jax.random.key(2), f - 7.0, 1000)  # mean around 0: about half clipped
    assert float(jnp.min(shifted)) == 0.0 and 0.2 < float(jnp.mean(shifted == 0.0)) < 0.8


@pytest.fixture(scope="module")
def sccd_round():
    """One Ours+SCCD round (ST and AM on) run on 3 clients; the state after it and the pieces to take it
    apart. (test_strategies runs the other SCCD variants for two rounds, in the slow tier.)"""
    config = small_config(method="Ours+SCCD", rounds=4, local_steps=12,
                          td3=TD3Config(hidden=8, batch_size=16, warmup_steps=4), sparse=SparseConfig(sparsity=0.5))
    env = make_env(config)
    strategy = make_strategy(config, env)
    fed = _make_federation(config, env, strategy)
    state = jax.jit(fed.init)(jax.random.key(0))
    state, _ = jax.jit(fed.round)(state, 0)
    return config, env, strategy, state


def test_every_clients_layer_budgets_are_exact_after_the_round(sccd_round):
    config, _, _, state = sccd_round
    xi = sparse.er_xi(config.sparse.sparsity, config.td3.hidden)
    for name in ("actor", "critic", "aux"):
        for path, m in traverse_util.flatten_dict(getattr(state.clients.agent, name).masks).items():
            counts = np.asarray(jnp.sum(m, axis=(-2, -1)))  # (clients[, 2 critics])
            assert (counts == sparse.er_count(m.shape[-2], m.shape[-1], xi)).all(), (name, path)


def test_split_critic_is_the_feature_block_then_the_head(sccd_round):
    config, env, _, state = sccd_round
    td3 = make_td3_for(config, env)
    critic = index(state.clients.agent.critic.variables, 0)
    assert set(critic["params"]) == {"features", "head"}
    obs, act = jax.random.normal(jax.random.key(3), (5, env.obs_dim)), jnp.zeros((5, env.act_dim))
    q = td3.critic.apply(critic, obs, act)
    for i in range(2):
        c = index(critic, i)
        feats = Features((8, 8), td3.q1.xi).apply({"params": c["params"]["features"], "masks": c["masks"]["features"]},
                                                  jnp.concatenate([obs, act], -1))
        out, _ = SparseMLP((8,), 1, td3.q1.xi).apply(index(head_variables(critic), i), feats)
        np.testing.assert_allclose(q[i], out[:, 0], rtol=1e-5, atol=1e-6)


def test_server_distillation_lowers_its_loss_within_the_pruned_masks(sccd_round):
    config, _, strategy, state = sccd_round
    payloads = jax.jit(jax.vmap(strategy.upload, in_axes=(0, None)))(state.clients, state.server)
    server, averaged, _ = jax.jit(lambda *a: aggregate_and_prune(strategy, *a))(state.server, payloads,
                                                                               strategy.weights(state.clients))
    np.testing.assert_allclose(averaged["actor"]["params"]["SparseMLP_0"]["SparseDense_1"]["bias"],
                               payloads["actor"]["params"]["SparseMLP_0"]["SparseDense_1"]["bias"].mean(0), rtol=1e-6)
    server, out = jax.jit(strategy.commit)(server, averaged, payloads)
    head, dist = out["head"], out["head_dist"]
    jax.tree.map(np.testing.assert_array_equal, dist["masks"], head["masks"])  # same (pruned) support
    for p, m in zip(jax.tree.leaves(dist["params"]), jax.tree.leaves(head["masks"])):
        if p.ndim == m.ndim:  # kernels: zero outside the mask
            assert float(jnp.max(jnp.abs(jnp.where(m, 0.0, p)))) == 0.0
    x = jnp.swapaxes(payloads["pseudo_features"], 0, 1).reshape(2, -1, 8)
    y = jnp.swapaxes(payloads["pseudo_labels"], 0, 1).reshape(2, -1)
    net = SparseMLP((8,), 1, None)
    mse = lambda h: float(jnp.mean((jax.vmap(lambda v, xi: net.apply(v, xi)[0][..., 0])(h, x) - y) ** 2))
    assert mse(dist) < 0.5 * mse(head)
    assert int(state.server["round"]) == 1 and int(server["round"]) == 2  # rounds committed


def test_upload_bytes_are_the_actor_heads_and_pseudo_data(sccd_round):
    config, env, strategy, state = sccd_round
    payload = strategy.upload(index(state.clients, 0), state.server)
    n, h = config.sccd.pseudo_samples, config.td3.hidden
    assert payload["pseudo_features"].shape == (2, n, h) and payload["pseudo_labels"].shape == (2, n)
    dense, _ = payload_bytes(payload)
    actor = sum(x.size for x in jax.tree.leaves(payload["actor"]["params"]))
    heads = 2 * (h * h + h + h + 1)
    assert float(dense) == 4 * (actor + heads + 2 * n * h + 2 * n)


def test_client_critic_round_pulls_the_heads_to_h_dist_and_late_actor_step(sccd_round):
    config, env, _, state = sccd_round
    strategy = make_sccd(config, env, td_weight=0.0, critic_steps=100, late_actor_fraction=1.0)
    client = index(state.clients, 0)
    g = state.server["global"]
    shifted = jax.tree.map(lambda p: p + 0.05, g["head_dist"]["params"])
    global_payload = {"actor": g["actor"], "head": g["head"], "head_dist": {"params": shifted, "masks": g["head"]["masks"]}}
    td3 = make_td3_for(config, env)
    batch = jax.tree.map(lambda d: d[:12], client.buffer.data)

    def gap(c):
        feats_q = td3.critic.apply(c.agent.critic.variables, batch.obs, batch.action)
        with_dist = jax.tree.map(lambda x: x, c.agent.critic.variables)
        with_dist["params"] = {**with_dist["params"], "head": shifted}
        return float(jnp.mean((feats_q - td3.critic.apply(with_dist, batch.obs, batch.action)) ** 2))

    adopted = jax.jit(strategy.download)(client, global_payload, state.server)
    after = jax.jit(strategy.after_download)(adopted, global_payload, state.server)
    assert gap(after) < 0.2 * gap(adopted)
    # round 1 of 4 with the late fraction 1: the extra -Q1 step moved the actor off the average
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), after.agent.actor.params, g["actor"]["params"])
    assert max(jax.tree.leaves(moved)) > 0
    lazy = make_sccd(config, env, td_weight=0.0, critic_steps=1, late_actor_fraction=0.0)
    kept = jax.jit(lazy.after_download)(adopted, global_payload, state.server)
    jax.tree.map(np.testing.assert_array_equal, kept.agent.actor.params, g["actor"]["params"])
