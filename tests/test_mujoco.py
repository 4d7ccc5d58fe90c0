"""The Brax/MJX MuJoCo tasks. Compiling MJX dominates on CPU, so these touch each task with a handful of
steps; the per-client physics test compiles one step of one task."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import DynamicEnv
from envs.mujoco import SPECS, brax_env
from experiments.cli import main
from fdrl_jax.config import TD3Config
from fdrl_jax.round import _make_federation
from fdrl_jax.strategies import make_strategy
from tests.helpers import ROLLOUT_STEPS, rollout_actions, short_episodes, small_config, task_rollout

ROOT = Path(__file__).resolve().parent.parent


def test_declared_sizes_match_brax_and_each_task_steps_as_declared():
    """Every task's MJX reset traced for its sizes, and its noisy, per-client-physics step through
    DynamicEnv on MuJoCo C (the same Brax task code; shapes only, nothing compiled). MJX's step of every
    task runs in the slow tier (the engine comparison and the short runs)."""
    for name, (_, obs_dim, act_dim) in SPECS.items():
        env = brax_env(name)
        state = jax.eval_shape(env.reset, jax.random.key(0))
        assert (state.obs.shape, env.action_size) == ((obs_dim,), act_dim), name
        assert envs.TASKS[name].max_episode_steps == 1000, name  # the horizon of the paper and of Brax
        dyn = DynamicEnv(envs.make_task(name, backend="mujoco"), obs_noise=1.0, varied=("mass",))
        centre = dyn.sample_centre(jax.random.key(1))
        first = jax.eval_shape(dyn.reset, jax.random.key(2), centre)
        _, res = jax.eval_shape(dyn.step, jax.random.key(3), first, jnp.zeros(act_dim), centre)
        assert (res.next_obs.shape, res.reward.shape, res.terminated.dtype) == ((obs_dim,), (), jnp.bool_), name


def test_loading_a_task_leaves_the_output_and_working_directory_clean(tmp_path):
    # a fresh process: mujoco.mjx prints its warp notice only on first import; Brax's halfcheetah model
    # sets the deprecated settotalmass, which MuJoCo would write to MUJOCO_LOG.TXT here
    code = ("import logging, mujoco; logging.basicConfig(level=logging.INFO, format='LOG %(message)s');"
            "from envs.mujoco import brax_env; brax_env('halfcheetah');"
            "from envs.mujoco_host import host_model; host_model('halfcheetah');"
            "assert mujoco.get_mju_user_warning() is None")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    logged = [line for line in done.stderr.splitlines() if line.startswith("LOG ")]
    assert any("settotalmass" in line for line in logged), done.stderr
    assert "not actively being maintained" not in done.stderr
    # newer MuJoCo's compiler warns through Python's warnings (host_model's MjSpec.compile): logged as well
    assert [line for line in done.stderr.splitlines() if not line.startswith("LOG ")] == [], done.stderr
    assert list(tmp_path.iterdir()) == []


def test_per_client_physics_changes_dynamics_without_a_retrace():
    """Task-level MJX halfcheetah, the program of test_mujoco_host.py's backend comparison."""
    traced = []
    cheetah = envs.TASKS["halfcheetah"]
    task = dataclasses.replace(cheetah, step=lambda *args: traced.append(1) or cheetah.step(*args))
    keys = jnp.stack([jax.random.key(0)] * 3)  # the same initial state for every client
    actions = jnp.broadcast_to(rollout_actions(6)[:, :1], (ROLLOUT_STEPS, 3, 6))  # and the same actions
    physics = {"mass": np.array([1.0, 1.0, 1.4], np.float32), "friction": np.ones(3, np.float32)}
    _, (obs, _, _) = task_rollout(task, keys, physics, actions)
    np.testing.assert_array_equal(obs[:, 0], obs[:, 1])  # same physics, same transitions
    assert np.max(np.abs(obs[-1, 2] - obs[-1, 0])) > 1e-3  # the heavier cheetah moves differently
    physics = {"mass": np.array([0.7, 1.2, 1.0], np.float32), "friction": np.array([0.6, 1.0, 1.5], np.float32)}
    _, (obs2, _, _) = task_rollout(task, keys, physics, actions)  # new values, same program
    assert np.max(np.abs(obs2[-1, 0] - obs[-1, 0])) > 1e-3
    assert len(traced) == 1


# MJX compiles for 30-60 s per task on 2 cores: the runs of the five tasks on MJX are the slow tier's. The
# fast tier runs hopper on MuJoCo C through the same CLI (test_mujoco_host.py; the task code is Brax's on
# both engines), compiles MJX's halfcheetah step (the per-client physics test and the engine comparison)
# and traces every task's MJX reset (test_declared_sizes_...).
@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SPECS))
def test_short_run_of_each_mujoco_task(tmp_path, task, monkeypatch):
    short_episodes(monkeypatch, task)  # each task's own 1000 steps: test_declared_sizes_...
    argv = ["run", "--task", task, "--env.backend", "mjx", "--method", "QAvg", "--clients", "2", "--rounds", "1",
            "--local-steps", "6", "--td3.hidden", "16", "--td3.batch-size", "4", "--td3.warmup-steps", "3",
            "--env.obs-noise", "1", "--env.physics", "mass", "--no-progress", "--out", str(tmp_path), "--name", "r"]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    meta = json.loads((tmp_path / "r" / "config.json").read_text())
    assert np.isfinite(summary["final_return_mean"]) and meta["config"]["env"]["obs_noise"] == 1.0


# The conditional is DynamicEnv's, for any task with a costly reset: CartPole (whose random-action episodes
# end every 20 steps or so) marked as one checks it in seconds, hopper's MJX reset in the slow tier.
@pytest.mark.parametrize("name,varied", [pytest.param("cartpole", ("length",), id="cartpole"),
                                         pytest.param("hopper", ("mass",), marks=pytest.mark.slow, id="hopper")])
def test_clients_stepping_together_reset_only_on_steps_where_one_is_done(name, varied):
    """With `reset_axis`, the MJX reset runs under one conditional for the vmapped clients: only on steps
    where some client's episode ended, with the same values as the per-client reset on every step."""
    calls = []

    def counted_reset(key, params):
        jax.debug.callback(lambda: calls.append(1))  # once per executed (batched) reset
        return task.reset(key, params)

    task = envs.TASKS[name]
    env = DynamicEnv(dataclasses.replace(task, reset=counted_reset, costly_reset=True), spread=0.3, varied=varied)
    n, steps = 3, 40

    def rollout(axis):
        kc, kr, ks, ka = jax.random.split(jax.random.key(0), 4)
        centres = jax.vmap(env.sample_centre)(jax.random.split(kc, n))
        state = jax.vmap(env.reset)(jax.random.split(kr, n), centres)
        actions = jax.random.uniform(ka, (steps, n, env.act_dim), minval=-1, maxval=1)
        step = jax.vmap(lambda k, s, a, c: env.step(k, s, a, c, reset_axis=axis), axis_name=axis)

        def body(s, xs):
            s, res = step(jax.random.split(xs[0], n), s, xs[1], centres)
            return s, (s, res.terminated | res.truncated)

        return jax.lax.scan(body, state, (jax.random.split(ks, steps), actions))[1]

    shared, done = jax.block_until_ready(jax.jit(rollout, static_argnums=0)("clients"))
    shared_calls, calls[:] = len(calls), []
    every, done_every = jax.block_until_ready(jax.jit(rollout, static_argnums=0)(None))
    done = np.asarray(done)
    assert 0 < done.any(axis=1).sum() < steps and not done.all(axis=1).any()  # some steps mixed, most none
    assert shared_calls == 1 + done.any(axis=1).sum()  # the initial reset, then only where one is due
    assert len(calls) == 1 + steps
    chex.assert_trees_all_equal(shared, every)
    np.testing.assert_array_equal(done, done_every)


def test_runs_round_traces_each_mjx_function_once():
    """JAX keys its trace caches on the named axes in scope: the initial state and the round's evaluation
    are made under the local phase's clients axis name, so the MJX step and reset (inner jits) are traced
    once for all three (each such trace: 1-2 s on CPU)."""
    traced = {"reset": 0, "step": 0}
    hopper = envs.TASKS["hopper"]

    def counting(name, fn):
        def traced_fn(*args):
            traced[name] += 1  # Python runs only while tracing
            return fn(*args)
        return jax.jit(traced_fn)  # fresh jits: nothing cached from other tests

    task = dataclasses.replace(hopper, reset=counting("reset", hopper.reset), step=counting("step", hopper.step))
    config = small_config(task="hopper", clients=2, local_steps=3, td3=TD3Config(hidden=8, batch_size=4, warmup_steps=2))
    env = DynamicEnv(task)
    fed = _make_federation(config, env, make_strategy(config, env))
    state = jax.eval_shape(fed.runs_init, jax.random.split(jax.random.key(0), 2))  # 2 runs
    assert traced == {"reset": 1, "step": 0}
    jax.eval_shape(fed.runs_round, state, jnp.int32(0))
    assert traced == {"reset": 1, "step": 1}  # the local phase and evaluation reuse the initial reset's trace
