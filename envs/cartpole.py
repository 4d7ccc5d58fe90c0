"""Continuous CartPole: gymnasium's CartPole-v1 dynamics (Euler, same thresholds, +1 per step) with a
force `force_mag * a`, a in [-1, 1]. At a = ±1 and nominal parameters a step equals CartPole-v1's."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs.base import Task

NOMINAL = {
    "gravity": 9.8,
    "masscart": 1.0,
    "masspole": 0.1,
    "length": 0.5,  # half the pole's length, as in gymnasium
    "force_mag": 10.0,
    "tau": 0.02,
}
THETA_THRESHOLD = 12 * 2 * math.pi / 360
X_THRESHOLD = 2.4


def reset(key, params):
    del params
    return jax.random.uniform(key, (4,), minval=-0.05, maxval=0.05)


def observe(state, params):
    del params
    return state


def step(state, action, params):
    x, x_dot, theta, theta_dot = state[0], state[1], state[2], state[3]
    total_mass = params["masspole"] + params["masscart"]
    polemass_length = params["masspole"] * params["length"]
    force = params["force_mag"] * jnp.clip(action[0], -1.0, 1.0)
    costheta, sintheta = jnp.cos(theta), jnp.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (params["gravity"] * sintheta - costheta * temp) / (
        params["length"] * (4.0 / 3.0 - params["masspole"] * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    tau = params["tau"]
    x = x + tau * x_dot
    x_dot = x_dot + tau * xacc
    theta = theta + tau * theta_dot
    theta_dot = theta_dot + tau * thetaacc
    new_state = jnp.stack([x, x_dot, theta, theta_dot])
    terminated = (jnp.abs(x) > X_THRESHOLD) | (jnp.abs(theta) > THETA_THRESHOLD)
    return new_state, jnp.ones((), state.dtype), terminated


CARTPOLE = Task(
    name="cartpole",
    obs_dim=4,
    act_dim=1,
    max_action=1.0,
    max_episode_steps=500,
    nominal=NOMINAL,
    varied=("gravity", "masscart", "masspole", "length"),
    reset=reset,
    observe=observe,
    step=step,
    default_local_steps=20,
    default_rounds=500,
    td3_defaults={"gamma": 0.98, "actor_lr": 1e-3, "critic_lr": 1e-3},
)
