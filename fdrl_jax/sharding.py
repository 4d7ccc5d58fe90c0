"""Clients sharded over devices: a one-axis `Mesh` ("clients") over every device of every process, and the
`NamedSharding`s that put each client's state on one device (docs/design.md §3: SPMD, no home-made transport).

The round function is unchanged: it is jitted with these shardings on its input and output, and XLA's
sharding propagation turns the clients-axis reductions of aggregation into all-reduces over the mesh
(top-k pruning then runs on the replicated aggregate, the same on every device). Metrics come back
replicated, so every process can read them; only process 0 writes files.

The clients must split evenly: K % devices == 0 (checked before tracing, with a message that names
both; the runner's default picks the most devices that divide K). Padding with idle clients would change
every mean over clients.
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

CLIENTS = "clients"  # the clients' axis: the device mesh's, and the axis_name of their vmap


class ShardingError(ValueError):
    """A configuration that cannot be laid out on the devices (e.g. clients % devices != 0)."""


def client_mesh(devices: int | None = None) -> Mesh:
    """A mesh over the first `devices` global devices (all of them by default), one axis "clients"."""
    every = jax.devices()
    n = len(every) if devices is None else devices
    if not 1 <= n <= len(every):
        raise ShardingError(f"devices: got {n}; this job sees {len(every)} device(s) "
                            f"({jax.process_count()} process(es))")
    return Mesh(np.array(every[:n]), (CLIENTS,))


def check_clients(clients: int, mesh: Mesh) -> None:
    n = mesh.shape[CLIENTS]
    if clients % n:
        raise ShardingError(f"clients: got {clients}, which does not divide over {n} devices; use a multiple "
                            f"of {n} or --devices with a divisor of {clients}")


def client_sharding(mesh: Mesh, runs_axis: bool = True) -> NamedSharding:
    """An array's clients axis split over the mesh: axis 1 under a leading runs axis, else axis 0."""
    return NamedSharding(mesh, P(None, CLIENTS) if runs_axis else P(CLIENTS))


def fed_shardings(state: Any, mesh: Mesh, runs_axis: bool = True) -> Any:
    """Shardings for a FedState (or its abstract shape): clients leaves split on the clients axis;
    server and keys replicated."""
    split, whole = client_sharding(mesh, runs_axis), NamedSharding(mesh, P())
    return type(state)(
        clients=jax.tree.map(lambda _: split, state.clients),
        server=jax.tree.map(lambda _: whole, state.server),
        key=whole,
    )


def jit_sharded(chunk_fn, init_fn, init_args: tuple, mesh: Mesh | None):
    """(chunk, init, shardings): `chunk(states, start_round)` and `init(*init_args)` jitted with the runs'
    states split over the mesh's clients axis (metrics replicated); plain jits when `mesh` is None."""
    if mesh is None:
        return jax.jit(chunk_fn, donate_argnums=0), jax.jit(init_fn), None
    shardings = fed_shardings(jax.eval_shape(init_fn, *init_args), mesh)
    whole = NamedSharding(mesh, P())
    chunk = jax.jit(chunk_fn, donate_argnums=0, in_shardings=(shardings, whole), out_shardings=(shardings, whole))
    return chunk, jax.jit(init_fn, out_shardings=shardings), shardings


def gather(fn, tree: Any, shardings: Any) -> Any:
    """`fn(tree)` with its result replicated on every device, so that every process can read it."""
    if shardings is None:
        return fn(tree)
    mesh = jax.tree.leaves(shardings)[0].mesh
    return jax.jit(fn, out_shardings=NamedSharding(mesh, P()))(tree)
