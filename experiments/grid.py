"""Custom grids from a TOML file: a base configuration and axes whose cartesian product gives the cells.

    name = "noise-sweep"            # optional: prefix of the cell names
    [base]                          # any Config field; sub-configs as tables or dotted keys
    task = "pendulum"
    seeds = 5
    rounds = 40
    [base.td3]
    hidden = 128
    [grid]                          # each axis a list; dotted names reach into sub-configs
    method = ["QAvg", "Ours+QAvg"]
    "env.obs_noise" = [0.0, 1.0, 3.0]

Every field is checked (unknown names, wrong types, values out of range) before anything runs; cells that
differ only in seed, seeds or env.obs_noise run batched as one compiled program.
"""
from __future__ import annotations

import dataclasses
import itertools
import tomllib
import typing
from pathlib import Path
from typing import Any

from fdrl_jax.flags import base_type
from experiments.cells import Cell, CellSpec
from fdrl_jax.config import Config, ConfigError, validate


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _coerce(value: Any, tp: Any, name: str) -> Any:
    base, optional = base_type(tp)
    if value is None and optional:
        return None
    if base is bool:
        ok = isinstance(value, bool)
    elif base is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif base is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, base)
    if not ok:
        raise ConfigError(name, f"got {value!r}; expected {base.__name__}{' or none' if optional else ''}")
    return value


def set_field(config: Any, dotted: str, value: Any, prefix: str = "") -> Any:
    """`config` with the (dotted) field set, type-checked; unknown names are errors."""
    head, _, rest = dotted.partition(".")
    types_ = _field_types(type(config))
    full = prefix + head
    if head not in types_:
        raise ConfigError(full, f"unknown field; allowed: {', '.join(sorted(types_))}")
    current = getattr(config, head)
    if dataclasses.is_dataclass(current):
        if rest:
            return dataclasses.replace(config, **{head: set_field(current, rest, value, full + ".")})
        if not isinstance(value, dict):
            raise ConfigError(full, f"got {value!r}; expected a table of {type(current).__name__} fields")
        for k, v in value.items():
            current = set_field(current, k, v, full + ".")
        return dataclasses.replace(config, **{head: current})
    if rest:
        raise ConfigError(full, f"is not a table; got sub-field {rest!r}")
    return dataclasses.replace(config, **{head: _coerce(value, types_[head], full)})


def load_grid(path: str | Path) -> list[Cell]:
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as err:
        raise ConfigError("grid", f"cannot read {path}: {err.strerror}") from err
    except UnicodeDecodeError:
        raise ConfigError("grid", f"{path} is not UTF-8 text; a grid file is TOML") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError("grid", f"{path} is not valid TOML: {err}") from err
    unknown = set(doc) - {"name", "base", "grid"}
    if unknown:
        raise ConfigError(f"grid.{sorted(unknown)[0]}", "unknown top-level key; allowed: name, base, grid")
    for key, kind in (("base", dict), ("grid", dict), ("name", str)):
        if key in doc and not isinstance(doc[key], kind):
            what = "a table ([" + key + "])" if kind is dict else "a string"
            raise ConfigError(key, f"got {doc[key]!r}; expected {what}")
    base = Config()
    for key, value in doc.get("base", {}).items():
        base = set_field(base, key, value)
    axes = doc.get("grid", {})
    for key, values in axes.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid.{key}", f"got {values!r}; expected a non-empty list of values")
    prefix = doc.get("name", path.stem)
    cells, names = [], set()
    for combo in itertools.product(*axes.values()) if axes else [()]:
        config = base
        for key, value in zip(axes, combo):
            config = set_field(config, key, value)
        config = validate(config)
        varied = [(k, v) for k, v in zip(axes, combo) if k not in ("method", "task")]
        setting = ",".join(f"{k}={v}" for k, v in varied)
        name = "-".join([prefix, config.task, config.label.lower()] + [f"{k}{v}" for k, v in varied])
        if name in names:
            raise ConfigError("grid", f"two cells would share the folder {name!r}; make the axes distinct")
        names.add(name)
        row = config.label + (f" ({setting})" if setting else "")
        cells.append(Cell(name, config, CellSpec(None, row, config.task, setting, index=len(cells))))
    return cells
