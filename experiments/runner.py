"""The host loop of a run group: init, jitted chunks of rounds, logging, files. Side effects live here.

Seeds are the outer vmapped `runs` axis; each chunk of rounds is one jitted call compiled once.
Files (under the run folder): config.json (resolved config, strategy choices, versions, device,
sparsity), metrics.jsonl (one line per round and seed), summary.json.
"""
from __future__ import annotations

import json
import re
import platform
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

import fdrl_jax
from envs import make_env
from fdrl_jax import sparse
from fdrl_jax.config import Config, local_steps, validate
from fdrl_jax.replay import replay_bytes
from fdrl_jax.round import make_chunk_fn, make_federation
from fdrl_jax.strategies import make_strategy

FINAL_WINDOW = 10  # the paper's final return: mean over the last 10 rounds


def final_return(per_round: np.ndarray) -> np.ndarray:
    """(rounds, seeds) mean-over-clients returns -> (seeds,) final returns."""
    return per_round[-FINAL_WINDOW:].mean(axis=0)


def _unique_dir(root: Path, name: str) -> Path:
    path, i = root / name, 1
    while path.exists():
        path, i = root / f"{name}-{i}", i + 1
    return path


def _layer_sparsity(clients) -> dict[str, Any]:
    """Per-network, per-layer sparsity of run 0, client 0."""
    agent = jax.tree.map(lambda x: x[0, 0], clients.agent)
    out = {"actor": sparse.sparsity_report(agent.actor.masks), "critic": sparse.sparsity_report(agent.critic.masks)}
    if agent.aux is not None:
        out["aux"] = sparse.sparsity_report(agent.aux.masks)
    return out


def _round_record(metrics: dict, i: int, seed: int, round_index: int) -> dict:
    row: dict[str, Any] = {"round": round_index, "seed": seed}
    per_client = {k: np.asarray(v[seed, i]) for k, v in metrics.items()}
    row["eval_return"] = float(per_client["eval_return"].mean())
    row["eval_return_clients"] = [float(x) for x in per_client["eval_return"]]
    for name, v in per_client.items():
        if name == "eval_return" or name.endswith("_n"):
            continue
        n = per_client.get(name + "_n")
        if n is not None and n.sum() == 0:
            continue
        row[name] = float(v.mean())
    return row


def run(config: Config, out_root: str | Path = "runs", name: str | None = None, console: Console | None = None,
        progress: bool = True) -> dict:
    """Validate, run all seeds batched, write the run folder; returns the summary."""
    config = validate(config)
    console = console or Console()
    env = make_env(config.task, config.env)  # raises TaskUnavailable before anything is written
    strategy = make_strategy(config, env)
    fed = make_federation(config, env, strategy)
    chunk_rounds = min(config.chunk_rounds, config.rounds)
    chunk = jax.jit(
        make_chunk_fn(fed.round, chunk_rounds, config.rounds), donate_argnums=0
    )
    keys = jax.random.split(jax.random.key(config.seed), config.seeds)
    state = jax.jit(jax.vmap(fed.init))(keys)

    default_name = f"{time.strftime('%Y%m%d-%H%M%S')}-{config.label.lower()}-{config.task}"
    out = _unique_dir(Path(out_root), name or re.sub(r"[^A-Za-z0-9._+-]", "_", default_name))
    out.mkdir(parents=True)
    buffer_bytes = replay_bytes(jax.tree.map(lambda x: x[0, 0], state.clients.buffer))
    meta = {
        "config": config.to_dict(),
        "label": config.label,
        "local_steps": local_steps(config),
        "strategy": {"name": strategy.name, **strategy.doc},
        "aux_l1_reading": config.aux.l1 if config.am else None,
        "effective_sparsity": config.effective_sparsity,
        "sparsity": _layer_sparsity(state.clients),
        "replay_bytes_per_client": buffer_bytes,
        "versions": {"fdrl_jax": fdrl_jax.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
    }
    (out / "config.json").write_text(json.dumps(meta, indent=2))
    console.print(f"[bold]{config.label}[/] on {config.task}: {config.clients} clients × {config.seeds} seed(s), "
                  f"{config.rounds} rounds × {local_steps(config)} steps → {out}")
    total = meta["sparsity"]
    console.print("sparsity: " + ", ".join(f"{n} {r['total']:.1%}" for n, r in total.items()))

    per_round = []  # (seeds,) mean eval return per round
    t_start = time.perf_counter()
    compiled = chunk.lower(state, 0).compile()  # compiled once; every chunk reuses it
    compile_s = time.perf_counter() - t_start
    steady_s = 0.0  # wall time of the chunks after the first (no warm-up effects)
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} rounds"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with (out / "metrics.jsonl").open("w") as log, Progress(*columns, console=console, disable=not progress,
                                                             transient=True) as bar:
        task = bar.add_task("training", total=config.rounds)
        for start in range(0, config.rounds, chunk_rounds):
            t0 = time.perf_counter()
            state, metrics = compiled(state, start)
            metrics = jax.tree.map(np.asarray, metrics)  # synchronises with the device
            if start > 0:
                steady_s += time.perf_counter() - t0
            for i in range(min(chunk_rounds, config.rounds - start)):
                r = start + i
                rows = [_round_record(metrics, i, s, r) for s in range(config.seeds)]
                for row in rows:
                    log.write(json.dumps(row) + "\n")
                ret = np.array([row["eval_return"] for row in rows])
                per_round.append(ret)
                up = rows[0]["upload_bytes_sparse"] / 1e3
                critic = rows[0].get("critic_loss")
                critic = f"{critic:8.3f}" if critic is not None else " warm-up"
                console.print(f"round {r + 1:4d}/{config.rounds}  return {ret.mean():9.2f}"
                              + (f" ± {ret.std():.2f}" if config.seeds > 1 else "")
                              + f"  critic {critic}  upload {up:.1f} kB")
                bar.advance(task)
            log.flush()
    wall = time.perf_counter() - t_start
    finals = final_return(np.stack(per_round))
    last = rows[0]
    summary = {
        "label": config.label,
        "task": config.task,
        "final_return_mean": float(finals.mean()),
        "final_return_std": float(finals.std()),
        "final_return_seeds": [float(x) for x in finals],
        "wall_seconds": wall,
        "compile_seconds": compile_s,
        "rounds_per_second": (config.rounds - chunk_rounds) / steady_s if steady_s > 0 else None,
        "client_updates_per_second": ((config.rounds - chunk_rounds) * local_steps(config) * config.clients
                                      * config.seeds / steady_s) if steady_s > 0 else None,
        "device": meta["device"],
        "rounds": config.rounds,
        "upload_bytes_dense": last["upload_bytes_dense"],
        "upload_bytes_sparse": last["upload_bytes_sparse"],
        "download_bytes_dense": last["download_bytes_dense"],
        "download_bytes_sparse": last["download_bytes_sparse"],
        "run_dir": str(out),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    std = f" ± {summary['final_return_std']:.2f}" if config.seeds > 1 else ""
    speed = f"   {summary['rounds_per_second']:.2f} rounds/s" if summary["rounds_per_second"] else ""
    console.print(f"[bold]final return[/] (mean of the last {min(FINAL_WINDOW, config.rounds)} rounds): "
                  f"{summary['final_return_mean']:.2f}{std}   wall {wall:.1f} s (compile {compile_s:.1f} s){speed}"
                  f"   → {out}")
    return summary
