"""The host loop of a run group: init, jitted chunks of rounds, files, checkpoints. Side effects live here.

A *cell* is one configuration with all its seeds, written to one run folder (experiments.run_folder). Cells
whose configs differ only in seed, number of seeds or observation-noise level share one compiled program:
`group_cells` puts them in one *group*, whose runs (every seed of every cell) are the outer vmapped
`runs` axis; psi becomes a per-run leaf of the clients' centres. Each chunk of rounds is one jitted call,
compiled once per group.

Failure handling: a non-finite loss stops its group with a message naming cell, seed, client and round
(other groups still run); Ctrl-C finishes the chunk in flight, writes its rows, checkpoints and exits.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import shutil
import signal
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

import fdrl_jax
from envs import make_env
from fdrl_jax import sharding, sparse
from fdrl_jax.communication import tree_bytes
from fdrl_jax.config import Config, buffer_capacity, local_steps, validate
from fdrl_jax.diagnostics import MAX_REDUCED
from fdrl_jax.program import Program, make_program
from experiments.checkpoint import Checkpoints, saved_rounds
from experiments.device_memory import device_memory_limit, on_out_of_memory, over_device_limit, program_bytes
from experiments.metrics_writer import CellRecord
from experiments.run_folder import RunFolder, name_error, safe_name, tensorboard_missing

LOSS_NAMES = ("critic_loss", "actor_loss", "q", "aux_l1", "aux_l2")


class CellSpec(NamedTuple):
    """Where a cell sits in a report: `row` (label and setting), `column` (task), the paper's value."""

    table: int | None
    row: str
    column: str
    setting: str  # "obs_noise=1", "sparsity=0.7", "clients=10", a grid's axes, or ""
    paper: tuple[float, float] | None = None
    index: int = 0  # position in its table or grid (report order)


class Cell(NamedTuple):
    name: str  # run folder name under the output root
    config: Config  # validated
    spec: CellSpec | None = None


class RunError(Exception):
    """A run group could not go on. `code`: the exit status, 2 for what the user must change (an
    unfinished folder without --resume, ...), 3 for a failed run (a non-finite loss)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class Interrupted(Exception):
    """Ctrl-C or SIGTERM: the rounds so far are written and checkpointed. `signum`: which of the two."""

    def __init__(self, message: str, signum: int = signal.SIGINT):
        super().__init__(message)
        self.signum = signum


@contextlib.contextmanager
def stop_requests():
    """While the rounds run, Ctrl-C and SIGTERM (a cluster's scheduler preempting the job, `kill`) are
    requests, collected in the yielded list: the chunk in flight finishes and is written and saved before
    the run stops, wherever the signal lands (raising at once, as Python does, could land between writing
    a chunk and saving it). A second Ctrl-C stops at once. Signals are the main thread's alone; elsewhere
    nothing changes."""
    requested: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield requested
        return

    def handler(signum, frame):
        if signum == signal.SIGINT and signal.SIGINT in requested:
            raise KeyboardInterrupt
        requested.append(signum)

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield requested
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def group_key(config: Config) -> Config:
    return config.replace(seed=0, seeds=1, env=dataclasses.replace(config.env, obs_noise=0.0))


def group_cells(cells: list[Cell]) -> list[list[Cell]]:
    """Cells sharing one compiled program, in first-appearance order."""
    groups: dict[Config, list[Cell]] = {}
    for cell in cells:
        groups.setdefault(group_key(cell.config), []).append(cell)
    return list(groups.values())


def _layer_sparsity(agent) -> dict[str, Any]:
    out = {"actor": sparse.sparsity_report(agent.actor.masks), "critic": sparse.sparsity_report(agent.critic.masks)}
    if agent.aux is not None:
        out["aux"] = sparse.sparsity_report(agent.aux.masks)
    return out


def _round_record(metrics: dict, run: int, i: int, seed: int, round_index: int) -> dict:
    row: dict[str, Any] = {"round": round_index, "seed": seed}
    per_client = {k: np.asarray(v[run, i]) for k, v in metrics.items()}
    row["eval_return"] = float(per_client["eval_return"].mean())
    row["eval_return_clients"] = [float(x) for x in per_client["eval_return"]]
    for name, v in per_client.items():
        if name == "eval_return" or name.endswith("_n"):
            continue
        n = per_client.get(name + "_n")
        if n is not None and n.sum() == 0:
            continue
        row[name] = float(v.max() if name in MAX_REDUCED else v.mean())
    if "client_return" in per_client:
        row["client_return_clients"] = [float(x) for x in per_client["client_return"]]
    return row


def first_non_finite(metrics: dict) -> tuple[str, int, int, int] | None:
    """(loss name, run, chunk round, client) of the first non-finite loss, in round order."""
    hits = []
    for name in LOSS_NAMES:
        if name not in metrics:
            continue
        bad = ~np.isfinite(metrics[name]) & (metrics[name + "_n"] > 0)
        for run, i, client in zip(*np.nonzero(bad)):
            hits.append((int(i), int(run), int(client), name))
    if not hits:
        return None
    i, run, client, name = min(hits)
    return name, run, i, client


def _meta(cell: Cell, strategy, agent, buffer, group: list[Cell], env) -> dict:
    config = cell.config
    spec = cell.spec or CellSpec(None, config.label, config.task, "")
    return {
        "name": cell.name,  # the folder's name is an encoding of it, which a case-insensitive disk may fold
        "config": config.to_dict(),
        "cell": spec._asdict(),
        "label": config.label,
        "local_steps": local_steps(config),
        "strategy": {"name": strategy.name, **strategy.doc},
        "aux_l1_reading": config.aux.l1 if config.am else None,
        "effective_sparsity": config.effective_sparsity,
        "sparsity": _layer_sparsity(agent),
        "replay_bytes_per_client": tree_bytes(buffer.data),
        "batched_with": [c.name for c in group],
        "simulator": env.task.name,  # with the physics engine that env.backend "auto" picked (e.g. hopper-mujoco)
        "versions": {"fdrl_jax": fdrl_jax.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
    }


def _check_controls(force: bool, resume: bool, tensorboard: bool) -> None:  # before anything is compiled or written
    if force and resume:
        raise RunError("force and resume: choose one (force starts the cells over, resume continues them)")
    if tensorboard and (why := tensorboard_missing()):
        raise RunError(f"tensorboard: {why}")


class Plan(NamedTuple):
    """A group ready to compile and run: what is left to run of it and its program."""

    group: list[Cell]
    todo: list[tuple[Cell, RunFolder]]
    program: Program  # of every run to do, in the order of `todo`'s cells and their seeds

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


def _check_resumable(folders: list[RunFolder]) -> None:
    """--resume continues from a checkpoint or refuses, before anything is written: a started run with no
    checkpoint would otherwise lose its recorded rounds to a fresh start."""
    started = [f for f in folders if f.started()]
    for f in started:
        if not saved_rounds(f.checkpoint_path):
            raise RunError(f"--resume: {f.path} has rounds recorded but no checkpoint to continue from (it ran "
                           "without --checkpoint-every); --force starts it over, deleting them")
    if started and len(started) < len(folders):
        fresh = next(f for f in folders if not f.started())
        raise RunError(f"--resume: {started[0].path} has started and {fresh.path} has not, and they run as one "
                       "program; resume the started cells alone (--only) and then run the others")


def _folders(group: list[Cell], out_root: str | Path, force: bool) -> list[RunFolder]:
    """The cells' run folders, refused where a name cannot be a folder's or names another run's folder."""
    if why := next(filter(None, (name_error(c.name) for c in group)), None):
        raise RunError(why)
    folders = [RunFolder(Path(out_root) / safe_name(c.name)) for c in group]
    for c, f in zip(group, folders):
        if f.path.is_dir() and f.recorded_config() is None and any(f.path.iterdir()):  # not even under --force
            raise RunError(f"{f.path} holds files that no fdrl run wrote (or its config.json is damaged); "
                           "choose another name or --out, or move them")
        if (other := f.recorded_name()) not in (None, c.name) and not force:  # Run vs run on a case-folding disk
            raise RunError(f"{f.path} holds the run {other!r}, not {c.name!r} (this disk folds their names "
                           "together); choose another name, or --force overwrites it")
    return folders


def _check_unfinished(todo: list[tuple[Cell, RunFolder]], resume: bool) -> None:
    """Without --force, a folder is continued only as it was asked for, and never silently started over."""
    for c, f in todo:
        recorded = f.recorded_config()
        if recorded is not None and recorded != c.config.to_dict():
            raise RunError(f"{f.path} holds a run of another configuration; --force overwrites it, or choose "
                           "another output folder")
        if f.started() and not resume:
            raise RunError(f"{f.path} holds an unfinished run; pass --resume to continue it or --force to start over")
    if resume:
        _check_resumable([f for _, f in todo])


def plan_group(group: list[Cell], out_root: str | Path, *, force: bool = False, resume: bool = False,
               checkpoint_every: int = 0, console: Console | None = None, devices: int | None = None) -> Plan | None:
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
        _check_unfinished(todo, resume)

    config = todo[0][0].config
    batch = config.clients * sum(c.config.seeds for c, _ in todo)  # environments stepped together
    env = make_env(config.task, config.env, batch)  # raises TaskUnavailable before anything is written
    if len({c.config.env.obs_noise for c, _ in todo}) > 1:
        env = dataclasses.replace(env, noise_leaf=True)
    host = env.task.host
    if host and (checkpoint_every or resume):
        raise RunError(f"checkpoints: {config.task} is stepped on the host (gymnasium), whose environment state "
                       "cannot be saved; run it without --checkpoint-every/--resume")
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
    raise RunError(f"{', '.join(c.name for c, _ in plan.todo)}: the compiled round needs {need / 1e9:.1f} GB of "
                   f"device memory{per} ({plan.state_bytes / n / 1e9:.1f} GB of it round state for {runs} run(s) x "
                   f"{config.clients} clients), more than the {limit / 1e9:.1f} GB a device allows; run fewer "
                   "seeds or clients at once (--seeds, --clients), a smaller --td3.batch-size or "
                   "--td3.buffer-size, or shard the clients over more devices (--devices)")


def timed_compile(lowered) -> tuple[Any, float]:
    """(executable, seconds). XLA compiles outside the GIL, so a thread pool compiles groups in parallel."""
    t0 = time.perf_counter()
    return lowered.compile(), time.perf_counter() - t0


def _restore_newest_readable(plan: Plan, checkpoints: list[Checkpoints], seeds: list[int], steps: list[int],
                             names: str, console: Console) -> tuple[int, Any]:
    """(round, state) from the newest of `steps` whose checkpoints all read back. A damaged newest one (a
    disk fault, a copy cut short) falls back to the one kept before it, said in a line; none readable is
    an error that deletes nothing."""
    for step in steps:
        try:
            return step, restore_runs(plan, checkpoints, seeds, step)
        except Exception as err:  # orbax and tensorstore raise many types for a damaged folder
            why = str(err).split(" [tensorstore_spec")[0].split("\n")[0]
            why = why if len(why) <= 300 else why[:300] + " ..."
            console.print(f"[yellow]--resume: the checkpoint of {names} at round {step} cannot be read: "
                          f"{type(err).__name__}: {why}[/]", soft_wrap=True)
    raise RunError(f"--resume: no checkpoint of {names} can be read (rounds {', '.join(map(str, steps))}; "
                   "why is said above); --force starts over, deleting them")


def _initial_state(plan: Plan, checkpoints: list[Checkpoints], resume: bool, console: Console) -> tuple[int, Any]:
    """(first round to run, round state): with --resume, the newest round that every cell's checkpoints
    hold and that reads back; else a fresh initial state from round 0."""
    names = ", ".join(c.name for c, _ in plan.todo)
    if resume and checkpoints and all(ck.latest() is not None for ck in checkpoints):
        common = set.intersection(*(set(ck.manager.all_steps()) for ck in checkpoints))
        if not common:
            raise RunError(f"--resume: the checkpoints of {names} share no round")
        seeds = [c.config.seeds for c, _ in plan.todo]
        start, state = _restore_newest_readable(plan, checkpoints, seeds, sorted(common, reverse=True), names, console)
        console.print(f"resuming {names} at round {start + 1}")
        return start, state
    return 0, plan.program.init(*plan.program.init_args)


def restore_runs(plan: Plan, checkpoints: list[Checkpoints], seeds: list[int], step: int) -> Any:
    """The group's round state from its cells' checkpoints at `step`, each restored straight into its
    place (shapes and shardings from the program's `abstract`, no initial state built first) and joined leaf
    by leaf, each part's leaf freed as it is joined: the peak is one state and one leaf (building a state
    first, then restoring and joining beside it, held three)."""
    program = plan.program
    shardings = program.shardings if program.shardings is not None else jax.tree.map(lambda _: None, program.abstract)

    def cell_shape(n):
        return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct((n,) + a.shape[1:], a.dtype, sharding=s),
                            program.abstract, shardings)

    parts = [ck.restore(cell_shape(n), step)[1] for ck, n in zip(checkpoints, seeds)]
    if len(parts) == 1:
        return parts[0]
    treedef = jax.tree.structure(parts[0])
    leaves = [jax.tree.leaves(p) for p in parts]
    del parts
    joined = []
    for i in range(treedef.num_leaves):
        joined.append(jnp.concatenate([ls[i] for ls in leaves]))
        for ls in leaves:
            ls[i] = None
    state = jax.tree.unflatten(treedef, joined)
    return state if program.shardings is None else jax.device_put(state, program.shardings)


def run_group(group: list[Cell], out_root: str | Path, *, force: bool = False, resume: bool = False,
              checkpoint_every: int = 0, progress: bool = True, tensorboard: bool = False,
              console: Console | None = None, on_chunk: Callable[[int], None] | None = None,
              devices: int | None = None) -> list[dict]:
    """Run the cells of one group (see `group_cells`) batched; returns their summaries (finished cells'
    existing summaries included). `on_chunk(rounds_done)` is called as each chunk's results arrive; a
    KeyboardInterrupt raised there is handled as Ctrl-C is (tests use it to interrupt at a given round)."""
    _check_controls(force, resume, tensorboard)
    return _run_group(group, out_root, force=force, resume=resume, checkpoint_every=checkpoint_every,
                      progress=progress, tensorboard=tensorboard, console=console or Console(), on_chunk=on_chunk,
                      devices=devices)


def _run_group(group: list[Cell], out_root: str | Path, *, force: bool, resume: bool, checkpoint_every: int,
               progress: bool, tensorboard: bool, console: Console, on_chunk: Callable[[int], None] | None = None,
               plan: Plan | None = None, compiled: Future | None = None, devices: int | None = None) -> list[dict]:
    """`run_group` once its controls are checked. `plan`/`compiled`: the group's plan and a future of its
    `timed_compile`, when made ahead (run_cells)."""
    if plan is None:
        parts = plan_to_fit(group, out_root, console, force=force, resume=resume,
                            checkpoint_every=checkpoint_every, devices=devices)
        if len(parts) > 1:  # too large for the device together: each part on its own
            kw = dict(force=force, resume=resume, checkpoint_every=checkpoint_every, progress=progress,
                      tensorboard=tensorboard, console=console, on_chunk=on_chunk, devices=devices)
            return [s for part, p in parts for s in _run_group(part, out_root, plan=p, **kw)]
        plan = parts[0][1]
    if plan is None:
        return _summaries(group, out_root, {})
    _announce(plan, out_root, console)
    t_start = time.perf_counter()
    compiled, compile_s = compiled.result() if compiled is not None else timed_compile(lower_plan(plan))
    check_fits(plan, compiled)  # before any state is made or folder written to
    if force and not resume:  # started over: a later --resume must not find the old run's checkpoints
        _drop_checkpoints(plan.todo)
    # what is opened from here (checkpoint managers, logs, writers) is closed on leaving this block, whichever
    # step fails: a resume that cannot read, an initial state too large for the device, a full disk
    with contextlib.ExitStack() as opened:
        session = _start(plan, compiled, group, opened, bool(checkpoint_every or resume), resume, tensorboard,
                         console)
        _run_chunks(session, checkpoint_every, progress, on_chunk)
    return _finish(session, group, out_root, time.perf_counter() - t_start, compile_s)


def _summaries(group: list[Cell], out_root: str | Path, fresh: dict[str, dict]) -> list[dict]:
    """The group's summaries in its order: those just made, and the finished cells' from their folders."""
    return [fresh.get(c.name) or RunFolder(Path(out_root) / safe_name(c.name)).summary() for c in group]


def _announce(plan: Plan, out_root: str | Path, console: Console) -> None:
    config, seeds = plan.todo[0][0].config, sum(c.config.seeds for c, _ in plan.todo)
    console.print(f"[bold]{config.label}[/] on {config.task}: {config.clients} clients × {seeds} run(s) "
                  f"({', '.join(c.name for c, _ in plan.todo)}), {config.rounds} rounds × {local_steps(config)} "
                  f"steps → {out_root}")


def _drop_checkpoints(todo: list[tuple[Cell, RunFolder]]) -> None:
    if jax.process_index() == 0:
        for _, f in todo:
            shutil.rmtree(f.checkpoint_path, ignore_errors=True)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("fdrl: old checkpoints removed")


@dataclasses.dataclass
class _Session:
    """One group's run under way: the round state, records and checkpoints that its chunks advance."""

    plan: Plan
    compiled: Any
    state: Any
    start: int  # the first round this command runs (after a resume, the checkpoint's)
    records: list[CellRecord]
    checkpoints: list[Checkpoints]  # empty without --checkpoint-every or --resume, until a Ctrl-C
    open_checkpoints: Callable[[], list[Checkpoints]]
    console: Console
    last_saved: int
    steady_s: float = 0.0  # wall time of the chunks after the first (which may include a warm-up)
    steady_rounds: int = 0

    @property
    def config(self) -> Config:
        return self.plan.todo[0][0].config

    @property
    def seeds(self) -> list[int]:
        return [c.config.seeds for c, _ in self.plan.todo]

    @property
    def offsets(self) -> np.ndarray:  # cell j's runs are offsets[j]:offsets[j + 1] of the batched axis
        return np.cumsum([0] + self.seeds)

    @property
    def names(self) -> str:
        return ", ".join(c.name for c, _ in self.plan.todo)

    @property
    def steps_per_round(self) -> int:
        return local_steps(self.config) * self.config.clients * sum(self.seeds)

    def kept(self, what: str) -> str:  # which checkpoint an error leaves behind
        return f"last {what}: round {self.last_saved}" if self.checkpoints and self.last_saved else "no checkpoint kept"

    def cell_state(self, j: int) -> Any:  # cell j's runs (the whole tree, not a copy of it, for a group of one)
        offsets = self.offsets
        return self.state if len(self.plan.todo) == 1 else \
            jax.tree.map(lambda x: x[offsets[j]:offsets[j + 1]], self.state)


def _start(plan: Plan, compiled: Any, group: list[Cell], opened: contextlib.ExitStack, keep_checkpoints: bool,
           resume: bool, tensorboard: bool, console: Console) -> _Session:
    """Restore or make the round state; process 0 writes each cell's config.json and opens its records."""
    def open_checkpoints():  # entered one by one, so that those made before a failing one are closed too
        return [opened.enter_context(contextlib.closing(Checkpoints(f.checkpoint_path))) for _, f in plan.todo]

    checkpoints = open_checkpoints() if keep_checkpoints else []
    start, state = _initial_state(plan, checkpoints, resume, console)
    # run 0, client 0: sparsity and buffer size (gathered to every process when the clients are sharded)
    first = sharding.gather(lambda c: jax.tree.map(lambda x: x[0, 0], c), state.clients, plan.program.shardings)
    primary = jax.process_index() == 0  # multi-host: every process computes, process 0 alone writes files
    records = []
    for c, f in plan.todo:
        if primary:
            f.path.mkdir(parents=True, exist_ok=True)
            f.summary_path.unlink(missing_ok=True)  # a forced or resumed cell is unfinished until its new summary
            f.write_json("config.json", _meta(c, plan.program.strategy, first.agent, first.buffer, group, plan.program.env))
        records.append(opened.enter_context(CellRecord(f, c.config.seeds, start, primary, tensorboard)))
    console = console if primary else Console(quiet=True)
    return _Session(plan, compiled, state, start, records, checkpoints, open_checkpoints, console, start)


def _run_chunks(s: _Session, checkpoint_every: int, progress: bool, on_chunk: Callable[[int], None] | None) -> None:
    """Every chunk from the start: run it, record its rounds, save a checkpoint when due; a stop request
    (Ctrl-C, SIGTERM) is honoured after the chunk in flight is recorded and saved."""
    config = s.config
    chunk_rounds = min(config.chunk_rounds, config.rounds)
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} rounds"),
               TextColumn("{task.fields[speed]}"), TextColumn("return {task.fields[ret]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with stop_requests() as requested, \
            Progress(*columns, console=s.console, disable=not progress, transient=True) as bar:
        task = bar.add_task(config.label, total=config.rounds, completed=s.start, speed="", ret="")
        for chunk_start in range(s.start, config.rounds, chunk_rounds):
            n = min(chunk_rounds, config.rounds - chunk_start)
            interrupted = _one_chunk(s, chunk_start, n, chunk_rounds, on_chunk) or bool(requested)
            done = chunk_start + n
            speed = f"{s.steady_rounds * s.steps_per_round / s.steady_s:,.0f} env steps/s" if s.steady_s > 0 else ""
            ret = np.mean(s.records[0].per_round[-1])
            bar.update(task, completed=done, speed=speed, ret=f"{ret:.1f}")
            if not progress:
                s.console.print(f"round {done:4d}/{config.rounds}  return {ret:9.2f}  {speed}")
            _checkpoint(s, done, interrupted, checkpoint_every)
            if interrupted:
                raise Interrupted(f"interrupted after round {done}; checkpoint saved, continue with --resume"
                                  if s.checkpoints else f"interrupted after round {done}; the rounds so far are "
                                  f"in metrics.jsonl ({config.task} runs on the host: no checkpoint)",
                                  signal.SIGTERM if signal.SIGTERM in requested else signal.SIGINT)


def _one_chunk(s: _Session, chunk_start: int, n: int, chunk_rounds: int,
               on_chunk: Callable[[int], None] | None) -> bool:
    """Run one chunk (its `n` rounds) and record them; True when a Ctrl-C came while it ran."""
    t0, out, interrupted = time.perf_counter(), None, False
    oom = lambda: RunError(f"{s.names}: the device ran out of memory in round {chunk_start + 1} (another "
                           "process on it, or temporaries XLA did not count); the rounds before it are "
                           f"in metrics.jsonl ({s.kept('checkpoint')}); free the device or run fewer "
                           "seeds or clients at once")
    try:
        with on_out_of_memory(oom):
            out = s.compiled(s.state, chunk_start)
            metrics = jax.tree.map(np.asarray, out[1])  # synchronises with the device
        if on_chunk is not None:
            on_chunk(chunk_start + n)
    except KeyboardInterrupt:  # the chunk in flight finishes, then it is written and saved
        if out is None:
            raise
        metrics, interrupted = jax.tree.map(np.asarray, out[1]), True
    s.state = out[0]
    if chunk_start > s.start:
        s.steady_s, s.steady_rounds = s.steady_s + time.perf_counter() - t0, s.steady_rounds + chunk_rounds
    _record(s, metrics, chunk_start, n)
    return interrupted


def _record(s: _Session, metrics: dict, chunk_start: int, n: int) -> None:
    """Write the chunk's rounds of every cell, up to the first non-finite loss, which stops the group."""
    offsets, seeds = s.offsets, s.seeds
    bad = first_non_finite(jax.tree.map(lambda x: x[:, :n], metrics))
    n_ok = n if bad is None else bad[2]
    for j, record in enumerate(s.records):
        for i in range(n_ok):
            record.add([_round_record(metrics, offsets[j] + k, i, k, chunk_start + i) for k in range(seeds[j])])
        record.flush()
    if bad is not None:
        name, run, i, client = bad
        j = int(np.searchsorted(offsets, run, side="right") - 1)
        raise RunError(f"{s.plan.todo[j][0].name} seed {run - offsets[j]}: non-finite {name} at round "
                       f"{chunk_start + i + 1}, client {client}; run group stopped "
                       f"({s.kept('good checkpoint')})", code=3)


def _checkpoint(s: _Session, done: int, interrupted: bool, checkpoint_every: int) -> None:
    """Save every cell's state after round `done` when due: every `checkpoint_every` rounds, at the end,
    and on a stop request (Ctrl-C always saves, where the task's state can be saved)."""
    if interrupted and not s.checkpoints and not s.plan.program.env.task.host:
        s.checkpoints = s.open_checkpoints()
    if s.checkpoints and (interrupted or done - s.last_saved >= checkpoint_every or done == s.config.rounds):
        for j, ck in enumerate(s.checkpoints):
            ck.save(done, s.cell_state(j))
        s.last_saved = done


def _finish(s: _Session, group: list[Cell], out_root: str | Path, wall: float, compile_s: float) -> list[dict]:
    """Each cell's summary.json (written last: it marks the run finished) and its line on the console."""
    run_stats = {
        "wall_seconds": wall,
        "compile_seconds": compile_s,
        "rounds_per_second": s.steady_rounds / s.steady_s if s.steady_s > 0 else None,
        "client_updates_per_second": s.steady_rounds * s.steps_per_round / s.steady_s if s.steady_s > 0 else None,
        "batched_runs": sum(s.seeds),
        "devices": plan_devices(s.plan),  # that the clients were sharded over
        "resumed_at_round": s.start or None,
        "device": str(jax.devices()[0].device_kind),
    }
    fresh = {}
    for (c, f), record in zip(s.plan.todo, s.records):
        summary = fresh[c.name] = record.summary(c.config, run_stats)
        std = f" ± {summary['final_return_std']:.2f}" if c.config.seeds > 1 else ""
        s.console.print(f"[bold]{c.name}[/] final return (mean of the last {summary['final_window']} rounds): "
                        f"{summary['final_return_mean']:.2f}{std}   wall {wall:.1f} s (compile {compile_s:.1f} s) "
                        f"→ {f.path}")
    return _summaries(group, out_root, fresh)


def run_cells(cells: list[Cell], out_root: str | Path, compile_workers: int | None = None, *, force: bool = False,
              resume: bool = False, checkpoint_every: int = 0, progress: bool = True, tensorboard: bool = False,
              console: Console | None = None, devices: int | None = None) -> tuple[list[dict], list[RunError]]:
    """Every group in turn; a group that fails does not stop the others. Returns (summaries, errors).

    All groups are traced first and compiled ahead in a thread pool (`compile_workers`, default: the CPU
    count), so that a table of many programs compiles in parallel while the first groups already run."""
    _check_controls(force, resume, tensorboard)
    console = console or Console()
    kw = dict(force=force, resume=resume, checkpoint_every=checkpoint_every, progress=progress,
              tensorboard=tensorboard, console=console, devices=devices)
    summaries, errors = [], []
    planned = []
    for group in group_cells(cells):
        try:
            planned += plan_to_fit(group, out_root, console, force=force, resume=resume, devices=devices,
                                   checkpoint_every=checkpoint_every)
        except RunError as err:
            console.print(f"[red]error:[/] {err}")
            errors.append(err)
    to_compile = [p for _, p in planned if p is not None]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(len(to_compile), compile_workers or cores))
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {id(p): pool.submit(timed_compile, lower_plan(p)) for p in to_compile}  # traced here, in turn
        for group, plan in planned:
            if plan is None:  # every cell finished
                summaries += _summaries(group, out_root, {})
                continue
            try:
                summaries += _run_group(group, out_root, plan=plan, compiled=futures[id(plan)], **kw)
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
    finally:  # on Ctrl-C, compiles not started are dropped (those under way still finish before exit)
        pool.shutdown(wait=False, cancel_futures=True)
    return summaries, errors


def compile_groups(cells: list[Cell], devices: int | None = None,
                   console: Console | None = None) -> tuple[list[dict], list[RunError]]:
    """Compile each group's chunk program, one at a time, and report its compile time and device memory;
    nothing is run or written (`fdrl table/grid/run --compile-only`). A group that cannot be planned
    (e.g. a cell too large for the device) is reported and the others still compile."""
    import tempfile

    console = console or Console()
    rows, errors = [], []
    with tempfile.TemporaryDirectory() as scratch:  # plan_group checks folders; none exist here
        plans = []
        for g in group_cells(cells):
            try:
                plans += [p for _, p in plan_to_fit(g, scratch, console, force=True, devices=devices)]
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
        for plan in plans:
            group = plan.group
            t0 = time.perf_counter()
            lowered = lower_plan(plan)
            trace_s = time.perf_counter() - t0
            compiled, compile_s = timed_compile(lowered)
            nbytes = program_bytes(compiled)
            config = group[0].config
            row = {"task": config.task, "label": config.label, "cells": [c.name for c in group],
                   "runs": sum(c.config.seeds for c in group), "clients": config.clients, "trace_s": trace_s,
                   "compile_s": compile_s, "device_bytes": nbytes, "device": jax.devices()[0].device_kind}
            rows.append(row)
            mb = "?" if nbytes is None else f"{nbytes / 1e6:.1f} MB"
            console.print(f"{config.label:>12} {config.task:<14} {row['runs']} run(s) x {config.clients} clients: "
                          f"trace {trace_s:.1f} s, compile {compile_s:.1f} s, device memory {mb}", soft_wrap=True)
            try:
                check_fits(plan, compiled)
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
    return rows, errors


def _check_named_run(root: Path, name: str | None) -> None:
    """--resume of `fdrl run` continues a run that exists: a mistyped name must not start a new one."""
    if name is None:
        raise RunError("--resume needs --name, the run folder to continue")
    if not (root / safe_name(name)).is_dir():
        runs = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        listed = f"; the runs there: {', '.join(runs[:10])}{' ...' if len(runs) > 10 else ''}" if runs else ""
        raise RunError(f"--resume: no run named {name!r} in {root}{listed}")


def _taken(folder: RunFolder, name: str, config: Config) -> bool:
    """The folder holds another run: another configuration, or another name that the disk folded into it."""
    return folder.path.exists() and (folder.recorded_config() != config.to_dict()
                                     or folder.recorded_name() not in (None, name))


def run(config: Config, out_root: str | Path = "runs", name: str | None = None, console: Console | None = None,
        progress: bool = True, **kw) -> dict:
    """Validate and run one configuration (all seeds batched) into `out_root/name`; returns its summary."""
    config = validate(config)
    if name is not None and (why := name_error(name)):
        raise RunError(why)
    if kw.get("resume") and not kw.get("force"):
        _check_named_run(Path(out_root), name)
    name = name or f"{time.strftime('%Y%m%d-%H%M%S')}-{config.label.lower()}-{config.task}"
    if not (kw.get("resume") or kw.get("force")):  # never overwrite another run: take the next free name
        root, i, base = Path(out_root), 1, name
        while _taken(RunFolder(root / safe_name(name)), name, config):
            name, i = f"{base}-{i}", i + 1
    return run_group([Cell(name, config)], out_root, console=console, progress=progress, **kw)[0]
