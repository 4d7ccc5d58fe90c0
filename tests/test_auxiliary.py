import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from fdrl_jax.auxiliary import _aux_step, adam_scale, aux_actor_step, aux_loss, update_aux
from fdrl_jax.config import AuxConfig, TD3Config
from fdrl_jax.replay import Batch
from fdrl_jax.td3 import actor_loss, init_agent, make_td3, td_target, update_actor
from tests.helpers import compiled_local_phase, copied_bytes, hlo_computations, small_config


def _batch(key, n):
    k = jax.random.split(key, 4)
    return Batch(jax.random.normal(k[0], (n, 3)), jax.random.uniform(k[1], (n, 1), minval=-2, maxval=2),
                 jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, 3)), jnp.zeros(n))


def _setup(l1="td", step_size=0.05, step="raw"):
    config = small_config(td3=TD3Config(hidden=6, batch_size=5, warmup_steps=5),
                          aux=AuxConfig(l1=l1, step_size=step_size, step=step))
    td3 = make_td3(config, 3, 1, 2.0)
    agent = init_agent(td3, jax.random.key(0), jax.random.key(1))
    # nonzero aux biases so that no ReLU sits exactly at a kink
    agent = agent.replace(aux=agent.aux.with_params(jax.tree.map(lambda x: x + 0.05, agent.aux.params)))
    return td3, agent, _batch(jax.random.key(2), 5), _batch(jax.random.key(3), 5)


@pytest.mark.parametrize("l1,step", [("td", "raw"), ("literal", "raw"), ("td", "normalized")])
def test_meta_gradient_matches_central_finite_differences_float64(l1, step):
    with jax.enable_x64(True):
        td3, agent, batch, aux_batch = _setup(l1, step=step)
        agent = jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, agent)
        batch = jax.tree.map(lambda x: x.astype(jnp.float64), batch)
        aux_batch = jax.tree.map(lambda x: x.astype(jnp.float64), aux_batch)
        flat, unravel = ravel_pytree(agent.aux.params)

        @jax.jit  # one program for the gradient and all the differences
        def grad_and_fd(agent, v):
            j1 = actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, aux_batch.obs)
            y = td_target(td3, agent, aux_batch, jax.random.key(4))
            f = lambda v: aux_loss(td3, unravel(v), agent, batch, aux_batch, j1, y)[0]
            eps = 1e-6
            basis = jnp.eye(v.size, dtype=jnp.float64)
            return jax.grad(f)(v), jax.vmap(lambda e: (f(v + eps * e) - f(v - eps * e)) / (2 * eps))(basis)

        grad, fd = grad_and_fd(agent, flat)
        # only active (masked-in) aux weights and all biases can have a gradient
        assert float(jnp.linalg.norm(grad)) > 0
        rel = float(jnp.linalg.norm(grad - fd) / jnp.linalg.norm(fd))
        assert rel < 1e-5, rel
        # the meta-gradient is second order: L2's gradient is nonzero although theta-hat enters L2 only
        # through the auxiliary actor step
        if l1 == "literal":
            assert float(jnp.linalg.norm(grad)) > 1e-8


def test_aux_update_actor_keeps_theta_bar_and_aux_model_moves():
    td3, agent, batch, aux_batch = _setup()
    expected_actor = jax.jit(lambda a: aux_actor_step(td3, a.aux.variables, a.actor.variables, batch))(agent)
    new, info = jax.jit(lambda a: update_aux(td3, a, batch, aux_batch, jax.random.key(7)))(agent)
    for a, b in zip(jax.tree.leaves(new.actor.params), jax.tree.leaves(expected_actor)):
        np.testing.assert_array_equal(a, b)
    moved = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(new.aux.params), jax.tree.leaves(agent.aux.params))]
    assert max(moved) > 0
    assert -1.0 <= float(info["aux_l2"]) <= 1.0
    assert float(info["aux_l2"]) == pytest.approx(float(jnp.tanh(info["aux_j2"] - info["aux_j1"])), rel=1e-5)
    # masks untouched, actor still masked
    for m_new, m_old in zip(jax.tree.leaves(new.aux.masks), jax.tree.leaves(agent.aux.masks)):
        np.testing.assert_array_equal(m_new, m_old)
    # the target networks come back unchanged, bit for bit (they only gain a dependency on AM's TD target)
    for t_new, t_old in zip(jax.tree.leaves((new.actor_target, new.critic_target)),
                            jax.tree.leaves((agent.actor_target, agent.critic_target))):
        np.testing.assert_array_equal(t_new, t_old)


def aux_value(td3, agent, actor_params, batch):
    """mean theta-hat(phi(s), s, a): what the auxiliary step ascends (Eq. 5)."""
    _, phi = td3.actor.apply({"params": actor_params, "masks": agent.actor.masks}, batch.obs)
    return jnp.mean(td3.aux.apply(agent.aux.variables, phi, batch.obs, batch.action))


def test_aux_actor_step_is_gradient_ascent_on_the_aux_output():
    td3, agent, batch, _ = _setup(step_size=1e-3)
    stepped = aux_actor_step(td3, agent.aux.variables, agent.actor.variables, batch)
    assert float(aux_value(td3, agent, stepped, batch)) > float(aux_value(td3, agent, agent.actor.params, batch))
    # the head is not part of phi: it gets no auxiliary gradient
    head = ("SparseMLP_0", "SparseDense_2")
    np.testing.assert_array_equal(stepped[head[0]][head[1]]["kernel"], agent.actor.params[head[0]][head[1]]["kernel"])


def test_literal_l1_is_zero():
    td3, agent, batch, aux_batch = _setup("literal")
    j1 = actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, aux_batch.obs)
    y = td_target(td3, agent, aux_batch, jax.random.key(4))
    _, (_, info) = aux_loss(td3, agent.aux.params, agent, batch, aux_batch, j1, y)
    assert float(info["aux_l1"]) == 0.0


def test_compiled_local_phase_updates_the_target_networks_in_place():
    """AM's TD target reads the target networks that the actor phase then soft-updates. Without a data
    dependency between the two, XLA keeps the old targets in copies (twice their size per step)."""
    config = small_config(method="AM+QAvg", clients=4, td3=TD3Config(hidden=64, batch_size=8, warmup_steps=10))
    text, state = compiled_local_phase(config)
    targets = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves((state.agent.actor_target,
                                                                     state.agent.critic_target)))
    # without the dependency: 2.07x the targets' bytes; with it, 0.07x (small copies of biases and keys)
    comps, fused = hlo_computations(text)
    assert sum(copied_bytes(c, "f32") for n, c in comps.items() if n not in fused) < 0.25 * targets


def test_the_adam_step_scales_the_gradient_as_the_actors_adam_does():
    # after one regular actor step, --aux.step adam divides the auxiliary gradient by sqrt(nu-hat) + eps
    config = small_config(td3=TD3Config(hidden=6, batch_size=5, warmup_steps=5), aux=AuxConfig(step="adam"))
    td3 = make_td3(config, 3, 1, 2.0)
    assert config.aux.step_size == config.td3.actor_lr  # alpha is the learning rate
    agent = init_agent(td3, jax.random.key(0), jax.random.key(1))
    batch = _batch(jax.random.key(2), 5)
    agent, _ = update_actor(td3, agent, batch)
    scale = adam_scale(td3, agent.actor.opt_state)
    grads = jax.grad(lambda p: aux_value(td3, agent, p, batch))(agent.actor.params)
    nu = agent.actor.opt_state[0].nu  # one step: nu = (1 - b2) g^2, and nu-hat = g^2
    for s, n in zip(jax.tree.leaves(scale), jax.tree.leaves(nu)):
        np.testing.assert_allclose(s, 1.0 / (np.sqrt(np.asarray(n) / (1 - 0.999)) + 1e-8), rtol=1e-5)
    stepped = aux_actor_step(td3, agent.aux.variables, agent.actor.variables, batch, scale)
    for new, old, g, s in zip(*map(jax.tree.leaves, (stepped, agent.actor.params, grads, scale))):
        np.testing.assert_allclose(new, old + td3.aux_step_size * g * s, rtol=1e-5, atol=1e-7)
    assert adam_scale(make_td3(small_config(), 3, 1, 2.0), agent.actor.opt_state) is None  # raw: no scale


def _scale_aux_output(agent, c):
    """The agent with theta-hat's output multiplied by c (its last layer's kernel and bias)."""
    last = sorted(agent.aux.params["SparseMLP_0"])[-1]
    params = jax.tree.map(lambda x: x, agent.aux.params)
    params["SparseMLP_0"][last] = jax.tree.map(lambda x: c * x, params["SparseMLP_0"][last])
    return agent.replace(aux=agent.aux.with_params(params))


def test_the_normalized_step_divides_the_gradient_by_the_aux_models_scale_and_ignores_it():
    td3, agent, batch, _ = _setup(step_size=1e-3, step="normalized")
    stepped = aux_actor_step(td3, agent.aux.variables, agent.actor.variables, batch)
    grads = jax.grad(lambda p: aux_value(td3, agent, p, batch))(agent.actor.params)
    _, phi = td3.actor.apply(agent.actor.variables, batch.obs)
    scale = float(jnp.mean(jnp.abs(td3.aux.apply(agent.aux.variables, phi, batch.obs, batch.action))))
    assert 0 < scale != pytest.approx(1.0)
    for new, old, g in zip(*map(jax.tree.leaves, (stepped, agent.actor.params, grads))):
        np.testing.assert_allclose(new, old + 1e-3 * np.asarray(g) / scale, rtol=1e-5, atol=1e-8)
    # theta-hat's output 40x larger (a return of 40x the scale): the same step; the raw step 40x larger
    big = _scale_aux_output(agent, 40.0)
    for new, same in zip(jax.tree.leaves(stepped), jax.tree.leaves(
            aux_actor_step(td3, big.aux.variables, big.actor.variables, batch))):
        np.testing.assert_allclose(same, new, rtol=1e-5, atol=1e-8)
    raw, _, _, _ = _setup(step_size=1e-3, step="raw")
    small_norm, big_norm = (_aux_step(raw, a.aux.variables, a.actor.variables, batch)[1] for a in (agent, big))
    assert float(big_norm) == pytest.approx(40.0 * float(small_norm), rel=1e-5)
    normalized_norm = _aux_step(td3, agent.aux.variables, agent.actor.variables, batch)[1]
    assert float(normalized_norm) == pytest.approx(float(small_norm) / scale, rel=1e-5)
