"""Gymnasium environments stepped on the host from inside the compiled round.

Box2D has no JAX port, so LunarLanderContinuous and BipedalWalkerHardcore (and any gymnasium id, e.g.
`HalfCheetah-v5` on CPU MuJoCo) run as ordinary gymnasium environments, one per client, kept in a
host-side pool. The JAX side holds only a handle (int32) per environment; `jax.experimental.io_callback`
opens, steps and auto-resets them, so the round stays one compiled call. Under the runs and clients
vmaps there is one host call per env step for all of them (`batched_io_callback`), which steps each
environment with its own handle, action and parameters: in turn, or spread over worker processes
(`envs.host_pool`, the same results).

Per-client physical parameters are applied on the host at every episode reset: the parameters of the
new episode are drawn in JAX (`DynamicEnv`) and passed with every step, the host uses them only when the
episode ends.

A checkpoint cannot hold a gymnasium environment, but an episode is a function of its seed, its physics
and its actions: the program keeps those beside the handle (`HostEnv`), and a resumed run makes each
environment again and replays its episode to where it was (`HostTask.reattach`), checking that it gives
the observation recorded. That needs every episode to start from a reset that leaves nothing of the
episodes before it, which gymnasium's BipedalWalker does not do by itself (`make_bipedal_hardcore`).
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import Task, TaskUnavailable
from envs.host_pool import EnvPool, take

NEEDS_BOX2D = "needs Box2D: pip install -e '.[box2d]' in the fdrl_jax checkout (or: pip install box2d pygame)"


def _gymnasium():
    try:
        import gymnasium
    except ImportError as e:  # pragma: no cover - gymnasium is a dependency
        raise TaskUnavailable("gymnasium", "needs gymnasium: pip install gymnasium") from e
    return gymnasium


def batched_io_callback(host_fn: Callable, shapes, *args):
    """`io_callback(host_fn, shapes, *args)` that stays one host call under vmap: under any number of
    vmaps, `host_fn` is called once for every element, with each argument and result carrying one flat
    leading batch axis (an unbatched argument broadcast to it). io_callback's own vmap rule would loop,
    one host round trip per element."""
    return _batched_call(host_fn, shapes, ())(*args)


def _batched_call(host_fn: Callable, shapes, batch: tuple[int, ...]):
    """The callback at vmap depth `len(batch)`: arguments and results with `batch` in front."""
    out_shapes = jax.tree.map(lambda s: jax.ShapeDtypeStruct(batch + s.shape, s.dtype), shapes)

    def flat_fn(*args):
        flat = jax.tree.map(lambda a: np.asarray(a).reshape((-1, *np.shape(a)[len(batch):])), args)
        return jax.tree.map(lambda o, s: np.asarray(o, s.dtype).reshape(s.shape), host_fn(*flat), out_shapes)

    @jax.custom_batching.custom_vmap
    def call(*args):
        return jax.experimental.io_callback(flat_fn, out_shapes, *args)

    @call.def_vmap
    def rule(axis_size, in_batched, *args):
        spread = lambda a, b: a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))
        args = jax.tree.map(spread, list(args), list(in_batched))
        out = _batched_call(host_fn, shapes, (axis_size, *batch))(*args)
        return out, jax.tree.map(lambda _: True, out)

    return call


def _seed(key: jax.Array) -> jax.Array:
    return jax.random.randint(key, (), 0, np.iinfo(np.int32).max, dtype=jnp.int32)


@struct.dataclass
class HostEnv:
    """A host environment as the program holds it: its handle, and what makes its episode again in a fresh
    environment: the seed the episode was reset with, its actions so far (the first `EpisodeState.t` rows
    of `actions`) and the environment's own observation now (before any noise), which a replay must give."""

    handle: jax.Array  # int32
    seed: jax.Array  # int32
    actions: jax.Array  # (max_episode_steps, act_dim)
    raw_obs: jax.Array  # (obs_dim,)


class ReplayMismatch(RuntimeError):
    """A host environment made again did not come back to where the checkpoint left it."""


@dataclass(frozen=True, eq=False)
class HostTask(Task):
    """A `Task` whose state lives on the host. `reset/observe/step` are unused; `open` and `host_step`
    (called by `DynamicEnv`) cross to the host through `batched_io_callback`."""

    pool: EnvPool | None = None
    host: bool = True

    def open(self, key, params, like: HostEnv | None = None) -> tuple[HostEnv, jax.Array]:
        """A new episode: in the environment of `like`, or in a new one."""
        h = jnp.asarray(-1 if like is None else like.handle, jnp.int32)
        seed = _seed(key)
        shapes = (jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((self.obs_dim,), jnp.float32))
        handle, obs = batched_io_callback(self.pool.open, shapes, h, seed, dict(params))
        return HostEnv(handle, seed, jnp.zeros((self.max_episode_steps, self.act_dim), jnp.float32), obs), obs

    def host_step(self, env: HostEnv, t, action, time_up, key, next_params, active=None):
        """Step `t` of the episode (0 the first), and the reset where it ends. `active` (or None: all):
        False leaves that environment as it is, and its results zeros. Returns (the environment after,
        reward, next_obs, terminated, truncated, the next episode's first observation or next_obs)."""
        obs = jax.ShapeDtypeStruct((self.obs_dim,), jnp.float32)
        flag = jax.ShapeDtypeStruct((), jnp.bool_)
        shapes = (jax.ShapeDtypeStruct((), jnp.float32), obs, flag, flag, obs)
        seed = _seed(key)
        args = (env.handle, action, time_up, seed, dict(next_params))
        if active is None:
            out = batched_io_callback(self.pool.step, shapes, *args)
        else:
            out = batched_io_callback(_active_only(self.pool.step, self.obs_dim), shapes, *args, active)
        _, next_obs, terminated, truncated, reset_obs = out
        done = terminated | truncated
        after = HostEnv(env.handle, jnp.where(done, seed, env.seed),
                        env.actions.at[t].set(action.astype(env.actions.dtype), mode="drop"),
                        jnp.where(done, reset_obs, next_obs))
        return (after, *out)

    def reattach(self, env: HostEnv, params, t) -> HostEnv:
        """`env` (host arrays, any leading axes) in environments made now in this process's pool: each
        reset with its episode's seed and physics and stepped through its recorded actions. Raises
        `ReplayMismatch` where one does not give the recorded observation, or its episode ends early."""
        lead = np.shape(env.handle)
        flat = lambda a: np.asarray(a).reshape((-1, *np.shape(a)[len(lead):]))
        seeds, actions, raw, steps = flat(env.seed), flat(env.actions), flat(env.raw_obs), flat(t)
        params = {k: flat(v) for k, v in params.items()}
        handles, obs = self.pool.open(np.full(len(seeds), -1, np.int32), seeds, params)
        try:
            self._replay(handles, obs, seeds, actions, raw, steps, params)
        except ReplayMismatch:
            self.pool.release(handles)  # the environments made for the replay go with it
            raise
        return env.replace(handle=jnp.asarray(handles.reshape(lead)))

    def _replay(self, handles, obs, seeds, actions, raw, steps, params) -> None:
        """Steps `handles` (reset, their observations `obs`) through their recorded actions; raises
        `ReplayMismatch` where one ends early or does not give the recorded observation `raw`."""
        for k in range(int(steps.max(initial=0))):
            idx = np.flatnonzero(steps > k)
            _, stepped, terminated, truncated, _ = self.pool.step(
                handles[idx], actions[idx, k], np.zeros(len(idx), np.bool_), seeds[idx], take(params, idx))
            obs[idx] = stepped
            if np.any(terminated | truncated):
                raise ReplayMismatch(f"{self.name}: an episode replayed from its seed and actions ended at step "
                                     f"{k + 1}, before the {int(steps[idx][np.argmax(terminated | truncated)])} "
                                     "steps recorded")
        wrong = np.flatnonzero(np.any(obs != raw, axis=-1))
        if len(wrong):
            raise ReplayMismatch(f"{self.name}: {len(wrong)} of {len(obs)} environments replayed from their "
                                 "seeds and actions do not give the observations recorded (the environment "
                                 "keeps state across its resets or is not deterministic)")


def _active_only(step: Callable, obs_dim: int) -> Callable:
    """`step` of the active environments of a batch alone, zeros in the places of the others."""

    def call(handles, actions, time_up, seeds, next_params, active):
        n, idx = len(handles), np.flatnonzero(active)
        out = (np.zeros(n, np.float32), np.zeros((n, obs_dim), np.float32), np.zeros(n, np.bool_),
               np.zeros(n, np.bool_), np.zeros((n, obs_dim), np.float32))
        if len(idx):
            for o, r in zip(out, step(*(take(a, idx) for a in (handles, actions, time_up, seeds, next_params)))):
                o[idx] = r
        return out

    return call


def _unused(*_):
    raise RuntimeError("host tasks are stepped through DynamicEnv (open / host_step)")


# ---- per-task physics -------------------------------------------------------------------------------

def _lunar_module():
    gym = _gymnasium()
    try:
        from gymnasium.envs.box2d import lunar_lander
    except (ImportError, gym.error.DependencyNotInstalled) as e:
        raise TaskUnavailable("lunarlander", NEEDS_BOX2D) from e
    return lunar_lander


LUNAR_NOMINAL = {"main_engine_power": 13.0, "side_engine_power": 0.6, "side_engine_height": 14.0,
                 "side_engine_away": 12.0, "gravity": -10.0}
_LUNAR_CONSTANTS = {"main_engine_power": "MAIN_ENGINE_POWER", "side_engine_power": "SIDE_ENGINE_POWER",
                    "side_engine_height": "SIDE_ENGINE_HEIGHT", "side_engine_away": "SIDE_ENGINE_AWAY"}


def make_lunar_lander():
    module = _lunar_module()

    class PerClientLunarLander(module.LunarLander):
        """LunarLander whose engine power and placement are per instance: gymnasium reads them as module
        constants inside `step`, so they are swapped in around each step (host calls are sequential)."""

        physics = dict(LUNAR_NOMINAL)

        def step(self, action):
            saved = {c: getattr(module, c) for c in _LUNAR_CONSTANTS.values()}
            try:
                for name, const in _LUNAR_CONSTANTS.items():
                    setattr(module, const, self.physics[name])
                return super().step(action)
            finally:
                for const, value in saved.items():
                    setattr(module, const, value)

    return PerClientLunarLander(continuous=True)


def _apply_lunar(env, params):
    env.physics = dict(params)
    env.gravity = params["gravity"]  # gymnasium builds the world with it at reset


BIPEDAL_NOMINAL = {"stump": 1.0, "stairs": 1.0, "pit": 1.0}


class _ObstacleMix:
    """Stands in for the walker's RNG while its terrain is generated: the draw of the next obstacle
    (gymnasium: uniform over stump, stairs, pit) uses the client's weights instead."""

    def __init__(self, rng: np.random.Generator, weights: np.ndarray):
        self._rng, self._p = rng, weights / weights.sum()
        self._uniform = bool(np.allclose(self._p, self._p[0]))  # nominal: gymnasium's own draw, exactly

    def integers(self, low, high=None, *args, **kwargs):
        if (low, high) == (1, 4) and not args and not kwargs and not self._uniform:
            return 1 + int(self._rng.choice(3, p=self._p))
        return self._rng.integers(low, high, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._rng, name)


def make_bipedal_hardcore():
    gym = _gymnasium()
    try:
        from gymnasium.envs.box2d import bipedal_walker
    except (ImportError, gym.error.DependencyNotInstalled) as e:
        raise TaskUnavailable("bipedalwalkerhardcore", NEEDS_BOX2D) from e

    class ObstacleMixWalker(bipedal_walker.BipedalWalker):
        """BipedalWalkerHardcore with per-client obstacle weights (stump, stairs, pit), each episode in a
        Box2D world of its own: gymnasium's walker rebuilds its bodies in the world it made first, whose
        contacts and broad phase keep what earlier episodes left, so an episode would depend on those
        before it (LunarLander makes a new world at every reset)."""

        weights = np.ones(3)

        def reset(self, *, seed=None, options=None):
            self._destroy()
            self.world = bipedal_walker.Box2D.b2World()
            return super().reset(seed=seed, options=options)

        def _generate_terrain(self, hardcore):
            rng = self.np_random
            self._np_random = _ObstacleMix(rng, self.weights)
            try:
                return super()._generate_terrain(hardcore)
            finally:
                self._np_random = rng

    return ObstacleMixWalker(hardcore=True)


def _apply_bipedal(env, params):
    env.weights = np.array([params["stump"], params["stairs"], params["pit"]], np.float64)


def make_host_task(
    name: str,
    make: Callable[[], Any],
    obs_dim: int,
    act_dim: int,
    max_action: float,
    max_episode_steps: int,
    nominal: Mapping[str, float] | None = None,
    apply: Callable[[Any, Mapping[str, float]], None] | None = None,
    varied: tuple[str, ...] | None = None,
    default_local_steps: int = 1000,
    default_rounds: int = 100,
    td3_defaults: Mapping[str, float] | None = None,
) -> HostTask:
    nominal = dict(nominal or {})
    return HostTask(
        name=name,
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_action=max_action,
        max_episode_steps=max_episode_steps,
        nominal=nominal,
        varied=tuple(nominal) if varied is None else varied,
        reset=_unused,
        observe=_unused,
        step=_unused,
        default_local_steps=default_local_steps,
        default_rounds=default_rounds,
        td3_defaults=dict(td3_defaults or {}),
        prepare=lambda: make().close(),
        pool=EnvPool(make, apply or _no_physics),
    )


def _no_physics(env, params) -> None:
    del env, params


def _gym_unwrapped(env_id: str, kwargs: Mapping[str, Any]):
    """gymnasium's environment without its wrappers: the run's own time limit applies, not gymnasium's."""
    return _gymnasium().make(env_id, **kwargs).unwrapped


def gymnasium_task(env_id: str, **kwargs) -> HostTask:
    """Any gymnasium environment with a Box action space symmetric about 0 (e.g. `HalfCheetah-v5`),
    without per-client physics (observation noise still applies)."""
    gym = _gymnasium()
    try:
        with warnings.catch_warnings():  # "out of date" warnings: the error below says which version to use
            warnings.simplefilter("ignore", DeprecationWarning)
            probe = gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise TaskUnavailable(env_id, f"could not be made by gymnasium: {e}") from e
    except ImportError as e:  # gymnasium's MuJoCo tasks import imageio, an extra of gymnasium's
        raise TaskUnavailable(env_id, f"needs the module {e.name!r}: pip install -e '.[gym-mujoco]' in the "
                                      "fdrl_jax checkout, for gymnasium's MuJoCo tasks") from e
    space, obs_space = probe.action_space, probe.observation_space
    limit = probe.spec.max_episode_steps or 1000
    probe.close()
    if not isinstance(space, gym.spaces.Box) or not np.allclose(space.low, -space.high) or len(set(space.high)) != 1:
        raise TaskUnavailable(env_id, "has no continuous action space symmetric about 0 with one bound; TD3 needs one")
    return make_host_task(
        name=f"gym:{env_id}",
        make=functools.partial(_gym_unwrapped, env_id, kwargs),  # a function that pickles, for host workers
        obs_dim=int(np.prod(obs_space.shape)),
        act_dim=int(np.prod(space.shape)),
        max_action=float(space.high[0]),
        max_episode_steps=int(limit),
    )


LUNARLANDER = make_host_task(
    "lunarlander", make_lunar_lander, obs_dim=8, act_dim=2, max_action=1.0, max_episode_steps=1000,
    nominal=LUNAR_NOMINAL, apply=_apply_lunar, varied=("main_engine_power", "side_engine_power", "side_engine_height"),
    default_local_steps=300, default_rounds=300,
)
BIPEDALWALKERHARDCORE = make_host_task(
    "bipedalwalkerhardcore", make_bipedal_hardcore, obs_dim=24, act_dim=4, max_action=1.0,
    max_episode_steps=2000, nominal=BIPEDAL_NOMINAL, apply=_apply_bipedal,
    default_local_steps=400, default_rounds=500,
)
