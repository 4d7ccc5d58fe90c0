import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import DynamicEnv, make_task
from envs.cartpole import CARTPOLE
from envs.pendulum import PENDULUM

nominal = lambda task: {k: jnp.asarray(v, jnp.float64) for k, v in task.nominal.items()}


def test_pendulum_matches_gymnasium_over_300_random_steps():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        params = nominal(PENDULUM)
        step = jax.jit(PENDULUM.step)
        gym_env = gym.make("Pendulum-v1").unwrapped
        gym_env.reset(seed=0)
        for episode in range(3):
            state = PENDULUM.reset(jax.random.key(episode), params)
            gym_env.state = np.asarray(state, np.float64).copy()
            for _ in range(100):
                a = rng.uniform(-2.5, 2.5, size=(1,))  # beyond the torque limit too: clipping must match
                # float64 actions: with float32 ones NumPy 2 computes gymnasium's torque terms in float32
                g_obs, g_rew, g_term, g_trunc, _ = gym_env.step(a)
                state, rew, term = step(state, jnp.asarray(a), params)
                obs = PENDULUM.observe(state, params)
                np.testing.assert_allclose(obs, g_obs, atol=1e-5)
                assert float(rew) == pytest.approx(float(g_rew), abs=1e-5)
                assert not bool(term) and not g_term


def test_cartpole_matches_gymnasium_over_300_random_steps():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        params = nominal(CARTPOLE)
        step = jax.jit(CARTPOLE.step)
        gym_env = gym.make("CartPole-v1").unwrapped
        gym_env.reset(seed=0)
        steps, episodes = 0, 0
        while steps < 300:
            state = CARTPOLE.reset(jax.random.key(episodes), params)
            gym_env.reset()
            gym_env.state = np.asarray(state, np.float64).copy()
            episodes += 1
            while True:
                discrete = int(rng.integers(2))
                g_obs, g_rew, g_term, _, _ = gym_env.step(discrete)
                state, rew, term = step(state, jnp.asarray([2.0 * discrete - 1.0]), params)
                steps += 1
                np.testing.assert_allclose(np.asarray(state), g_obs, atol=1e-5)
                assert float(rew) == g_rew == 1.0
                assert bool(term) == g_term
                if g_term:
                    break
        assert episodes > 3  # random actions terminate: termination was compared many times


def test_client_parameters_heterogeneous_within_spread_and_fluctuating():
    env = DynamicEnv(PENDULUM, spread=0.5, fluctuation=0.1)
    centres = jax.vmap(env.sample_centre)(jax.random.split(jax.random.key(0), 64))
    for name in PENDULUM.varied:
        c = np.asarray(centres[name])
        assert c.min() >= 0.5 and c.max() <= 1.5 and c.std() > 0.2  # heterogeneous across clients
    one = jax.tree.map(lambda x: x[0], centres)
    draws = jax.vmap(lambda k: env.episode_params(k, one))(jax.random.split(jax.random.key(1), 200))
    for name in PENDULUM.varied:
        v = np.asarray(draws[name]) / PENDULUM.nominal[name]
        assert v.min() >= 0.5 - 1e-6 and v.max() <= 1.5 + 1e-6
        assert np.all(np.abs(v - float(one[name])) <= 0.1 + 1e-6)  # dynamic around the client's centre
        assert v.std() > 0.02
    np.testing.assert_allclose(draws["dt"], PENDULUM.nominal["dt"], rtol=1e-7)  # not varied


def test_zero_spread_is_the_nominal_task():
    env = DynamicEnv(PENDULUM, spread=0.0, fluctuation=0.0)
    p = env.episode_params(jax.random.key(0), env.sample_centre(jax.random.key(1)))
    for k, v in PENDULUM.nominal.items():
        assert float(p[k]) == pytest.approx(v)


def test_time_limit_truncates_and_resets_with_new_physics():
    env = DynamicEnv(PENDULUM)
    centre = env.sample_centre(jax.random.key(0))
    state = env.reset(jax.random.key(1), centre)
    step = jax.jit(env.step)
    for t in range(PENDULUM.max_episode_steps):
        prev = state
        state, res = step(jax.random.key(100 + t), state, jnp.zeros(1), centre)
        assert not bool(res.terminated)
        if t < PENDULUM.max_episode_steps - 1:
            assert not bool(res.truncated) and int(state.t) == t + 1
    assert bool(res.truncated) and int(state.t) == 0
    # next_obs is the true successor of the last state, not the reset observation
    physics, _, _ = PENDULUM.step(prev.physics, jnp.zeros(1), prev.params)
    np.testing.assert_allclose(res.next_obs, PENDULUM.observe(physics, prev.params), rtol=1e-6)
    assert float(state.params["m"]) != float(prev.params["m"])


def test_cartpole_termination_is_not_truncation():
    env = DynamicEnv(CARTPOLE, spread=0.0, fluctuation=0.0)
    centre = env.sample_centre(jax.random.key(0))
    state = env.reset(jax.random.key(1), centre)
    for t in range(100):
        state, res = env.step(jax.random.key(t), state, jnp.ones(1), centre)  # always push right: falls
        if bool(res.terminated):
            break
    assert bool(res.terminated) and not bool(res.truncated) and int(state.t) == 0


def test_unknown_task_message():
    with pytest.raises(ValueError, match="task: unknown task 'nope'; allowed: ant, bipedalwalkerhardcore, cartpole, halfcheetah"):
        make_task("nope")
