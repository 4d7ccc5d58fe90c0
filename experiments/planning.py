"""Planning a group: its folders checked, its program built, sized to the devices' memory, compiled.

Nothing here writes to a run folder; every refusal is a RunError before anything is run or written.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console

from envs import make_env
from fdrl_jax import sharding
from fdrl_jax.communication import tree_bytes
from fdrl_jax.config import buffer_capacity
from fdrl_jax.program import Program, make_program
from experiments.cells import Cell, RunError
from experiments.device_memory import device_memory_limit, over_device_limit
from experiments.run_folder import RunFolder, name_error, safe_name, same_config, saved_rounds


class Plan(NamedTuple):
    """A group ready to compile and run: what is left to run of it and its program."""

    group: list[Cell]
    todo: list[tuple[Cell, RunFolder]]
    program: Program  # of every run to do, in the order of `todo`'s cells and their seeds

    @property
    def names(self) -> str:
        """The names of the cells left to run, as errors and messages list them."""
        return ", ".join(c.name for c, _ in self.todo)

    @property
    def state_bytes(self) -> int:
        """Bytes of the round state, summed over the devices."""
        return tree_bytes(self.program.abstract)


# The share of a device's memory that a group's round state may take; the rest is left to the chunk's
# temporaries (a step's batches and activations, the round's aggregate) and to XLA.
STATE_SHARE = 0.85


def memory_budget(devices: int) -> int | None:
    """Bytes of round state that `devices` devices can hold: STATE_SHARE of what the backend lets the
    process allocate (on CPU, of the host's physical memory); None where neither is known."""
    limit = device_memory_limit()
    if limit is None and jax.default_backend() == "cpu":
        try:
            limit = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
        devices = 1  # CPU devices share the host's memory
    return None if limit is None else int(STATE_SHARE * limit * devices)


def split_to_fit(plan: Plan, budget: int) -> list[list[Cell]]:
    """The cells still to run of `plan`, packed in order into groups whose round state fits `budget`
    bytes; a cell is never split (its seeds share one run folder). Raises RunError for a cell that does
    not fit alone, naming what would make it fit."""
    runs = [c.config.seeds for c, _ in plan.todo]
    per_run = plan.state_bytes / sum(runs)
    groups: list[list[Cell]] = [[]]
    used = 0.0
    for (cell, _), n in zip(plan.todo, runs):
        need = n * per_run
        if need > budget:
            buffers = tree_bytes(plan.program.abstract.clients.buffer) / plan.state_bytes
            raise RunError(_does_not_fit(cell, n, need, budget, buffers))
        if groups[-1] and used + need > budget:
            groups.append([])
            used = 0.0
        groups[-1].append(cell)
        used += need
    return groups


def _does_not_fit(cell: Cell, runs: int, need: float, budget: int, buffer_share: float) -> str:
    """Why a cell's round state does not fit, naming what takes most of it and what would make it fit."""
    config, t = cell.config, cell.config.td3
    what = f"{runs} run(s) x {config.clients} clients need {need / 1e9:.1f} GB of round state"
    if buffer_share >= 0.5:
        why = (f"{buffer_share:.0%} of it replay buffers of {buffer_capacity(config):,} transitions in {t.buffer_dtype}",
               "lower --td3.buffer-size, use --td3.buffer-dtype bfloat16")
    else:
        why = (f"{1 - buffer_share:.0%} of it networks of width {t.hidden} and their optimizer states",
               "lower --td3.hidden")
    return (f"{cell.name}: its {what} ({why[0]}), more than the {budget / 1e9:.1f} GB this device can hold; "
            f"{why[1]}, run fewer --seeds or --clients, or shard the clients over more devices (--devices)")


def _check_resumable(folders: list[RunFolder], console: Console) -> None:
    """--resume continues from the cells' checkpoints, or refuses before anything is written where some
    cells have one and others never started (they run as one program). Rounds recorded with no checkpoint
    to continue from (a run killed before its first, or one without --checkpoint-every) are run again
    from the first round, which records the same rows, and said so."""
    saved = [f for f in folders if saved_rounds(f.checkpoint_path)]
    fresh = [f for f in folders if not f.started()]
    if saved and fresh:
        raise RunError(f"--resume: {saved[0].path} has started and {fresh[0].path} has not, and they run as one "
                       "program; resume the started cells alone (--only) and then run the others")
    if len(saved) < len(folders) and (lost := [f for f in folders if f.rows()]):
        console.print(f"[yellow]--resume: {lost[0].path} has rounds recorded but no checkpoint to continue from "
                      "(none was due yet, or it ran without --checkpoint-every); running it again from round 1[/]",
                      soft_wrap=True)


def _folders(group: list[Cell], out_root: str | Path, force: bool) -> list[RunFolder]:
    """The cells' run folders, refused where a name cannot be a folder's or names another run's folder."""
    if why := next(filter(None, (name_error(c.name) for c in group)), None):
        raise RunError(why)
    folders = [RunFolder(Path(out_root) / safe_name(c.name)) for c in group]
    for c, f in zip(group, folders):
        if f.foreign_files():  # not even under --force
            raise RunError(f"{f.path} holds files that no fdrl run wrote (or its config.json is damaged); "
                           "choose another name or --out, or move them")
        if (other := f.recorded_name()) not in (None, c.name) and not force:  # Run vs run on a case-folding disk
            raise RunError(f"{f.path} holds the run {other!r}, not {c.name!r} (this disk folds their names "
                           "together); choose another name, or --force overwrites it")
    return folders


def _check_unfinished(todo: list[tuple[Cell, RunFolder]], resume: bool, console: Console) -> None:
    """Without --force, a folder is continued only as it was asked for, and never silently started over."""
    for c, f in todo:
        recorded = f.recorded_config()
        if recorded is not None and not same_config(recorded, c.config.to_dict()):
            raise RunError(f"{f.path} holds a run of another configuration; --force overwrites it, or choose "
                           "another output folder")
        if f.started() and not resume:
            raise RunError(f"{f.path} holds an unfinished run; pass --resume to continue it or --force to start over")
    if resume:
        _check_resumable([f for _, f in todo], console)


def plan_group(group: list[Cell], out_root: str | Path, *, force: bool = False, resume: bool = False,
               console: Console | None = None, devices: int | None = None) -> Plan | None:
    """Check the group's folders and build its program; None when every cell is finished (and not forced).
    `devices`: shard the clients over that many devices (default: all, when there are several)."""
    console = console or Console()
    folders = _folders(group, out_root, force)
    todo = [(c, f) for c, f in zip(group, folders) if force or not f.finished(c.config.to_dict())]
    for c, f in zip(group, folders):
        if (c, f) not in todo:
            console.print(f"[dim]skip {c.name}: finished ({f.summary_path}); --force reruns it[/]")
    if not todo:
        return None
    if not force:
        _check_unfinished(todo, resume, console)

    config = todo[0][0].config
    batch = config.clients * sum(c.config.seeds for c, _ in todo)  # environments stepped together
    env = make_env(config.task, config.env, batch)  # raises TaskUnavailable before anything is written
    # psi is a leaf where runs of several noise levels are batched, and where a resumed run's checkpoint was
    # saved so (the rest of its group finished before it): the values are the same either way
    resumed_leaf = resume and any(f.recorded_noise_leaf() and f.started() for _, f in todo)
    if len({c.config.env.obs_noise for c, _ in todo}) > 1 or resumed_leaf:
        env = dataclasses.replace(env, noise_leaf=True)
    host = env.task.host
    if host and (devices or 1) > 1:
        raise RunError(f"devices: {config.task} is stepped on the host (gymnasium) and cannot be sharded; "
                       "run it with --devices 1")
    if env.task.host_physics and jax.process_count() > 1:
        raise RunError(f"env.backend: {env.task.name} steps every client's physics in one process; a job of "
                       f"{jax.process_count()} processes runs the MuJoCo tasks with --env.backend mjx")
    n_devices = devices if devices is not None else 1 if host else len(jax.devices())
    if devices is None and n_devices > 1:  # by default, as many devices as divide the clients evenly
        n_devices = max(d for d in range(1, n_devices + 1) if config.clients % d == 0)
    mesh = None
    if n_devices > 1 or (devices is not None and not host):
        try:
            mesh = sharding.client_mesh(n_devices)
            sharding.check_clients(config.clients, mesh)
        except sharding.ShardingError as err:
            raise RunError(str(err)) from None
    keys = jnp.concatenate([jax.random.split(jax.random.key(c.config.seed), c.config.seeds) for c, _ in todo])
    noise = None
    if env.noise_leaf:  # each run's psi, in the clients' centres from the first reset on
        noise = np.concatenate([np.full(c.config.seeds, c.config.env.obs_noise, np.float32) for c, _ in todo])
    return Plan(group, todo, make_program(config, env, mesh=mesh, keys=keys, obs_noise=noise))


def plan_to_fit(group: list[Cell], out_root: str | Path, console: Console,
                **kw) -> list[tuple[list[Cell], Plan | None]]:
    """`plan_group`, and where the group's round state does not fit the devices' memory, one plan per
    sub-group that does (`split_to_fit`), each compiled and run on its own."""
    plan = plan_group(group, out_root, console=console, **kw)
    if plan is None:
        return [(group, None)]
    n_devices = plan_devices(plan)
    budget = memory_budget(n_devices)
    if budget is None or plan.state_bytes <= budget:
        return [(group, plan)]
    parts = split_to_fit(plan, budget)
    if len(parts) == 1:
        return [(group, plan)]
    console.print(f"{plan.todo[0][0].config.task}: {sum(c.config.seeds for c, _ in plan.todo)} runs need "
                  f"{plan.state_bytes / 1e9:.1f} GB of round state, more than the {budget / 1e9:.1f} GB that fit "
                  f"this device: running them as {len(parts)} programs ({', '.join(str(len(p)) for p in parts)} "
                  "cell(s) each)")
    return [(part, plan_group(part, out_root, console=console, **kw)) for part in parts]


def plan_devices(plan: Plan) -> int:
    """How many devices the group's clients are sharded over."""
    return 1 if plan.program.shardings is None else jax.tree.leaves(plan.program.shardings)[0].mesh.size


def lower_plan(plan: Plan):
    """Trace the group's chunk on abstract state (no memory is allocated for it)."""
    return plan.program.chunk.lower(plan.program.abstract, 0)


def check_fits(plan: Plan, compiled) -> None:
    """RunError, before anything is run or written, when the compiled chunk needs more device memory
    than the device allows. `plan_to_fit` sized the group by its round state alone; this also counts
    the chunk's temporaries (a step's batches and activations for every client, the aggregate)."""
    if (over := over_device_limit(compiled)) is None:
        return
    need, limit = over
    config, n = plan.todo[0][0].config, plan_devices(plan)
    runs = sum(c.config.seeds for c, _ in plan.todo)
    per = "" if n == 1 else f" on each of its {n} devices"
    raise RunError(f"{plan.names}: the compiled round needs {need / 1e9:.1f} GB of "
                   f"device memory{per} ({plan.state_bytes / n / 1e9:.1f} GB of it round state for {runs} run(s) x "
                   f"{config.clients} clients), more than the {limit / 1e9:.1f} GB a device allows; run fewer "
                   "seeds or clients at once (--seeds, --clients), a smaller --td3.batch-size or "
                   "--td3.buffer-size, or shard the clients over more devices (--devices)")


def timed_compile(lowered) -> tuple[Any, float]:
    """(executable, seconds). XLA compiles outside the GIL, so a thread pool compiles groups in parallel."""
    t0 = time.perf_counter()
    return lowered.compile(), time.perf_counter() - t0
