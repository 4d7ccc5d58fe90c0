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

import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from fdrl_jax.communication import tree_bytes
from fdrl_jax.config import Config, validate
from fdrl_jax.replay import replay_bytes
from fdrl_jax.round import make_federation
from fdrl_jax.strategies import make_strategy


def client_bytes(client) -> dict[str, int]:
    """Bytes of one client (leaves without the runs/clients axes)."""
    agent = client.agent
    nets = [n for n in (agent.actor, agent.critic, agent.aux) if n is not None]
    return {
        "buffer": replay_bytes(client.buffer),
        "params": sum(tree_bytes(n.variables) for n in nets) + tree_bytes((agent.actor_target, agent.critic_target)),
        "optimizer": sum(tree_bytes(n.opt_state) for n in nets),
    }


def bench_updates(config: Config, clients: int, seeds: int = 1, steps: int = 100, repeats: int = 5) -> dict:
    config = validate(config.replace(clients=clients, seeds=seeds, rounds=1, local_steps=steps))
    env = envs.make_env(config.task, config.env)
    fed = make_federation(config, env, make_strategy(config, env))
    warmup = config.td3.warmup_steps

    def local(clients_state):
        run = lambda c: jax.vmap(fed.client.local_phase, in_axes=(0, None))(c, jnp.int32(warmup))
        out, metrics = jax.vmap(run)(clients_state)
        return out, metrics["critic_loss"]

    state = jax.jit(jax.vmap(fed.init))(jax.random.split(jax.random.key(config.seed), seeds)).clients
    t0 = time.perf_counter()
    compiled = jax.jit(local, donate_argnums=0).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, loss = compiled(state)
    jax.block_until_ready(loss)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, loss = compiled(state)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    updates = clients * seeds * steps
    stats = jax.devices()[0].memory_stats() or {}
    per_client = client_bytes(jax.tree.map(lambda x: x[0, 0], state))
    return {
        "task": config.task, "label": config.label, "clients": clients, "seeds": seeds, "steps": steps,
        "hidden": config.td3.hidden, "batch_size": config.td3.batch_size,
        "compile_s": compile_s, "median_s": median, "spread": (max(times) - min(times)) / median,
        "client_updates_per_s": updates / median,
        "bytes_per_client": per_client, "peak_device_bytes": stats.get("peak_bytes_in_use"),
        "device": jax.devices()[0].device_kind, "jax": jax.__version__,
        "finite": bool(jnp.all(jnp.isfinite(loss))),
    }


def main_bench(config: Config, clients: list[int], seeds: list[int], steps: int, repeats: int, plain: bool,
               out: str | None) -> list[dict]:
    from rich.console import Console

    console = Console()
    labels = [config] + ([config.replace(st=False, am=False)] if plain else [])
    rows = []
    for k in clients:
        for s in seeds:
            for c in labels:
                row = bench_updates(c, k, s, steps, repeats)
                rows.append(row)
                mem = row["bytes_per_client"]
                console.print(f"{row['label']:>12} {row['task']} K={k:<5d} seeds={s:<3d} "
                              f"{row['client_updates_per_s']:12,.0f} client-updates/s (spread {row['spread']:.1%})  "
                              f"compile {row['compile_s']:.1f} s  per client: buffer {mem['buffer'] / 1e6:.1f} MB, "
                              f"params {mem['params'] / 1e6:.2f} MB, optimizer {mem['optimizer'] / 1e6:.2f} MB")
                if out:
                    Path(out).write_text(json.dumps(rows, indent=2))
            if plain:
                full, base = rows[-2], rows[-1]
                console.print(f"   ST + AM cost: {base['client_updates_per_s'] / full['client_updates_per_s']:.2f}x "
                              "plain TD3's time per update")
    return rows
