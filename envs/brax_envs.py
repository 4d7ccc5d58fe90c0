"""Brax's environments of the five MuJoCo tasks, loaded once and quietly, and the engines' names.

Both physics engines of a MuJoCo task start from these environments: MJX (and Brax's other pipelines)
use them as they are, MuJoCo C on the host (envs.mujoco_host) swaps their physics pipeline.
"""
from __future__ import annotations

import contextlib
import functools
import io
import logging
import warnings

import jax

from envs.base import TaskUnavailable

# Brax's physics pipelines, and "mujoco": MuJoCo C on the host (envs.mujoco_host), the same model and task code
HOST_BACKEND = "mujoco"
BACKENDS = ("mjx", HOST_BACKEND, "generalized", "positional", "spring")
# Each task keeps Brax's own solver settings. One Newton iteration on the planar tasks (Brax's setting for
# ant and humanoid) left their contact solves unconverged: under bang-bang actions halfcheetah's |obs| grew
# to 188 (28 with Brax's settings) and runs stopped on non-finite losses, so that option is gone; MuJoCo C
# (`--env.backend mujoco`) is the fast engine at small batches.
# name -> (Brax name, observation size, action size), as Brax's defaults give them (checked by a test)
SPECS = {
    "halfcheetah": ("halfcheetah", 17, 6),
    "hopper": ("hopper", 11, 3),
    "walker2d": ("walker2d", 17, 6),
    "ant": ("ant", 27, 8),
    "humanoid": ("humanoid", 244, 17),
}


@functools.cache
def brax_env(name: str, backend: str = "mjx"):
    """The Brax environment (cached: one per task and Brax pipeline)."""
    pipelines = [b for b in BACKENDS if b != HOST_BACKEND]
    if backend not in pipelines:
        raise ValueError(f"env.backend: got {backend!r} for a Brax environment; allowed: {', '.join(pipelines)}")
    try:
        with _prints_logged():  # mujoco.mjx prints two lines about its optional warp backend on import
            from brax import envs
    except ImportError as e:  # pragma: no cover - brax is a dependency
        raise TaskUnavailable(name, "needs Brax and MuJoCo MJX: pip install brax mujoco-mjx") from e
    # built concretely even when first asked for inside a trace: it is cached and outlives that trace
    with jax.ensure_compile_time_eval(), mujoco_warnings_logged():
        return envs.get_environment(SPECS[name][0], backend=backend)


# What Brax and MuJoCo say while a model is first loaded, none of which a user can act on, goes to this
# logger (INFO) instead of the run's output.
_log = logging.getLogger(__name__)


@contextlib.contextmanager
def _prints_logged():
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            yield
    finally:
        for line in printed.getvalue().splitlines():
            _log.info(line)


@contextlib.contextmanager
def mujoco_warnings_logged():
    """MuJoCo's compiler warnings go to the logger, not to MUJOCO_LOG.TXT in the working directory
    (MuJoCo's default, which left that file beside every halfcheetah run: Brax's own model sets the
    deprecated settotalmass), and Brax's notice that it is no longer maintained is not shown. The
    previous handler and warning filters are restored. Newer MuJoCo raises its compiler's warnings as
    Python warnings (`MjSpec.compile`): those, and any other warning while a model loads, are logged too."""
    import mujoco

    old = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: _log.info("MuJoCo: %s", message))
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.filterwarnings("ignore", "Brax System, piplines and environments are not actively", UserWarning)
            yield
    finally:
        mujoco.set_mju_user_warning(old)
    for caught_warning in caught:
        _log.info("%s: %s", caught_warning.category.__name__, caught_warning.message)
