"""The paper's Tables 1-5 as lists of cells, with the paper's numbers beside them.

Every cell is one configuration with 5 seeds at the paper's communication period and the task's default
round count. `scale` shortens a table for a quick look: rounds and warm-up are multiplied by it (at least
2 rounds and 1 warm-up step); the communication period stays the paper's.
"""
from __future__ import annotations

import csv
import dataclasses
import fnmatch
from pathlib import Path

from experiments.cells import Cell, CellSpec
from fdrl_jax.config import Config, ConfigError, local_steps, validate

PAPER_CSV = Path(__file__).with_name("paper_results.csv")
MUJOCO = ("halfcheetah", "hopper", "walker2d", "ant", "humanoid")
LONG_ROUND = 1000  # local steps from which a table's cell runs one round per jitted call
WARMUP_SHARE = 10  # a shortened run keeps its whole warm-up while that is at most 1/WARMUP_SHARE of its steps
GYM = ("cartpole", "pendulum", "bipedalwalkerhardcore", "lunarlander")
TITLES = {
    1: "Table 1: MuJoCo tasks under observation noise psi in {0, 1, 3}",
    2: "Table 2: Gym tasks",
    3: "Table 3: ablation of ST and AM",
    4: "Table 4: sparsity 50/70/90%",
    5: "Table 5: 5/10/15 clients",
}


def paper_results() -> dict[tuple[int, str, str, str], tuple[float, float]]:
    with PAPER_CSV.open() as f:
        return {(int(r["table"]), r["task"], r["label"], r["setting"]): (float(r["mean"]), float(r["std"]))
                for r in csv.DictReader(f)}


def _settings(table: int) -> list[tuple[str, list[str], list[str]]]:
    """(setting, tasks, labels) blocks of a table."""
    ours = lambda *methods: [p + m for m in methods for p in ("", "Ours+")]
    if table == 1:
        return [(f"obs_noise={psi}", list(MUJOCO), ours("QAvg", "FRL", "AFedPG")) for psi in (0, 1, 3)]
    if table == 2:
        return [("", list(GYM), ours("SCCD", "FRD", "FedKL"))]
    if table == 3:
        return [("", ["cartpole", "pendulum"], [p + m for m in ("SCCD", "FedKL") for p in ("ST+", "AM+", "Ours+")])]
    if table == 4:
        return [(f"sparsity={s}", ["cartpole", "pendulum"], ["Ours+SCCD", "Ours+FedKL"]) for s in (0.5, 0.7, 0.9)]
    if table == 5:
        return [(f"clients={k}", ["cartpole", "pendulum"], ours("SCCD", "FedKL")) for k in (5, 10, 15)]
    raise ConfigError("table", f"got {table}; allowed: 1, 2, 3, 4, 5")


def apply_setting(config: Config, setting: str) -> Config:
    if not setting:
        return config
    name, value = setting.split("=")
    if name == "obs_noise":
        return config.replace(env=dataclasses.replace(config.env, obs_noise=float(value)))
    if name == "sparsity":
        return config.replace(sparse=dataclasses.replace(config.sparse, sparsity=float(value)))
    return config.replace(clients=int(value))


def scaled(config: Config, scale: float) -> Config:
    """Rounds times `scale` (validated config in, validated config out). The warm-up is TD3's own setting,
    not a share of the budget: it stays whole while it fits in a tenth of the shortened run (MuJoCo's
    10,000 steps of a 20-round run) and shrinks only past that, never below its share times `scale`
    (Pendulum's 1,000 of 6,000 steps, which would otherwise fill a run cut to 1,200)."""
    if scale == 1:
        return config
    rounds = max(2, round(config.rounds * scale))
    warmup = config.td3.warmup_steps
    cap = rounds * local_steps(config) // WARMUP_SHARE
    warmup = max(1, round(warmup * scale), min(warmup, cap))
    return validate(config.replace(rounds=rounds, td3=dataclasses.replace(config.td3, warmup_steps=warmup)))


def _one_round_a_call(config: Config) -> Config:
    """A round per jitted call where a round is long (MuJoCo's 10,000 steps): a stop request (a scheduler's
    SIGTERM) waits for the call in flight, and progress and checkpoints come per call, while the call's
    own overhead is nothing beside a round that long."""
    return config.replace(chunk_rounds=1) if local_steps(config) >= LONG_ROUND else config


def cell_name(table: int | None, task: str, label: str, setting: str) -> str:
    parts = ([f"t{table}"] if table else []) + [task, label.lower()] + ([setting.replace("=", "")] if setting else [])
    return "-".join(parts)


def matches(name: str, only: list[str] | None) -> bool:
    """`only`: comma-given glob patterns; a pattern without wildcards matches as a substring."""
    if not only:
        return True
    return any(fnmatch.fnmatch(name, p if any(ch in p for ch in "*?[") else f"*{p}*") for p in only)


def table_cells(table: int, base: Config | None = None, scale: float = 1.0, seeds: int = 5,
                only: list[str] | None = None):
    """The cells of a paper table (optionally only those matching `only`)."""
    _check_scale(scale)
    base = base or Config()
    paper = paper_results()
    out = []
    for setting, tasks, labels in _settings(table):
        for task in tasks:
            for label in labels:
                name = cell_name(table, task, label, setting)
                if not matches(name, only):
                    continue
                config = apply_setting(base.replace(task=task, method=label, seeds=seeds, rounds=None, st=None, am=None),
                                       setting)
                config = _one_round_a_call(scaled(validate(config), scale))
                spec = CellSpec(table, f"{label} ({setting})" if setting else label, task, setting,
                                paper.get((table, task, label, setting)), index=len(out))
                out.append(Cell(name, config, spec))
    if not out:
        raise ConfigError("only", f"no cell of table {table} matches {','.join(only or [])!r}; cells are named like "
                          f"{cell_name(table, *_example(table))}")
    return out


def _example(table: int) -> tuple[str, str, str]:
    setting, tasks, labels = _settings(table)[0]
    return tasks[0], labels[0], setting


def _check_scale(scale: float) -> None:
    if not 0 < scale <= 1:
        raise ConfigError("scale", f"got {scale}; must be in (0, 1]")
