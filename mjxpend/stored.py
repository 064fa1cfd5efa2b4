"""Configs as stored JSON: the round trip, what a resume may change, deleted fields.

A checkpoint stores its ``TrainConfig`` (or a network run's ``PPOConfig``) as JSON with
the learner that wrote it (``"algo"``; a config stored before there were two has none and
is a table's); ``config_from_dict`` checks it back field by field, as its own class. A
field deleted since the checkpoint was written (``RETIRED_FIELDS``) is dropped where its
stored value is today's behaviour, and refused by name otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any

from mjxpend.config import (
    PAPER_EPISODE_STEPS,
    SOLVED_RETURN,
    SOLVED_WINDOW,
    ConfigError,
    TrainConfig,
    validate,
)
from mjxpend.ppoconfig import ALGOS, PPOConfig, RunConfig, algo_of, validate_ppo
from mjxpend.task import RETIRED_ENV_FIELDS

ALGO_KEY = "algo"  # the stored config's learner, beside its fields

# Fields a resumed run may change: the budget and where/how it is saved.
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {
        "total_steps",
        "stop_when_solved",
        "ckpt_dir",
        "resume",
        "ckpt_every",
        "balance_seconds",
        "devices",
        "mirror",  # read-time only: the trained arrays are the same either way
    }
)
# Fields a stored config of each learner may lack (written before they existed), and the
# values that reproduce how those runs trained and read their policies.
STORED_BEFORE: dict[str, dict[str, Any]] = {
    "qlearning": {"mirror": False},
    "ppo": {"anneal_lr": False},  # the step size was constant before the flag
}
# Fields a stored config may hold although they were deleted (the code last lived at
# ``RETIRED_AT``; docs/learning.md, "Levers that lost"), with the value under which a run
# trained exactly as it does today (``ANY``: every value did). Another value is refused.
RETIRED_AT = "63c8b1a"
ANY = "<any>"
RETIRED_FIELDS: dict[str, Any] = {
    "eps_spread": 0.0,
    "schedule": "exponential",
    "batch_update": "sequential",
    "td_operator": "max",
    "al_beta": ANY,  # read only by the advantage operator
    "mirror_updates": False,
    "q_init": None,  # the optimistic 1 / (1 - gamma)
    "solved_window": SOLVED_WINDOW,
    "solved_return": SOLVED_RETURN,
    "criterion_steps": PAPER_EPISODE_STEPS,
    "keep_checkpoints": ANY,  # how many checkpoints were kept, not what was learned
}


def config_to_dict(config: RunConfig) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists), with the learner's ``algo``."""
    return {ALGO_KEY: algo_of(config), **json.loads(json.dumps(dataclasses.asdict(config)))}


def drop_retired(data: dict[str, Any], retired: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``data`` without the ``retired`` fields it holds at today's behaviour; else ConfigError."""
    for name, today in retired.items():
        if name not in data:
            continue
        value = data[name]
        if today is not ANY and value != today:
            raise ConfigError(
                f"the stored config has {prefix}{name} = {value!r}, a setting deleted after "
                f"commit {RETIRED_AT} (docs/learning.md, 'Levers that lost'): read it with "
                "that commit, or train again"
            )
    return {k: v for k, v in data.items() if k not in retired}


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check a JSON value against a field type; reject anything ill-typed."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), name)
    if origin is tuple:
        (item, _) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config field {name!r} must be a list, got {value!r}")
        return tuple(_coerce(v, item, name) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config field {name!r} must be a bool, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config field {name!r} must be an int, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config field {name!r} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config field {name!r} must be a string, got {value!r}")
        return value
    raise ConfigError(f"config field {name!r} has unsupported type {hint!r}")


def _from_dict(cls: type, data: Any, prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix or 'root'!r} must be an object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config field(s): {', '.join(prefix + u for u in unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, prefix=f"{name}.")
        else:
            kwargs[name] = _coerce(value, hint, prefix + name)
    return cls(**kwargs)


def config_from_dict(data: Any) -> RunConfig:
    """Rebuild and validate a config from its JSON form; unknown/ill-typed fields fail.

    Its ``algo`` picks the class (none: a table's ``TrainConfig``). A field of its learner's
    ``STORED_BEFORE`` the JSON lacks takes its value there, not the default; a deleted
    field (``RETIRED_FIELDS``) is dropped where its value is today's behaviour.
    """
    algo = data.get(ALGO_KEY, "qlearning") if isinstance(data, dict) else "qlearning"
    if algo not in ALGOS:
        raise ConfigError(f"the stored config's algo {algo!r} is none of {', '.join(ALGOS)}")
    if isinstance(data, dict):
        data = {k: v for k, v in data.items() if k != ALGO_KEY}
        data = {**{k: v for k, v in STORED_BEFORE[algo].items() if k not in data}, **data}
    if algo == "ppo":
        try:
            return validate_ppo(_from_dict(PPOConfig, data))
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None
    if isinstance(data, dict):
        data = drop_retired(data, RETIRED_FIELDS)
        if isinstance(data.get("env"), dict):
            data["env"] = drop_retired(data["env"], RETIRED_ENV_FIELDS, prefix="env.")
    try:
        return validate(_from_dict(TrainConfig, data))
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from None


def config_diff(a: RunConfig, b: RunConfig, ignore: frozenset[str] = RESUMABLE_FIELDS) -> list[str]:
    """Dotted names of fields that differ between two configs (``ignore`` skipped).

    Configs of two learners differ in ``algo`` alone: their fields are not comparable.
    """
    if algo_of(a) != algo_of(b):
        return [ALGO_KEY]
    da, db = config_to_dict(a), config_to_dict(b)
    out = []
    for key in da:
        if key in ignore:
            continue
        if isinstance(da[key], dict):
            out += [f"{key}.{k}" for k in da[key] if da[key][k] != db[key][k]]
        elif da[key] != db[key]:
            out.append(key)
    return out
