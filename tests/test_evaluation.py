"""The deterministic evaluation against a step-by-step reference rollout."""
import jax
import numpy as np
import pytest

import envs
from envs import DynamicEnv
from fdrl_jax.config import Config
from fdrl_jax.evaluation import evaluate, stops_early
from fdrl_jax.td3 import init_agent, make_td3


def _stepper(td3, env, variables):
    """One step of the actor in `env`, compiled alone: the reference's loop is Python's."""
    return jax.jit(lambda k, state, centre: env.step(k, state, td3.actor.apply(variables, state.obs)[0], centre,
                                                     auto_reset=False))


def _reference_return(td3, env, variables, centre, key, step=None):
    """One episode stepped from Python until termination or the time limit: (the sum of its rewards, its
    steps)."""
    step = step or _stepper(td3, env, variables)
    k_reset, k_steps = jax.random.split(key)
    state = env.reset(k_reset, centre)
    total = 0.0
    for t, k_step in enumerate(jax.random.split(k_steps, env.max_episode_steps), start=1):
        state, res = step(k_step, state, centre)
        total += float(res.reward)
        if bool(res.terminated | res.truncated):
            break
    return total, t


@pytest.mark.parametrize("episodes", [1, 3])
def test_evaluation_is_the_mean_of_reference_episodes_cut_at_termination(episodes):
    env = DynamicEnv(envs.TASKS["cartpole"], obs_noise=0.1)
    td3 = make_td3(Config(task="cartpole"), env.obs_dim, env.act_dim, env.max_action)
    variables = init_agent(td3, jax.random.key(0), jax.random.key(1)).actor.variables
    centre = env.sample_centre(jax.random.key(2))
    key = jax.random.key(3)
    got = jax.jit(lambda k: evaluate(td3, env, variables, centre, k, episodes))(key)
    refs, lengths = zip(*(_reference_return(td3, env, variables, centre, k) for k in jax.random.split(key, episodes)))
    assert max(lengths) < env.max_episode_steps  # an untrained actor falls: the cut is exercised
    np.testing.assert_allclose(float(got), np.mean(refs), rtol=1e-6)


def _lunar_landers(n: int):
    """(task, env, td3, untrained actor's variables, `n` clients' centres, `n` keys) of LunarLander."""
    task = envs.TASKS["lunarlander"]
    env = DynamicEnv(task)
    td3 = make_td3(Config(task="lunarlander"), env.obs_dim, env.act_dim, env.max_action)
    variables = init_agent(td3, jax.random.key(0), jax.random.key(1)).actor.variables
    centres = jax.vmap(env.sample_centre)(jax.random.split(jax.random.key(2), n))
    return task, env, td3, variables, centres, jax.random.split(jax.random.key(3), n)


@pytest.mark.parametrize("stop_axis", [None, "clients"])
def test_a_host_tasks_evaluation_steps_each_environment_only_until_its_episode_ends(monkeypatch, stop_axis):
    # three clients' LunarLanders under vmap: the host steps only the landers still flying, and with the
    # clients' axis named the loop ends with the last one's episode instead of at the time limit
    task, env, td3, variables, centres, keys = _lunar_landers(3)
    stepped, calls, step, active_only = [], [], task.pool.step, envs.host._active_only
    monkeypatch.setattr(task.pool, "step", lambda handles, *args: stepped.append(len(handles)) or step(handles, *args))
    monkeypatch.setattr(envs.host, "_active_only",
                        lambda *a: (lambda f: lambda *args: calls.append(1) or f(*args))(active_only(*a)))
    got = jax.jit(jax.vmap(lambda c, k: evaluate(td3, env, variables, c, k, 1, stop_axis=stop_axis),
                           axis_name="clients"))(centres, keys)
    in_eval, stepped[:] = list(stepped), []
    act_step = _stepper(td3, env, variables)
    refs, lengths = zip(*(_reference_return(td3, env, variables, jax.tree.map(lambda x: x[i], centres),
                                            jax.random.split(keys[i], 1)[0], act_step) for i in range(3)))
    assert len(set(lengths)) > 1 and max(lengths) < env.max_episode_steps
    np.testing.assert_allclose(np.asarray(got), refs, rtol=1e-5)  # float32 sums of a hundred steps, and float64
    assert sum(in_eval) == sum(lengths)  # not 3 x 1000 environment steps
    assert len(calls) == (env.max_episode_steps if stop_axis is None else max(lengths))


@pytest.mark.parametrize("episodes", [1, 3])
def test_ending_with_the_last_episode_gives_the_returns_of_stepping_to_the_time_limit(episodes):
    env = DynamicEnv(envs.TASKS["cartpole"], obs_noise=0.1)
    td3 = make_td3(Config(task="cartpole"), env.obs_dim, env.act_dim, env.max_action)
    variables = init_agent(td3, jax.random.key(0), jax.random.key(1)).actor.variables
    centres = jax.vmap(env.sample_centre)(jax.random.split(jax.random.key(2), 4))
    keys = jax.random.split(jax.random.key(3), 4)
    run = lambda stop_axis: jax.jit(jax.vmap(lambda c, k: evaluate(td3, env, variables, c, k, episodes,
                                                                   stop_axis=stop_axis), axis_name="clients"))
    np.testing.assert_array_equal(run("clients")(centres, keys), run(None)(centres, keys))


def test_the_evaluation_ends_early_only_where_episodes_end_and_a_step_is_costly():
    stops = {name: stops_early(DynamicEnv(envs.TASKS[name]))
             for name in ("pendulum", "cartpole", "halfcheetah", "hopper", "lunarlander")}
    assert stops == {"pendulum": False, "cartpole": False, "halfcheetah": False, "hopper": True, "lunarlander": True}


def test_a_host_tasks_episodes_on_its_one_evaluation_environment_are_played_in_turn():
    # two clients, three episodes each on the client's own evaluation environment (as the round passes it):
    # side by side the three would all step that one environment
    task, env, td3, variables, centres, keys = _lunar_landers(2)
    like = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(4), 2), centres)
    made = len(task.pool)
    got = jax.jit(jax.vmap(lambda c, k, l: evaluate(td3, env, variables, c, k, 3, l, stop_axis="clients"),
                           axis_name="clients"))(centres, keys, like)
    assert len(task.pool) == made  # no environment made for the episodes
    act_step = _stepper(td3, env, variables)
    for i in range(2):
        centre = jax.tree.map(lambda x: x[i], centres)
        refs = [_reference_return(td3, env, variables, centre, k, act_step)[0] for k in jax.random.split(keys[i], 3)]
        np.testing.assert_allclose(float(got[i]), np.mean(refs), rtol=1e-5)
    env.release(env.host_handles(like))
