"""The MuJoCo C backend (`--env.backend mujoco`): the same tasks as MJX, physics on the host."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.mujoco import HOST_UP_TO, SPECS, brax_env, default_backend, make_mujoco_task
from envs import host_pool
from envs.host_pool import host_workers
from envs.mujoco_host import host_env, host_model
from envs.mujoco_physics import THREADED_FROM, HostPhysics
from experiments.cli import main, run_config
from experiments.cells import Cell, Interrupted, RunError
from experiments.runner import run_group
from tests.helpers import PHYSICS, ROLLOUT_STEPS, rollout_actions, short_episodes, task_rollout

FAST = "halfcheetah"  # the task whose MJX program test_mujoco.py's per-client physics test compiles too


def test_host_model_is_braxs_model_with_frame_sensors_and_braxs_solver_options():
    for name in SPECS:
        model, brax_sys = host_model(name), brax_env(name).sys
        ref = brax_sys.mj_model
        for field in dir(ref):
            theirs = getattr(ref, field)
            if field.startswith(("_", "name", "sensor")) or not isinstance(theirs, np.ndarray):
                continue
            ours = getattr(model, field)
            if field in ("jnt_range", "actuator_forcerange"):  # Brax writes +-inf where no limit applies
                limited = ref.jnt_limited if field == "jnt_range" else ref.actuator_forcelimited
                ours, theirs = ours[limited == 1], theirs[limited == 1]
            np.testing.assert_array_equal(ours, theirs, err_msg=f"{name}.{field}")
        assert model.nsensordata == 13 * (ref.nbody - 1), name
        for option in ("timestep", "solver", "iterations", "ls_iterations", "disableflags"):
            assert getattr(model.opt, option) == pytest.approx(float(np.asarray(getattr(brax_sys.opt, option))))
    # Brax runs ant and humanoid on MJX with one Newton iteration; its model file says four
    assert (host_model("ant").opt.iterations, brax_env("ant").sys.mj_model.opt.iterations) == (1, 4)


# The first two steps differ by float32 rounding (MJX) against float64 (C): 1e-4 of each value's scale.
# Contacts then amplify that rounding, as any two float precisions of one chaotic system: over 20 steps
# the trajectories stay within 3% of scale. A wrong frame, a kinematics read a substep late or early, or
# physics scaled differently, moves observations by 0.1 or more in the first step.
@pytest.mark.parametrize("name", [n if n == FAST else pytest.param(n, marks=pytest.mark.slow) for n in sorted(SPECS)])
def test_both_backends_step_the_same_trajectory_with_per_client_physics(name):
    mjx_task, c_task = envs.make_task(name), envs.make_task(name, backend="mujoco")
    c_task.prepare()
    keys = jax.random.split(jax.random.key(0), 3)
    actions = rollout_actions(mjx_task.act_dim)
    (obs0_a, (obs_a, rew_a, done_a)), (obs0_b, (obs_b, rew_b, done_b)) = (
        task_rollout(t, keys, PHYSICS, actions) for t in (mjx_task, c_task))
    np.testing.assert_allclose(obs0_b, obs0_a, rtol=1e-5, atol=1e-5)  # Brax's reset draws, one forward pass
    np.testing.assert_allclose(obs_b[:2], obs_a[:2], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rew_b[:2], rew_a[:2], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(obs_b, obs_a, rtol=0.03, atol=0.03)
    np.testing.assert_allclose(rew_b, rew_a, rtol=0.03, atol=0.03)
    np.testing.assert_array_equal(done_b, done_a)
    assert obs_a.shape == (ROLLOUT_STEPS, 3, SPECS[name][1])


@pytest.mark.parametrize("spin_us", [0, 2000])  # workers that sleep between messages, or poll for them
def test_worker_processes_step_the_same_bits_as_this_process(monkeypatch, spin_us):
    monkeypatch.setattr(host_pool, "SPIN_US", spin_us)
    physics = HostPhysics(host_model("hopper"), 4)
    n = THREADED_FROM + 3  # shares of 6, 7 and 6 slots over three workers
    qpos = np.tile(physics.model.qpos0, (n, 1)) + np.linspace(0, 0.01, n)[:, None]
    mass, friction = np.linspace(0.7, 1.3, n), np.linspace(1.2, 0.8, n)  # every slot's own physics
    ctrl = np.linspace(-1, 1, 3 * n, dtype=np.float32).reshape(n, 3)

    def episode():
        start = physics.reset(qpos, np.zeros((n, physics.model.nv)), mass, friction)
        steps = [physics.step(start[0], ctrl, mass, friction)]
        steps.append(physics.step(steps[-1][0], -ctrl, mass, friction))
        return [a for result in (start, *steps) for a in result]

    try:
        with host_workers(0):
            here = episode()
        assert physics.workers == 0
        with host_workers(3):
            there = episode()
            assert physics.workers == 3
            small = physics.step(here[4][:5], -ctrl[:5], mass[:5], friction[:5])  # a count serves any batch
        for a, b in zip(here, there, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        for a, b in zip(small, (x[:5] for x in here[8:])):
            np.testing.assert_array_equal(a, b)
        with host_workers(3):  # a worker killed: the call fails, the next one starts new workers
            physics._workers.processes[1].kill()
            with pytest.raises(host_pool.WorkerFailure, match=r"^MuJoCo physics worker 1 ended \(exit code -9\)$"):
                physics.step(here[4], -ctrl, mass, friction)
            again = physics.step(here[4], -ctrl, mass, friction)
            assert physics.workers == 3
        for a, b in zip(again, here[8:], strict=True):
            np.testing.assert_array_equal(a, b)
    finally:
        physics.close()
    assert physics.workers == 0

def test_host_step_is_a_pure_function_of_state_action_and_physics():
    host = host_env("hopper")[1].host
    n = 4
    qpos = np.tile(host.model.qpos0, (n, 1)) + np.linspace(0, 0.01, n)[:, None]
    bits, q, qd, sensors = host.reset(qpos, np.zeros((n, host.model.nv)), np.ones(n), np.ones(n))
    assert bits.dtype == np.uint32 and bits.shape == (n, 2 * host.nstate) and q.dtype == np.float32
    ctrl = np.full((n, 3), 0.5, np.float32)
    heavy = np.array([1.0, 1.0, 1.5, 1.0])
    first = host.step(bits, ctrl, heavy, np.ones(n))
    host.step(first[0][::-1].copy(), -ctrl, np.ones(n), np.full(n, 0.7))  # other states, other physics
    again = host.step(bits, ctrl, heavy, np.ones(n))  # the slots' leftovers do not leak into a call
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    state = first[0].view(np.float64)
    np.testing.assert_array_equal(state[:, 0], 4 * host.model.opt.timestep)  # time: frame skip 4 (Brax)
    assert np.any(state[:, 1:1 + host.model.nq] != state[:, 1:1 + host.model.nq].astype(np.float32))  # float64
    assert np.max(np.abs(first[1][2] - first[1][0])) > 1e-4  # the heavier hopper moved differently


def test_one_host_call_per_env_step_for_every_run_and_client(monkeypatch):
    calls = {"reset": [], "step": []}
    host = host_env("hopper")[1].host
    for kind in calls:
        def counted(*args, kind=kind, fn=getattr(host, kind)):
            calls[kind].append(args[0].shape[0])
            return fn(*args)
        monkeypatch.setattr(host, kind, counted)
    task = make_mujoco_task("hopper", "mujoco")  # fresh inner jits: traced now, with the counting host
    runs, clients, steps = 2, 3, 5
    physics = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs, clients)), PHYSICS)
    keys = jax.random.split(jax.random.key(0), (runs, clients))
    actions = jnp.zeros((steps, runs, clients, task.act_dim))

    @jax.jit
    def rollout(keys, physics, actions):
        per_client = lambda f: jax.vmap(jax.vmap(f))
        body = lambda s, a: (per_client(task.step)(s, a, physics)[0], None)
        return jax.lax.scan(body, per_client(task.reset)(keys, physics), actions)[0]

    jax.block_until_ready(rollout(keys, physics, actions))
    assert calls == {"reset": [runs * clients], "step": [runs * clients] * steps}


HOPPER_RUN = ["--task", "hopper", "--env.backend", "mujoco", "--method", "QAvg", "--clients", "2", "--rounds", "2",
              "--chunk-rounds", "1", "--local-steps", "6", "--td3.hidden", "16", "--td3.batch-size", "4",
              "--td3.warmup-steps", "3", "--env.obs-noise", "1", "--env.physics", "mass"]


@pytest.mark.slow  # hopper's run is the fast tier's, below
@pytest.mark.parametrize("name", sorted(set(SPECS) - {"hopper"}))
def test_short_run_of_each_other_task_on_mujoco_c(tmp_path, monkeypatch, name):
    short_episodes(monkeypatch, name)
    assert main(["run", *HOPPER_RUN, "--task", name, "--no-progress", "--out", str(tmp_path), "--name", "r"]) == 0
    assert np.isfinite(json.loads((tmp_path / "r" / "summary.json").read_text())["final_return_mean"])


def test_a_hopper_run_on_mujoco_c_resumes_exactly(tmp_path, monkeypatch):
    """The physics state is in the checkpointed pytree: a run cut after its first round and resumed writes
    the uninterrupted run's metrics (here, the CLI's) bit for bit."""
    short_episodes(monkeypatch, "hopper")
    assert main(["run", *HOPPER_RUN, "--no-progress", "--out", str(tmp_path), "--name", "full"]) == 0
    meta = json.loads((tmp_path / "full" / "config.json").read_text())
    assert meta["config"]["env"]["backend"] == "mujoco" and meta["config"]["env"]["physics"] == "mass"
    assert np.isfinite(json.loads((tmp_path / "full" / "summary.json").read_text())["final_return_mean"])
    group = [Cell("cut", run_config(HOPPER_RUN))]

    def interrupt(done):
        if done == 1:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted):
        run_group(group, tmp_path, progress=False, on_chunk=interrupt)
    run_group(group, tmp_path, progress=False, resume=True)
    rows = lambda run: (tmp_path / run / "metrics.jsonl").read_text()
    assert rows("cut") == rows("full") and len(rows("full").splitlines()) == 2


def test_a_host_worker_that_ends_stops_the_run_with_one_line_and_keeps_its_rounds(tmp_path, monkeypatch, capsys):
    short_episodes(monkeypatch, "hopper")
    host, metrics = host_env("hopper")[1].host, tmp_path / "r" / "metrics.jsonl"

    def compute(*args):
        if metrics.exists() and metrics.read_text():  # the second round's first step
            raise host_pool.WorkerFailure("MuJoCo physics worker 1 ended (exit code -9)")
        return HostPhysics.compute(host, *args)

    monkeypatch.setattr(host, "compute", compute)
    args = ["run", *HOPPER_RUN, "--no-progress", "--out", str(tmp_path), "--name", "r"]
    assert main(args) == 3
    err = capsys.readouterr().err
    assert err.splitlines() == [f"fdrl run: error: r: MuJoCo physics worker 1 ended (exit code -9) in round 2; the "
                                "rounds before it are in metrics.jsonl (no checkpoint kept)"], err
    assert len(metrics.read_text().splitlines()) == 1


def test_a_host_worker_that_fails_while_the_state_is_made_is_one_line_too(tmp_path, monkeypatch, capsys):
    from experiments import group_run

    def failed(*args):
        raise host_pool.WorkerFailure("MuJoCo physics worker 0 failed: MemoryError\nits traceback")

    monkeypatch.setattr(group_run, "initial_state", failed)
    assert main(["run", *HOPPER_RUN, "--no-progress", "--out", str(tmp_path), "--name", "r"]) == 3
    assert capsys.readouterr().err.splitlines() == [
        "fdrl run: error: r: MuJoCo physics worker 0 failed: MemoryError while the round state was made or "
        "restored; no round ran"]
    assert not (tmp_path / "r" / "metrics.jsonl").exists()


def test_auto_picks_mujoco_c_on_a_cpu_and_by_batch_on_a_gpu_and_mjx_across_processes():
    assert envs.resolve_backend("hopper", "auto", 2048) == "mujoco"  # this CPU
    assert envs.resolve_backend("hopper", "mjx", 5) == "mjx" and envs.resolve_backend("pendulum", "auto") == "mjx"
    for name, up_to in HOST_UP_TO.items():
        assert default_backend(name, min(up_to, 1 << 20), "gpu") == "mujoco", name
        assert default_backend(name, up_to + 1, "gpu") == "mjx", name
        assert default_backend(name, 5, "cpu", processes=2) == "mjx", name  # C steps every client in one process


def test_a_job_of_several_processes_does_not_run_mujoco_c(tmp_path, monkeypatch):
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    with pytest.raises(RunError, match="steps every client's physics in one process; a job of 2 processes runs"):
        run_group([Cell("r", run_config(HOPPER_RUN))], tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_a_step_submitted_ahead_is_collected_bit_for_bit_and_others_are_computed():
    host = host_env("hopper")[1].host
    n = 3
    qpos = np.tile(host.model.qpos0, (n, 1)) + np.linspace(0, 0.01, n)[:, None]
    bits = host.reset(qpos, np.zeros((n, host.model.nv)), np.ones(n), np.ones(n))[0]
    ctrl, ones, other = np.full((n, 3), 0.5, np.float32), np.ones(n), np.full(n, 0.7)
    recomputed = host.recomputed
    (ticket,) = host.submit(bits, ctrl, ones, other)
    np.testing.assert_array_equal(ticket, np.ones(n, np.float32))
    for a, b in zip(host.collect(bits, ctrl, ticket, ticket, ones, other), host.step(bits, ctrl, ones, other)):
        np.testing.assert_array_equal(a, b)
    assert host.recomputed == recomputed
    host.submit(bits, ctrl, ones, other)  # never collected: the next collection of other arguments drops it
    for a, b in zip(host.collect(bits, -ctrl, ticket, ticket, ones, ones), host.step(bits, -ctrl, ones, ones)):
        np.testing.assert_array_equal(a, b)
    assert host.recomputed == recomputed + 1 and not host._pending


@pytest.mark.slow  # two hopper runs; a submission collected and a stale one dropped are the fast tier's
def test_sample_first_steps_the_physics_beside_the_update_and_writes_the_serial_runs_metrics(tmp_path, monkeypatch):
    """Sample-first on MuJoCo C submits each step's physics before the update and collects them after:
    every collection finds its step, and the run writes the metrics of the same order with the host step
    called in one piece (its task without `submit`), bit for bit. (What the order itself changes:
    test_td3.py.)"""
    short_episodes(monkeypatch, "hopper")
    host = host_env("hopper")[1].host
    run = [*HOPPER_RUN, "--td3.update-order", "sample-first", "--no-progress", "--out", str(tmp_path)]
    submitted, recomputed = [], host.recomputed
    monkeypatch.setattr(host, "submit", lambda *a, fn=host.submit: submitted.append(1) or fn(*a))
    assert main(["run", *run, "--name", "ahead"]) == 0
    assert len(submitted) == 2 * 6 and host.recomputed == recomputed  # 2 rounds x 6 steps, all collected
    whole = envs.make_mujoco_task
    monkeypatch.setattr(envs, "make_mujoco_task", lambda *a: dataclasses.replace(whole(*a), submit=None))
    assert main(["run", *run, "--name", "serial"]) == 0
    rows = lambda name: (tmp_path / name / "metrics.jsonl").read_text()
    assert rows("ahead") == rows("serial") and len(submitted) == 12
