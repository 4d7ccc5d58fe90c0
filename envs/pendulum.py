"""Pendulum-v1 in JAX, with gymnasium's dynamics at nominal parameters (g=10, m=1, l=1)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import Task

NOMINAL = {"g": 10.0, "m": 1.0, "l": 1.0, "dt": 0.05, "max_speed": 8.0, "max_torque": 2.0}


def _angle_normalize(x):
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


def reset(key, params):
    del params
    high = jnp.array([jnp.pi, 1.0])
    return jax.random.uniform(key, (2,), minval=-high, maxval=high)


def observe(state, params):
    del params
    th, thdot = state[0], state[1]
    return jnp.stack([jnp.cos(th), jnp.sin(th), thdot])


def step(state, action, params):
    th, thdot = state[0], state[1]
    g, m, l, dt = params["g"], params["m"], params["l"], params["dt"]
    u = jnp.clip(action[0], -params["max_torque"], params["max_torque"])
    costs = _angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
    newthdot = thdot + (3 * g / (2 * l) * jnp.sin(th) + 3.0 / (m * l**2) * u) * dt
    newthdot = jnp.clip(newthdot, -params["max_speed"], params["max_speed"])
    newth = th + newthdot * dt
    return jnp.stack([newth, newthdot]), -costs, jnp.zeros((), bool)


PENDULUM = Task(
    name="pendulum",
    obs_dim=3,
    act_dim=1,
    max_action=2.0,
    max_episode_steps=200,
    nominal=NOMINAL,
    varied=("g", "m", "l"),
    reset=reset,
    observe=observe,
    step=step,
    default_local_steps=100,
    default_rounds=60,
    terminates=False,
    # SCCD's Pendulum settings use gamma 0.98 and a larger learning rate than TD3's 3e-4; with TD3's
    # defaults our 5-client run needs roughly twice the steps to reach the same return.
    td3_defaults={"gamma": 0.98, "actor_lr": 1e-3, "critic_lr": 1e-3},
)
