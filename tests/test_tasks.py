"""Observation noise, host-stepped gymnasium tasks and short runs of the classic and Box2D tasks."""
import json
import sys

import gymnasium as gym
import jax
import numpy as np
import pytest

import envs
from envs import DynamicEnv, make_task
from envs.host import ReplayMismatch, _ObstacleMix, _seed, make_bipedal_hardcore, make_lunar_lander
from envs.pendulum import PENDULUM
from experiments.cells import Cell, Interrupted
from experiments.cli import main, run_config
from experiments.runner import run_group
from tests.helpers import short_episodes


def _rollout(env: DynamicEnv, key, clients: int, steps: int):
    """Clients (vmapped) step with fixed pseudo-random actions; returns (obs seen, rewards, final state)."""
    k_centre, k_reset, k_steps, k_act = jax.random.split(key, 4)
    centres = jax.vmap(env.sample_centre)(jax.random.split(k_centre, clients))
    state = jax.vmap(env.reset)(jax.random.split(k_reset, clients), centres)
    actions = jax.random.uniform(k_act, (steps, clients, env.act_dim), minval=-env.max_action, maxval=env.max_action)

    def body(state, xs):
        k, a = xs
        state, res = jax.vmap(env.step)(jax.random.split(k, clients), state, a, centres)
        return state, (state.obs, res.reward)

    state, (obs, rewards) = jax.lax.scan(body, state, (jax.random.split(k_steps, steps), actions))
    return obs, rewards, state


rollout = jax.jit(_rollout, static_argnums=(0, 2, 3))


def test_observation_noise_statistics_fresh_and_independent_per_client():
    psi = 3.0
    clean = DynamicEnv(PENDULUM)
    noisy = DynamicEnv(PENDULUM, obs_noise=psi)
    obs_c, rew_c, _ = rollout(clean, jax.random.key(0), 4, 2000)
    obs_n, rew_n, _ = rollout(noisy, jax.random.key(0), 4, 2000)
    np.testing.assert_array_equal(rew_c, rew_n)  # the noise only touches what the client sees
    noise = np.asarray(obs_n - obs_c, np.float64)  # (steps, clients, 3)
    assert abs(noise.mean()) < 0.05
    np.testing.assert_allclose(noise.std(axis=(0, 2)), psi, rtol=0.03)  # every client: std psi
    flat = noise.transpose(1, 0, 2).reshape(4, -1)
    corr = np.corrcoef(flat)
    assert np.max(np.abs(corr - np.eye(4))) < 0.06  # independent across clients
    lag1 = np.corrcoef(flat[0, :-3], flat[0, 3:])[0, 1]  # the same coordinate one step apart
    assert abs(lag1) < 0.06  # fresh every step


def test_zero_noise_is_the_clean_environment_and_streams_follow_the_seed():
    obs_c, rew_c, _ = rollout(DynamicEnv(PENDULUM), jax.random.key(1), 3, 300)
    obs_0, rew_0, _ = rollout(DynamicEnv(PENDULUM, obs_noise=0.0), jax.random.key(1), 3, 300)
    np.testing.assert_array_equal(obs_c, obs_0)
    np.testing.assert_array_equal(rew_c, rew_0)
    a, _, _ = rollout(DynamicEnv(PENDULUM, obs_noise=1.0), jax.random.key(1), 3, 50)
    b, _, _ = rollout(DynamicEnv(PENDULUM, obs_noise=1.0), jax.random.key(1), 3, 50)
    c, _, _ = rollout(DynamicEnv(PENDULUM, obs_noise=1.0), jax.random.key(2), 3, 50)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_append_mode_adds_noise_features_and_keeps_the_observation():
    env = DynamicEnv(PENDULUM, obs_noise=2.0, noise_mode="append", noise_features=5)
    assert env.obs_dim == 8
    obs_c, _, _ = rollout(DynamicEnv(PENDULUM), jax.random.key(3), 2, 1000)
    obs_a, _, _ = rollout(env, jax.random.key(3), 2, 1000)
    # a different program: XLA may vectorise cos/sin differently, so equal to float32 rounding
    np.testing.assert_allclose(obs_a[..., :3], obs_c, atol=1e-5)
    np.testing.assert_allclose(np.std(np.asarray(obs_a[..., 3:])), 2.0, rtol=0.05)


def _replay_on_host(make_env_fn, params, key, actions):
    """The same episode stepped directly in gymnasium: DynamicEnv.reset's seed, the episode's physics."""
    _, kr = jax.random.split(key)
    env = make_env_fn()
    if params:
        env.physics = {k: float(v) for k, v in params.items()}
        env.gravity = float(params["gravity"])
    obs, _ = env.reset(seed=int(_seed(kr)))
    out = [obs]
    for a in actions:
        obs, *_ = env.step(np.asarray(a, np.float64))
        out.append(obs)
    return np.stack(out)


@pytest.mark.parametrize("name", ["lunarlander", "gym:Pendulum-v1"])
def test_host_task_steps_inside_jit_with_each_clients_parameters(name):
    task = make_task(name)
    env = DynamicEnv(task, spread=0.5, fluctuation=0.1)
    clients, steps = 3, 25
    key = jax.random.key(7)
    k_centre, k_reset, k_steps, k_act = jax.random.split(key, 4)
    centres = jax.vmap(env.sample_centre)(jax.random.split(k_centre, clients))
    reset_keys = jax.random.split(k_reset, clients)
    actions = jax.random.uniform(k_act, (steps, clients, env.act_dim), minval=-env.max_action, maxval=env.max_action)

    @jax.jit
    def go(reset_keys, centres, actions):
        state = jax.vmap(env.reset)(reset_keys, centres)
        first = state

        def body(state, xs):
            k, a = xs
            state, res = jax.vmap(env.step)(jax.random.split(k, clients), state, a, centres)
            return state, res.next_obs

        state, next_obs = jax.lax.scan(body, state, (jax.random.split(k_steps, steps), actions))
        return first, state, next_obs

    first, state, next_obs = go(reset_keys, centres, actions)
    handles = np.asarray(state.physics.handle)
    assert len(set(handles.tolist())) == clients  # one host environment per client
    for c in range(clients):
        params = {k: v[c] for k, v in first.params.items()}
        if task.nominal:  # the host environment carries this client's episode physics
            host_env = task.pool.env(handles[c])
            for k, v in params.items():
                assert host_env.physics[k] == pytest.approx(float(v), rel=1e-6)
        make = make_lunar_lander if name == "lunarlander" else (lambda: gym.make("Pendulum-v1").unwrapped)
        expected = _replay_on_host(make, params if task.nominal else None, reset_keys[c], np.asarray(actions[:, c]))
        np.testing.assert_allclose(np.asarray(first.obs[c]), expected[0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(next_obs[:, c]), expected[1:], atol=1e-5)
    if task.nominal:
        power = np.asarray(first.params["main_engine_power"])
        assert np.ptp(power) > 0.5  # heterogeneous clients


def _advance(env: DynamicEnv, state, centres, key, actions):
    """Clients (vmapped) step on from `state`, auto-resetting; returns (state, every step's result)."""
    clients = actions.shape[1]

    def body(state, xs):
        k, a = xs
        return jax.vmap(env.step)(jax.random.split(k, clients), state, a, centres)

    return jax.lax.scan(body, state, (jax.random.split(key, len(actions)), actions))


advance = jax.jit(_advance, static_argnums=0)


@pytest.mark.parametrize("name", ["lunarlander", "bipedalwalkerhardcore"])
def test_a_host_environment_made_again_from_its_episode_goes_on_as_the_original(name, monkeypatch):
    """What a resumed run does with a checkpoint's host environments: each made again, reset with its
    episode's seed and physics and stepped through its recorded actions, then stepped on beside the
    original, the same bits. Episodes of 15 steps: the 40 steps hold two resets, and the third episode
    is replayed from its 10 steps (or from fewer, where a lander or walker fell)."""
    short_episodes(monkeypatch, name, 15)
    env, clients = DynamicEnv(envs.TASKS[name], spread=0.5, fluctuation=0.1, obs_noise=0.1), 3
    k_centre, k_reset, k_first, k_then, k_act = jax.random.split(jax.random.key(3), 5)
    centres = jax.vmap(env.sample_centre)(jax.random.split(k_centre, clients))
    actions = jax.random.uniform(k_act, (60, clients, env.act_dim), minval=-1.0, maxval=1.0)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, clients), centres)
    state, _ = advance(env, state, centres, k_first, actions[:40])
    assert int(np.asarray(state.t).max()) > 0
    again = env.reattach(jax.device_get(state))
    assert set(np.asarray(again.physics.handle)).isdisjoint(np.asarray(state.physics.handle))
    ours, theirs = advance(env, state, centres, k_then, actions[40:]), advance(env, again, centres, k_then, actions[40:])
    for a, b in zip(jax.tree.leaves(ours[1]) + [ours[0].obs], jax.tree.leaves(theirs[1]) + [theirs[0].obs]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # an episode that does not come back to its recorded observation is refused, named
    off = state.replace(physics=state.physics.replace(actions=state.physics.actions.at[1, 0].add(0.5)))
    with pytest.raises(ReplayMismatch, match=f"^{name}: 1 of 3 environments replayed from their seeds and actions"):
        env.reattach(jax.device_get(off))


def _walk(walker, seed: int, steps: int) -> np.ndarray:
    """The observations of one episode under seeded random actions, to its end or `steps`."""
    rng, (obs, _) = np.random.default_rng(seed), walker.reset(seed=seed)
    seen = [obs]
    for _ in range(steps):
        obs, _, terminated, _, _ = walker.step(rng.uniform(-1, 1, 4))
        seen.append(obs)
        if terminated:
            break
    return np.stack(seen)


def test_each_walker_episode_is_the_one_a_fresh_walker_would_walk():
    """After 700 steps and 11 resets, gymnasium's walker walks seed 5's episode otherwise than a fresh one
    (its Box2D world keeps what the earlier episodes left); ours walks it as a fresh walker does, so that a
    resumed run can make its episode again."""
    def used(walker):
        rng, _ = np.random.default_rng(0), walker.reset(seed=0)
        for k in range(700):
            _, _, terminated, _, _ = walker.step(rng.uniform(-1, 1, 4))
            if terminated or k % 100 == 0:
                walker.reset(seed=k)
        return walker

    gymnasiums = lambda: gym.make("BipedalWalker-v3", hardcore=True).unwrapped
    assert not np.array_equal(_walk(used(gymnasiums()), 5, 300), _walk(gymnasiums(), 5, 300))
    np.testing.assert_array_equal(_walk(used(make_bipedal_hardcore()), 5, 300), _walk(make_bipedal_hardcore(), 5, 300))


def test_obstacle_mix_weights_the_next_obstacle_and_nominal_is_gymnasiums():
    only_pits = _ObstacleMix(np.random.default_rng(0), np.array([0.0, 0.0, 1.0]))
    assert {only_pits.integers(1, 4) for _ in range(50)} == {3}
    nominal = _ObstacleMix(np.random.default_rng(1), np.ones(3))
    plain = np.random.default_rng(1)
    assert [nominal.integers(1, 4) for _ in range(20)] == [plain.integers(1, 4) for _ in range(20)]
    assert nominal.integers(5, 10) == plain.integers(5, 10)  # every other draw is the walker's own

    gym_walker = gym.make("BipedalWalker-v3", hardcore=True).unwrapped
    gym_walker.reset(seed=4)
    ours = make_bipedal_hardcore()
    ours.reset(seed=4)
    np.testing.assert_array_equal(ours.terrain_y, gym_walker.terrain_y)
    stumps = make_bipedal_hardcore()
    stumps.weights = np.array([1.0, 0.0, 0.0])
    stumps.reset(seed=4)
    assert not np.array_equal(stumps.terrain_y, gym_walker.terrain_y)


def _tiny_argv(tmp_path, task, *extra):
    return ["run", "--task", task, "--clients", "2", "--rounds", "2", "--local-steps", "12", "--chunk-rounds", "1",
            "--td3.hidden", "16", "--td3.batch-size", "8", "--td3.warmup-steps", "4", "--sparse.topology-interval", "4",
            "--no-progress", "--out", str(tmp_path), "--name", "r", *extra]


# pendulum: test_cli; bipedalwalkerhardcore: the resume test below
@pytest.mark.parametrize("task", ["cartpole", "lunarlander"])
def test_short_run_of_each_classic_and_box2d_task(tmp_path, task, monkeypatch):
    # the plain baseline: the modules are exercised elsewhere, here the task inside the round is what counts
    horizon = {"cartpole": 500, "lunarlander": 1000}[task]  # gymnasium's
    assert envs.TASKS[task].max_episode_steps == horizon
    short_episodes(monkeypatch, task)
    pool = getattr(envs.TASKS[task], "pool", None)
    opened = len(pool) if pool is not None else 0
    # LunarLander's environments in two worker processes (the same bits as in this one: test_host_pool.py)
    workers = ["--host-workers", "2"] if task == "lunarlander" else []
    assert main(_tiny_argv(tmp_path, task, "--method", "QAvg", "--env.obs-noise", "0.5", *workers)) == 0
    if pool is not None:  # one training and one evaluation environment per client, reused every round
        assert len(pool) - opened == 4 and pool.workers == (2 if workers else 0)
        assert envs.host_pool._setting == "auto"  # the command's own setting, not left to what follows
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["task"] == task and np.isfinite(summary["final_return_mean"])
    rows = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and all(np.isfinite(r["critic_loss"]) for r in rows)


@pytest.mark.parametrize("task", ["bipedalwalkerhardcore", pytest.param("lunarlander", marks=pytest.mark.slow)])
def test_a_box2d_run_cut_and_resumed_writes_the_uninterrupted_runs_metrics(tmp_path, task, monkeypatch):
    """The checkpoint holds each host environment's episode (seed, physics, actions): the resumed run
    makes its environments again, in this process where the uninterrupted run's lived in two workers."""
    assert envs.TASKS[task].max_episode_steps == {"lunarlander": 1000, "bipedalwalkerhardcore": 2000}[task]
    short_episodes(monkeypatch, task)
    argv = ["--task", task, "--method", "QAvg", "--clients", "2", "--rounds", "3", "--chunk-rounds", "1",
            "--local-steps", "30", "--td3.hidden", "16", "--td3.batch-size", "8", "--td3.warmup-steps", "4",
            "--env.obs-noise", "0.5"]
    pool = envs.TASKS[task].pool
    made, still_open = len(pool), pool.open_count()
    assert main(["run", *argv, "--no-progress", "--out", str(tmp_path), "--name", "full", "--host-workers", "2"]) == 0
    assert len(pool) - made == 4 and pool.workers == 2  # a training and an evaluation environment per client
    assert pool.open_count() == still_open  # the run's own closed as it ended, in the workers too
    assert np.isfinite(json.loads((tmp_path / "full" / "summary.json").read_text())["final_return_mean"])
    group = [Cell("cut", run_config(argv))]

    def interrupt(done):
        if done == 1:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted, match="checkpoint saved, continue with --resume"):
        run_group(group, tmp_path, progress=False, on_chunk=interrupt)
    assert pool.open_count() == still_open  # an interrupted run's too
    run_group(group, tmp_path, progress=False, resume=True)
    assert pool.open_count() == still_open and len(pool) - made == 12  # the resume's made again, then closed
    rows = lambda run: (tmp_path / run / "metrics.jsonl").read_text()
    assert rows("cut") == rows("full") and len(rows("full").splitlines()) == 3


def test_missing_box2d_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import gymnasium.envs

    monkeypatch.setitem(sys.modules, "gymnasium.envs.box2d", None)
    monkeypatch.delattr(gymnasium.envs, "box2d", raising=False)
    assert main(_tiny_argv(tmp_path, "lunarlander")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "task 'lunarlander' needs Box2D: pip install" in err, err
    assert not any(tmp_path.iterdir())


def test_unknown_gymnasium_id_is_a_clear_error(tmp_path, capsys):
    assert main(_tiny_argv(tmp_path, "gym:NoSuchEnv-v0")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "task 'NoSuchEnv-v0' could not be made by gymnasium" in err, err
    assert not any(tmp_path.iterdir())


def test_gymnasium_task_missing_a_module_is_a_clear_error(tmp_path, capsys, monkeypatch):
    def make(env_id, **kwargs):  # what gymnasium's MuJoCo tasks raise without imageio
        raise ModuleNotFoundError("No module named 'imageio'", name="imageio")

    monkeypatch.setattr(gym, "make", make)
    assert main(_tiny_argv(tmp_path, "gym:HalfCheetah-v5")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs the module 'imageio': pip install -e '.[gym-mujoco]' in the fdrl_jax checkout" in err, err
    assert not any(tmp_path.iterdir())


def test_paper_communication_periods_are_the_defaults():
    periods = {name: envs.task_defaults(name)[0] for name in envs.TASKS}
    assert periods == {"pendulum": 100, "cartpole": 20, "lunarlander": 300, "bipedalwalkerhardcore": 400,
                       **{m: 10_000 for m in envs.MUJOCO_TASKS}}
    assert all(envs.task_defaults(m)[1] == 100 for m in envs.MUJOCO_TASKS)


def test_host_task_makes_one_host_call_per_env_step_for_every_run_and_client(monkeypatch):
    task = make_task("gym:Pendulum-v1")
    calls = []  # per host call: which pool function, over how many environments
    for name in ("open", "step"):
        fn = getattr(task.pool, name)
        counted = lambda *args, fn=fn, name=name: calls.append((name, len(args[0]))) or fn(*args)
        monkeypatch.setattr(task.pool, name, counted)
    env = DynamicEnv(task)
    runs, clients, steps = 2, 3, 4
    per_client = lambda f: jax.vmap(jax.vmap(f))
    centres = per_client(env.sample_centre)(jax.random.split(jax.random.key(0), (runs, clients)))

    @jax.jit
    def rollout(keys, step_keys, actions):
        body = lambda s, xs: (per_client(env.step)(xs[0], s, xs[1], centres)[0], None)
        return jax.lax.scan(body, per_client(env.reset)(keys, centres), (step_keys, actions))[0]

    state = rollout(jax.random.split(jax.random.key(1), (runs, clients)),
                    jax.random.split(jax.random.key(2), (steps, runs, clients)), np.zeros((steps, runs, clients, 1)))
    assert calls == [("open", runs * clients)] + [("step", runs * clients)] * steps
    assert len(set(np.asarray(state.physics.handle).ravel().tolist())) == runs * clients  # one environment per client
