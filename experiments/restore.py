"""A group's round state at its start: fresh, or restored from its cells' checkpoints (--resume), falling
back past a damaged checkpoint to the one kept before it."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from rich.console import Console

from envs.host import ReplayMismatch
from experiments.cells import RunError
from experiments.checkpoint import Checkpoints
from experiments.planning import Plan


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


def initial_state(plan: Plan, checkpoints: list[Checkpoints], resume: bool, console: Console) -> tuple[int, Any]:
    """(first round to run, round state): with --resume, the newest round that every cell's checkpoints
    hold and that reads back; else a fresh initial state from round 0."""
    names = plan.names
    if resume and checkpoints and all(ck.latest() is not None for ck in checkpoints):
        common = set.intersection(*(set(ck.manager.all_steps()) for ck in checkpoints))
        if not common:
            raise RunError(f"--resume: the checkpoints of {names} share no round")
        seeds = [c.config.seeds for c, _ in plan.todo]
        start, state = _restore_newest_readable(plan, checkpoints, seeds, sorted(common, reverse=True), names, console)
        try:  # a host task's environments made again, each episode replayed to where it was
            state = plan.program.env.reattach(state)
        except ReplayMismatch as err:
            raise RunError(f"--resume: {names} cannot continue exactly: {err}; --force starts over") from None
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
