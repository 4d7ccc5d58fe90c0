"""What a run group writes of its rounds and its setting: one row per run and round for metrics.jsonl, the
first non-finite loss (which stops the group), and the meta that config.json holds beside the config."""
from __future__ import annotations

import platform
from typing import Any

import jax
import numpy as np

import fdrl_jax
from fdrl_jax import sparse
from fdrl_jax.communication import tree_bytes
from fdrl_jax.config import local_steps
from fdrl_jax.diagnostics import MAX_REDUCED
from experiments.cells import Cell, CellSpec


LOSS_NAMES = ("critic_loss", "actor_loss", "q", "aux_l1", "aux_l2")


def _layer_sparsity(agent) -> dict[str, Any]:
    out = {"actor": sparse.sparsity_report(agent.actor.masks), "critic": sparse.sparsity_report(agent.critic.masks)}
    if agent.aux is not None:
        out["aux"] = sparse.sparsity_report(agent.aux.masks)
    return out


def round_record(metrics: dict, run: int, i: int, seed: int, round_index: int) -> dict:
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


def run_meta(cell: Cell, strategy, agent, buffer, group: list[Cell], env) -> dict:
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
        "noise_leaf": env.noise_leaf,  # psi a leaf of the saved state: runs of several noise levels batched
        "simulator": env.task.name,  # with the physics engine that env.backend "auto" picked (e.g. hopper-mujoco)
        "versions": {"fdrl_jax": fdrl_jax.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
    }
