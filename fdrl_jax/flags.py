"""Command-line flags generated from the config dataclasses, with one-line errors: the flags of `fdrl run`
(experiments.cli) and of a Flower run's `flags` (fdrl_jax.flower), which both parse a Config with them.

Nested sections become dotted flags (`--td3.batch-size`, `--sparse.sparsity`); booleans get
`--x/--no-x`; `T | None` fields accept `none`. Every error is a single line naming the flag and what
is allowed, and exits with status 2 (tyro's boxed, multi-line errors do not meet that promise).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from typing import Any


class OneLineParser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)  # no flag is taken for another it begins (--task for --tasks)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # noqa: D401 - argparse's hook
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def base_type(tp: Any) -> tuple[type, bool]:
    """(the scalar type, whether None is allowed)."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0], True
    return tp, False


def _converter(tp: type, optional: bool, flag: str):
    def convert(text: str):
        if optional and text.lower() == "none":
            return None
        try:
            return tp(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if tp is int else 'a number' if tp is float else tp.__name__}, got {text!r}") from None

    convert.__name__ = tp.__name__
    return convert


def add_dataclass_flags(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        dest = prefix + f.name
        if dataclasses.is_dataclass(tp):
            add_dataclass_flags(parser, tp, dest + ".")
            continue
        names = {f"--{dest}", f"--{dest.replace('_', '-')}"}
        base, optional = base_type(tp)
        if base is bool:
            neg = {f"--{prefix}no-{f.name.replace('_', '-')}", f"--{prefix}no_{f.name}"}
            parser.add_argument(*sorted(names), dest=dest, action="store_true", default=argparse.SUPPRESS)
            parser.add_argument(*sorted(neg), dest=dest, action="store_false", default=argparse.SUPPRESS)
        else:
            parser.add_argument(
                *sorted(names), dest=dest, type=_converter(base, optional, dest), default=argparse.SUPPRESS,
                metavar=base.__name__.upper(), help=f"default: {f.default if f.default is not dataclasses.MISSING else '(section)'}",
            )


def build_dataclass(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    """Instantiate `cls` from parsed dotted values, defaults for the rest."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        dest = prefix + f.name
        if dataclasses.is_dataclass(hints[f.name]):
            kwargs[f.name] = build_dataclass(hints[f.name], values, dest + ".")
        elif dest in values:
            kwargs[f.name] = values[dest]
    return cls(**kwargs)


def parse_config(argv: list[str], prog: str = "flags") -> Any:
    """The validated Config of a run's config flags (those of `fdrl run` that say what to run, not how):
    one line and SystemExit(2) for an unknown flag or a value of the wrong type, ConfigError for a value
    outside what is allowed."""
    from fdrl_jax.config import Config, validate

    parser = OneLineParser(prog=prog)
    add_dataclass_flags(parser, Config)
    return validate(build_dataclass(Config, vars(parser.parse_args(argv))))
