"""The deterministic evaluation against a step-by-step reference rollout."""
import jax
import numpy as np
import pytest

import envs
from envs import DynamicEnv
from fdrl_jax.config import Config
from fdrl_jax.evaluation import evaluate
from fdrl_jax.td3 import init_agent, make_td3


def _reference_return(td3, env, variables, centre, key):
    """One episode stepped from Python until termination or the time limit, summing the rewards."""
    k_reset, k_steps = jax.random.split(key)
    state = env.reset(k_reset, centre)
    total = 0.0
    for k_step in jax.random.split(k_steps, env.max_episode_steps):
        action, _ = td3.actor.apply(variables, state.obs)
        state, res = env.step(k_step, state, action, centre, auto_reset=False)
        total += float(res.reward)
        if bool(res.terminated | res.truncated):
            break
    return total


@pytest.mark.parametrize("episodes", [1, 3])
def test_evaluation_is_the_mean_of_reference_episodes_cut_at_termination(episodes):
    env = DynamicEnv(envs.TASKS["cartpole"], obs_noise=0.1)
    td3 = make_td3(Config(task="cartpole"), env.obs_dim, env.act_dim, env.max_action)
    variables = init_agent(td3, jax.random.key(0), jax.random.key(1)).actor.variables
    centre = env.sample_centre(jax.random.key(2))
    key = jax.random.key(3)
    got = jax.jit(lambda k: evaluate(td3, env, variables, centre, k, episodes))(key)
    refs = [_reference_return(td3, env, variables, centre, k) for k in jax.random.split(key, episodes)]
    assert all(r < env.max_episode_steps for r in refs)  # an untrained actor falls: the cut is exercised
    np.testing.assert_allclose(float(got), np.mean(refs), rtol=1e-6)
