"""Command lines generated from the config dataclasses (no second copy of defaults)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from collections.abc import Callable
from typing import Any, NoReturn

from mjxpend.config import PRESETS, ConfigError, TrainConfig, preset_config

EXIT_USAGE = 2


ONE_LINE_CHARS = 400


def one_line(text: object, limit: int = ONE_LINE_CHARS) -> str:
    """``text`` as one line of at most ``limit`` characters: every run of whitespace
    (line breaks in an orbax error or in a value a user typed) becomes one space."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line and exit with code 2."""

    def error(self, message: str) -> NoReturn:
        """Print a one-line usage error and exit 2."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` to stderr (one line) and exit without a traceback."""
    print(f"error: {one_line(message)}", file=sys.stderr)
    raise SystemExit(code)


def flag(name: str) -> str:
    """Field name as users type it: ``num_envs`` -> ``--num-envs``."""
    return "--" + name.replace("_", "-")


def _parse_tuple(item: type, name: str) -> Callable[[str], tuple]:
    """The argparse type of a tuple field: comma-separated ``item`` values."""

    def parse(text: str) -> tuple:
        try:
            return tuple(item(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag(name)} expects comma-separated {item.__name__}s, got {text!r}"
            ) from None

    return parse


def _optional_float(text: str) -> float | None:
    if text.lower() in ("none", "paper", "default"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _add_fields(parser: argparse.ArgumentParser, cls: type, skip: frozenset[str]) -> None:
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        hint = hints[field.name]
        if dataclasses.is_dataclass(hint):
            _add_fields(parser, hint, skip)
            continue
        default = field.default if field.default is not dataclasses.MISSING else None
        text = field.metadata.get("help", "")
        kw: dict[str, Any] = {"dest": field.name, "default": argparse.SUPPRESS}
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        kw["help"] = f"{text} (default: {shown})".strip()
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is tuple:
            kw["type"] = _parse_tuple(typing.get_args(hint)[0], field.name)
            # As many names as the default has values: LO,HI for a range, A,B,C,D for (x,v,c,w).
            kw["metavar"] = field.metadata.get("metavar") or (
                "LO,HI" if len(default) == 2 else ",".join("ABCDEFGH"[: len(default)])
            )
        elif typing.get_origin(hint) in (typing.Union, __import__("types").UnionType):
            kw["type"] = _optional_float
        else:
            kw["type"] = hint
        parser.add_argument(flag(field.name), **kw)


PRESET_HELP = (
    "base settings the other flags override: default (a controller that balances; "
    "docs/learning.md) or paper (Table 2's eps/alpha minimums, one-step eq. 5, "
    "500-step episodes, one table, stop when solved) or randomized (--randomize with the "
    "best model-error recipe; docs/robustness.md) or one-env (the paper's criterion from "
    "one environment; docs/learning.md, 'One environment') (default: default)"
)


def build_parser(
    prog: str,
    description: str,
    skip: frozenset[str] = frozenset(),
    cls: type = TrainConfig,
    presets: tuple[str, ...] = PRESETS,
    preset_help: str = PRESET_HELP,
) -> Parser:
    """Parser with one flag per field of ``cls`` (``TrainConfig``, or ``ppoconfig.PPOConfig``)
    and of its nested ``EnvConfig``."""
    parser = Parser(prog=prog, description=description)
    parser.add_argument("--preset", choices=presets, default=argparse.SUPPRESS, help=preset_help)
    _add_fields(parser, cls, skip)
    return parser


def config_from_args(
    ns: argparse.Namespace,
    base: Any | None = None,
    presets: Callable[[str], Any] = preset_config,
) -> Any:
    """Overlay parsed flags on ``base`` (the ``--preset``'s config, by ``presets``); bad
    values -> ConfigError."""
    given = dict(vars(ns))
    name = given.pop("preset", "default")
    base = presets(name) if base is None else base
    env_names = {f.name for f in dataclasses.fields(type(base.env))}
    env_kw = {k: v for k, v in given.items() if k in env_names}
    top_kw = {k: v for k, v in given.items() if k not in env_names and hasattr(base, k)}
    try:
        env = dataclasses.replace(base.env, **env_kw)
        return dataclasses.replace(base, env=env, **top_kw)
    except ValueError as err:
        raise ConfigError(str(err)) from None
