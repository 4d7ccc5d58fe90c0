"""`fdrl bench`: client-updates per second of the learner, compile time and memory per client.

A *client-update* is what one local step of a round does: one env step (physics, noise, auto-reset)
plus one full gradient update (critics, and every `policy_delay` steps the actor, the AM meta-gradient
and the ST topology schedule). What is timed is the clients' local phase of a round: `steps` local steps
of every client of every run, vmapped and scanned in one jitted call, started past the warm-up so that
every step learns. Aggregation and evaluation are left out (they run once per round, not per step).

Timing: compile (`lower + compile`) is reported apart; one warm-up call; then `repeats` calls, each
synchronised with `block_until_ready`; the median and the spread ((max - min) / median) are reported.
Memory: bytes per client of the replay buffer, the parameters (masks included) and the optimizer states,
from the state pytree; peak device memory where the backend reports it (GPUs).
"""
from __future__ import annotations

import dataclasses

import time

import jax
import jax.numpy as jnp

import envs
from fdrl_jax import sharding
from fdrl_jax.communication import tree_bytes
from fdrl_jax.config import Config, ConfigError, validate
from fdrl_jax.program import make_program
from experiments.device_memory import on_out_of_memory, over_device_limit
from experiments.roofline import roofline, update_cost
from experiments.run_folder import write_json
from experiments.timing import median_spread, timed_calls


def client_bytes(client) -> dict[str, int]:
    """Bytes of one client (leaves without the runs/clients axes)."""
    agent = client.agent
    nets = [n for n in (agent.actor, agent.critic, agent.aux) if n is not None]
    return {
        "buffer": tree_bytes(client.buffer.data),
        "params": sum(tree_bytes(n.variables) for n in nets) + tree_bytes((agent.actor_target, agent.critic_target)),
        "optimizer": sum(tree_bytes(n.opt_state) for n in nets),
    }


class DoesNotFit(Exception):
    """A client count too large for the device; `fdrl bench` reports it and goes on."""


def bench_updates(config: Config, clients: int, seeds: int = 1, steps: int = 100, repeats: int = 5,
                  devices: int | None = None) -> dict:
    """`devices`: time the sharded code path, clients split over that many devices (fdrl_jax.sharding)."""
    config = validate(config.replace(clients=clients, seeds=seeds, rounds=1, local_steps=steps))
    backend = envs.resolve_backend(config.task, config.env.backend, clients * seeds)
    env = envs.make_env(config.task, dataclasses.replace(config.env, backend=backend))
    keys = jax.random.split(jax.random.key(config.seed), seeds)
    mesh = None
    if devices is not None:
        mesh = sharding.client_mesh(devices)
        sharding.check_clients(clients, mesh)
    program = make_program(config, env, mesh=mesh, keys=keys)
    warmup = jnp.int32(config.td3.warmup_steps)

    def local(clients_state):
        out, metrics = program.local(clients_state, warmup)
        return out, metrics["critic_loss"]

    abstract = program.abstract.clients  # compiled, and checked to fit, before any state is made
    split = None if mesh is None else program.shardings.clients
    jitted = jax.jit(local, donate_argnums=0) if mesh is None else jax.jit(
        local, donate_argnums=0, in_shardings=(split,), out_shardings=(split, sharding.client_sharding(mesh)))
    init = lambda keys: program.init(keys).clients
    t0 = time.perf_counter()
    compiled = jitted.lower(abstract).compile()
    compile_s = time.perf_counter() - t0
    if (over := over_device_limit(compiled)) is not None:
        need, limit = over
        raise DoesNotFit(f"needs {need / 1e9:.1f} GB of device memory, {limit / 1e9:.1f} GB allowed")
    with on_out_of_memory(lambda: DoesNotFit("ran out of device memory making its state")):
        state = init(keys)
    loss = None

    def call():  # the donated state is threaded from call to call
        nonlocal state, loss
        state, loss = compiled(state)
        return loss

    with on_out_of_memory(lambda: DoesNotFit("ran out of device memory while running")):
        median, spread = median_spread(timed_calls(call, repeats))
    updates = clients * seeds * steps
    stats = jax.devices()[0].memory_stats() or {}
    per_client = client_bytes(jax.tree.map(lambda x: x[0, 0], state))
    return {
        "task": config.task, "label": config.label, "clients": clients, "seeds": seeds, "steps": steps,
        "devices": devices, "backend": backend if config.task in envs.MUJOCO_TASKS else None,
        "hidden": config.td3.hidden, "batch_size": config.td3.batch_size,
        "compile_s": compile_s, "median_s": median, "spread": spread,
        "client_updates_per_s": updates / median,
        "bytes_per_client": per_client, "peak_device_bytes": stats.get("peak_bytes_in_use"),
        "device": jax.devices()[0].device_kind, "jax": jax.__version__,
        "finite": bool(jnp.all(jnp.isfinite(loss))),
    }


def _with_model(row: dict, cost: dict) -> dict:
    """The row with the FLOP/byte model of one client update and its place under the card's roofline."""
    row = {**row, "flops_per_update": cost["flops"], "bytes_per_update": cost["bytes"]}
    bound = roofline(cost, row["device"])
    if bound is not None:
        row["roofline"] = bound
        row["roofline_fraction"] = row["client_updates_per_s"] / bound["bound_updates_per_s"]
    return row


def main_bench(config: Config, clients: list[int], seeds: list[int], steps: int, repeats: int, plain: bool,
               out: str | None, peer: int = 0, peer_steps: int = 1000, devices: list[int] | None = None,
               pieces: list[int] | None = None, backends: list[str] | None = None) -> list[dict]:
    """Every (K, seeds) of `config` on each of `backends` (the MuJoCo tasks' physics engines; default: the
    config's), plain TD3 beside it (`plain`), and stable-baselines3's TD3 with `peer`
    agents timed one after another (0: no peer); `pieces`: the client counts at which each piece of
    `config`'s update is also timed alone (experiments/bench_pieces.py). Rows go to `out` as they come; a
    table is printed last."""
    from rich.console import Console

    _check_bench_args(clients, devices, pieces)
    console = Console(width=160)
    engines = backends if backends and config.task in envs.MUJOCO_TASKS else [config.env.backend]
    labels = [v.replace(env=dataclasses.replace(v.env, backend=b)) for b in engines
              for v in [config] + ([config.replace(st=False, am=False)] if plain else [])]
    rows: list[dict] = []
    peer_row = _bench_peer(config, peer, peer_steps, console) if peer else None
    if peer_row is not None:
        rows.append(peer_row)
    costs: dict = {}  # per label: the model is compiled once, not per client count
    too_large: dict = {}  # per label: the smallest (K, seeds) that did not fit; larger ones are not tried
    for k in clients:
        for s in seeds:
            for c in labels:
                if any(k >= k0 and s >= s0 for k0, s0 in too_large.get(c.label, [])):
                    continue
                try:
                    row = bench_updates(c, k, s, steps, repeats)
                except DoesNotFit as err:
                    too_large.setdefault(c.label, []).append((k, s))
                    console.print(f"{c.label:>12} {c.task} K={k:<5d} seeds={s:<3d} does not fit the device: {err}")
                    rows.append({"task": c.task, "label": c.label, "clients": k, "seeds": s, "fits": False,
                                 "reason": str(err), "device": jax.devices()[0].device_kind})
                    continue
                if peer_row is not None:
                    row["x_sb3"] = row["client_updates_per_s"] / peer_row["client_updates_per_s"]
                rows.append(row)
                _print_row(row, k, s, console)
                if out:  # the rate is kept before the cost model compiles (tens of seconds on a GPU)
                    write_json(out, rows)
                rows += [_bench_sharded(c, k, s, steps, repeats, d, row, console) for d in devices or []]
                if c.label not in costs:
                    costs[c.label] = update_cost(c, envs.make_env(c.task, c.env))
                row.update(_with_model(row, costs[c.label]))
                if k in (pieces or []) and c is labels[0] and s == seeds[0]:
                    from experiments.bench_pieces import profile_pieces, profile_table

                    row["profile"] = profile_pieces(c, envs.make_env(c.task, c.env), k, cost=costs[c.label])
                    console.print(profile_table(row["profile"], row["median_s"] / steps))
                if out:
                    write_json(out, rows)
            for b in engines if plain else []:
                _plain_ratio(rows, k, s, b, console)
    if out:
        write_json(out, rows)
    console.print(summary_table(rows))
    return rows


def _check_bench_args(clients: list[int], devices: list[int] | None, pieces: list[int] | None) -> None:
    """Before anything is timed: a bad --devices or --pieces fails in a line."""
    for d in devices or []:
        mesh = sharding.client_mesh(d)
        for k in clients:
            sharding.check_clients(k, mesh)
    missing = [k for k in pieces or [] if k not in clients]
    if missing:
        raise ConfigError("pieces", f"got {missing[0]}; each must be one of the client counts timed "
                          f"({', '.join(map(str, clients))})")


def _bench_peer(config: Config, peer: int, peer_steps: int, console) -> dict:
    from experiments.bench_sb3 import bench_sb3

    row = bench_sb3(config.task, agents=peer, steps=peer_steps, hidden=config.td3.hidden,
                    batch_size=config.td3.batch_size)
    console.print(f"{'SB3 TD3':>12} {config.task} {peer} agents one after another: "
                  f"{row['client_updates_per_s']:,.0f} updates/s on {row['device']} "
                  f"(torch {row['torch']}); K sequential agents run at this rate for every K")
    return row


def _print_row(row: dict, k: int, s: int, console) -> None:
    mem = row["bytes_per_client"]
    on = f" on {row['backend']}" if row["backend"] else ""
    console.print(f"{row['label']:>12} {row['task']}{on} K={k:<5d} seeds={s:<3d} "
                  f"{row['client_updates_per_s']:12,.0f} client-updates/s (spread {row['spread']:.1%})  "
                  f"compile {row['compile_s']:.1f} s  per client: buffer {mem['buffer'] / 1e6:.1f} MB, "
                  f"params {mem['params'] / 1e6:.2f} MB, optimizer {mem['optimizer'] / 1e6:.2f} MB")


def _bench_sharded(c: Config, k: int, s: int, steps: int, repeats: int, d: int, row: dict, console) -> dict:
    """The sharded code path over `d` devices, beside the unsharded `row`."""
    shard_row = bench_updates(c, k, s, steps, repeats, devices=d)
    shard_row["x_unsharded_time"] = row["client_updates_per_s"] / shard_row["client_updates_per_s"]
    console.print(f"{c.label:>12} {c.task} K={k} sharded over {d} device(s): "
                  f"{shard_row['client_updates_per_s']:,.0f} client-updates/s, "
                  f"{shard_row['x_unsharded_time']:.3f}x the unsharded time")
    return shard_row


def _plain_ratio(rows: list[dict], k: int, s: int, backend: str, console) -> None:
    """ST + AM's cost: the full update's time per update over plain TD3's, on one engine."""
    pair = [r for r in rows if r.get("clients") == k and r.get("seeds") == s and "devices" in r
            and r["devices"] is None and r["backend"] in (backend, None)]
    if len(pair) == 2:
        full, base = pair
        full["x_plain_time"] = base["client_updates_per_s"] / full["client_updates_per_s"]
        console.print(f"   ST + AM cost: {full['x_plain_time']:.2f}x plain TD3's time per update")


def summary_table(rows: list[dict]):
    from rich.table import Table

    learner = [r for r in rows if "clients" in r and r.get("devices") is None and r.get("fits", True)]
    device = learner[0]["device"] if learner else ""
    table = Table(title=f"client-updates/s on {device} (jax {jax.__version__})")
    for col in ("method", "task", "physics", "K", "seeds", "updates/s", "spread", "x plain time", "x SB3", "GFLOP/update",
                "MB/update", "% roofline", "compile s"):
        table.add_column(col, justify="right")
    for r in learner:
        fraction = r.get("roofline_fraction")
        table.add_row(r["label"], r["task"], r.get("backend") or "", str(r["clients"]), str(r["seeds"]), f"{r['client_updates_per_s']:,.0f}",
                      f"{r['spread']:.1%}", f"{r['x_plain_time']:.2f}" if "x_plain_time" in r else "",
                      f"{r['x_sb3']:.0f}" if "x_sb3" in r else "", f"{r['flops_per_update'] / 1e9:.3f}",
                      f"{r['bytes_per_update'] / 1e6:.1f}", f"{100 * fraction:.1f}" if fraction is not None else "",
                      f"{r['compile_s']:.1f}")
    return table
