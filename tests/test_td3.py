import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdrl_jax.client import make_client_update
from fdrl_jax.config import TD3Config
from fdrl_jax.replay import Batch
from fdrl_jax.strategies import make_strategy
from fdrl_jax.td3 import (actor_loss, critic_loss, init_agent, make_td3, soft_update, target_action, td_target,
                          update_actor, update_critic)
from tests.helpers import index, make_env, np_mlp, small_config


def _setup(gamma=0.9):
    config = small_config(td3=TD3Config(hidden=8, batch_size=4, warmup_steps=4, gamma=gamma))
    td3 = make_td3(config, 3, 1, 2.0)
    agent = jax.jit(lambda k0, k1: init_agent(td3, k0, k1))(jax.random.key(0), jax.random.key(1))
    # distinct targets so that the target path is really exercised
    agent = agent.replace(
        actor_target=jax.tree.map(lambda x: 0.9 * x, agent.actor_target),
        critic_target=jax.tree.map(lambda x: 1.1 * x, agent.critic_target),
    )
    k = jax.random.split(jax.random.key(5), 4)
    batch = Batch(
        obs=jax.random.normal(k[0], (4, 3)),
        action=jax.random.uniform(k[1], (4, 1), minval=-2, maxval=2),
        reward=jnp.array([1.0, -0.5, 2.0, 0.25]),
        next_obs=jax.random.normal(k[2], (4, 3)),
        terminated=jnp.array([0.0, 1.0, 0.0, 0.0]),
    )
    return td3, agent, batch


def _np_actor(params, masks, obs):
    out, phi = np_mlp(params, masks, obs)
    return 2.0 * np.tanh(out), phi


def _np_q(critic_params, critic_masks, i, obs, act):
    out, _ = np_mlp(index(critic_params, i), index(critic_masks, i), np.concatenate([obs, act], -1))
    return out[:, 0]


def test_td_target_by_hand_with_termination():
    td3, agent, batch = _setup()
    key = jax.random.key(9)
    y = np.asarray(jax.jit(lambda a, b, k: td_target(td3, a, b, k))(agent, batch, key))
    # the same noise the function draws
    a_t, _ = _np_actor(agent.actor_target, agent.actor.masks, np.asarray(batch.next_obs))
    noise = np.asarray(jax.random.normal(key, (4, 1))) * 0.2 * 2.0
    a_next = np.clip(a_t + np.clip(noise, -1.0, 1.0), -2.0, 2.0)
    q = np.minimum(*(_np_q(agent.critic_target, agent.critic.masks, i, np.asarray(batch.next_obs), a_next) for i in (0, 1)))
    expected = np.asarray(batch.reward) + 0.9 * (1 - np.asarray(batch.terminated)) * q
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-6)
    assert y[1] == pytest.approx(-0.5)  # terminated: no bootstrap


def test_critic_and_actor_loss_by_hand():
    td3, agent, batch = _setup()
    y = jnp.array([0.5, -1.0, 2.0, 0.0])
    loss, q = critic_loss(td3, agent.critic.params, agent.critic.masks, batch, y)
    obs, act = np.asarray(batch.obs), np.asarray(batch.action)
    q_np = [_np_q(agent.critic.params, agent.critic.masks, i, obs, act) for i in (0, 1)]
    expected = sum(np.mean((qi - np.asarray(y)) ** 2) for qi in q_np)
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    a_pi, _ = _np_actor(agent.actor.params, agent.actor.masks, obs)
    expected_actor = -np.mean(_np_q(agent.critic.params, agent.critic.masks, 0, obs, a_pi))  # Q1 only
    got = actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, batch.obs)
    assert float(got) == pytest.approx(expected_actor, rel=1e-5)


def test_target_smoothing_noise_is_clipped():
    td3, agent, batch = _setup()
    td3 = td3._replace(policy_noise=100.0, noise_clip=0.1)
    a = np.asarray(jax.jit(lambda a, o, k: target_action(td3, a, o, k))(agent, batch.next_obs, jax.random.key(0)))
    a_t, _ = _np_actor(agent.actor_target, agent.actor.masks, np.asarray(batch.next_obs))
    dev = np.abs(a - np.clip(a_t, -2, 2))
    assert dev.max() <= 0.1 * 2.0 + 1e-6 and dev.max() > 0.1


def test_update_steps_lower_their_losses_and_soft_update():
    td3, agent, batch = _setup()
    key = jax.random.key(1)
    y = td_target(td3, agent, batch, key)
    before = critic_loss(td3, agent.critic.params, agent.critic.masks, batch, y)[0]
    # jitted loops: the same steps, compiled once instead of dispatched op by op
    critic_steps = jax.jit(lambda a: jax.lax.fori_loop(0, 20, lambda _, a: update_critic(td3, a, batch, key)[0], a))
    agent = critic_steps(agent)
    after = critic_loss(td3, agent.critic.params, agent.critic.masks, batch, y)[0]
    assert after < before
    a0 = actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, batch.obs)
    agent = jax.jit(lambda a: jax.lax.fori_loop(0, 10, lambda _, a: update_actor(td3, a, batch)[0], a))(agent)
    a1 = actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, batch.obs)
    assert a1 < a0
    online = {"k": jnp.array([[1.0, 2.0]])}
    target = {"k": jnp.array([[3.0, 5.0]])}
    masks = {"k": jnp.array([[True, False]])}
    np.testing.assert_allclose(soft_update(online, target, masks, 0.25)["k"], [[0.25 * 1 + 0.75 * 3, 0.0]])


@pytest.mark.parametrize("order", ["insert-first", "sample-first"])
def test_the_first_update_samples_the_transitions_its_order_allows(order):
    """Warm-up of one step stores transition 0; the update of step 1 then learns from transitions 0 and 1
    (insert-first, SB3's order) or from transition 0 alone (sample-first: every sampled row is it, so the
    critic's step is `update_critic` on 8 copies of it, with the step's own key)."""
    config = small_config(td3=TD3Config(hidden=8, batch_size=8, warmup_steps=1, update_order=order))
    env = make_env(config)
    fns = make_client_update(config, env, make_strategy(config, env))
    keys = jax.random.split(jax.random.key(3), 3)
    client = jax.jit(fns.init)(*keys)
    after_warmup, _ = jax.jit(fns.step)(client, jnp.asarray(0))
    stepped, _ = jax.jit(fns.step)(after_warmup, jnp.asarray(1))
    assert int(after_warmup.buffer.size) == 1 and int(stepped.buffer.size) == 2
    k_learn = jax.random.split(after_warmup.key, 5)[4]
    k_critic = jax.random.split(k_learn, 5)[2]
    first = jax.tree.map(lambda d: jnp.repeat(d[:1], 8, axis=0), after_warmup.buffer.data)
    alone, _ = jax.jit(lambda a, b, k: update_critic(fns.td3, a, b, k))(after_warmup.agent, first, k_critic)
    # to float32 rounding: inside the step's program the tests' CPU code generator may order the batch's
    # reductions otherwise (conftest.py); learning from other transitions moves the weights by ~lr instead
    same = jax.tree.map(lambda x, y: np.allclose(x, y, rtol=1e-6, atol=1e-9), stepped.agent.critic.params,
                        alone.critic.params)
    assert all(jax.tree.leaves(same)) == (order == "sample-first")
    assert jnp.array_equal(stepped.buffer.data.obs[1], after_warmup.env.obs)  # step 1's transition stored
