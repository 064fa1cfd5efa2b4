"""A policy as plain data: an ``.npz`` of its arrays beside a JSON header.

``eval.py DIR --export FILE`` writes the policy the run plays (``run_policy``: after
the tables' vote, the mirror and the filling of rare cells); ``eval.py --policy FILE``
plays a file on MJX or natively, and the README's numpy snippet plays one with neither
jax nor mjxpend. The file is a plain (uncompressed) ``np.savez`` archive: ``header``,
a 0-d unicode array holding JSON (``header_of``), and the arrays of the policy's kind.

Kinds (``KINDS``) are the extension point: each says which ``Policy.apply`` it exports
(``pack``: the policy's params as named numpy arrays), how the arrays are checked, how
numpy plays them (``act``: observations (..., 4) -> actions (...)) and how MJX plays
them (``policy``). ``table`` holds the per-cell action (prod(bins),) uint8; ``lqr`` the
gain (4,); ``network`` the actor's layers (``layer_i.kernel`` (in, out) and
``layer_i.bias`` (out,) float32) with its widths and input scales in the header, played
in numpy by the same tanh forward pass. ``write``, ``read``, ``eval.py`` and the native
backend need nothing else of a kind.

A network trained with ``--obs-history H`` reads 4 + 5H inputs: the observation, then
its last H steps (``header["obs_history"]``; absent in files written before, read as 0).
Numpy keeps those steps with ``numpypolicy.PastSteps``, as ``env.push_past`` keeps them on MJX.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mjxpend.choices import ROBOTS
from mjxpend.config import ConfigError, TrainConfig
from mjxpend.network import ACTIONS, OBS_DIM, NetworkApply
from mjxpend.numpypolicy import NumpyPolicy, lqr_act, network_act, table_act
from mjxpend.policy import LqrApply, Policy, TableApply, lqr_policy
from mjxpend.robot import load_model
from mjxpend.task import MAX_OBS_HISTORY, PAST_STEP_DIM, EnvConfig

FORMAT = "mjxpend-policy"
VERSION = 1
Arrays = dict[str, np.ndarray]


class ExportError(ConfigError):
    """An export file that cannot be read or does not fit the task (one line, exit 2)."""


def table_actions(q: np.ndarray, bins: tuple[int, ...]) -> np.ndarray:
    """(S,) uint8 greedy action of every cell of the K stacked tables ``q`` (K * S, 2).

    The tables' vote as ``TableApply`` plays it (``qlearning.vote``), cell by cell.
    """
    import jax
    import jax.numpy as jnp

    from mjxpend.qlearning import vote

    tables = jnp.asarray(q, jnp.float32).reshape(-1, math.prod(bins), 2)  # (K, S, 2)
    return np.asarray(jax.vmap(vote, in_axes=1)(tables), np.uint8)  # (S,)


@dataclasses.dataclass(frozen=True)
class Kind:
    """How one kind of policy becomes arrays and is played from them."""

    name: str
    apply: type  # the ``Policy.apply`` class it exports
    pack: Callable[[Policy], Arrays]
    check: Callable[[Arrays, dict[str, Any]], str | None]  # what is wrong, or None
    act: Callable[[Arrays, dict[str, Any]], NumpyPolicy]
    policy: Callable[[Arrays, dict[str, Any]], Policy]  # played by MJX


def _pack_table(policy: Policy) -> Arrays:
    apply = policy.apply
    return {"action": table_actions(np.asarray(policy.params), apply.bins)}


def _check_table(arrays: Arrays, header: dict[str, Any]) -> str | None:
    bins, r = header.get("bins"), header.get("obs_range")
    if not (isinstance(bins, list) and len(bins) == 4 and all(isinstance(b, int) for b in bins)):
        return f"bins must be 4 integers, got {bins!r}"
    if min(bins) < 1 or not (isinstance(r, list) and len(r) == 4):
        return f"bins must be positive and obs_range 4 numbers, got {bins!r} and {r!r}"
    if not all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in r):
        return f"obs_range must be 4 positive numbers, got {r!r}"
    a = arrays.get("action")
    if a is None or a.dtype != np.uint8 or a.shape != (math.prod(bins),) or a.max() > 1:
        shape = None if a is None else f"{a.dtype}{list(a.shape)}"
        return f"action must be uint8[{math.prod(bins)}] of 0 and 1 for bins {bins}, got {shape}"
    return None


def _table_policy(arrays: Arrays, header: dict[str, Any]) -> Policy:
    # One table of one-hot rows: its vote is the argmax, the file's action exactly.
    one_hot = np.eye(2, dtype=np.float32)[arrays["action"]]  # (S, 2)
    apply = TableApply(tuple(header["bins"]), tuple(float(v) for v in header["obs_range"]))
    return Policy(apply, one_hot, header["description"])


def _check_lqr(arrays: Arrays, header: dict[str, Any]) -> str | None:
    g = arrays.get("gain")
    if g is None or g.dtype != np.float32 or g.shape != (4,) or not np.isfinite(g).all():
        return "gain must be 4 finite float32 values"
    return None


def _layers(params: Any) -> list[dict[str, Any]]:
    """The actor's Dense layers in order (flax names them ``Dense_0`` … ``Dense_L``)."""
    dense = params["params"]
    return [dense[f"Dense_{i}"] for i in range(len(dense))]


def _pack_network(policy: Policy) -> Arrays:
    out: Arrays = {}
    for i, layer in enumerate(_layers(policy.params)):
        out[f"layer_{i}.kernel"] = np.asarray(layer["kernel"], np.float32)  # (in, out)
        out[f"layer_{i}.bias"] = np.asarray(layer["bias"], np.float32)  # (out,)
    return out


def history_of(header: dict[str, Any]) -> int:
    """Past steps the file's policy reads beside the observation (0: none, or no such key)."""
    return header.get("obs_history", 0)


def _check_network(arrays: Arrays, header: dict[str, Any]) -> str | None:
    hidden, r, past = header.get("hidden"), header.get("obs_range"), history_of(header)
    if not (
        isinstance(hidden, list) and hidden and all(isinstance(h, int) and h > 0 for h in hidden)
    ):
        return f"hidden must be positive integers, got {hidden!r}"
    if not (isinstance(past, int) and 0 <= past <= MAX_OBS_HISTORY):
        return f"obs_history must be an integer in 0..{MAX_OBS_HISTORY}, got {past!r}"
    inputs = OBS_DIM + PAST_STEP_DIM * past
    if not (isinstance(r, list) and len(r) == inputs):
        return f"obs_range must be {inputs} numbers for obs_history {past}, got {r!r}"
    if not all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in r):
        return f"obs_range must be {inputs} positive numbers, got {r!r}"
    widths = [inputs, *hidden, ACTIONS]
    for i, (n_in, n_out) in enumerate(itertools.pairwise(widths)):
        for name, shape in ((f"layer_{i}.kernel", (n_in, n_out)), (f"layer_{i}.bias", (n_out,))):
            a = arrays.get(name)
            if a is None or a.dtype != np.float32 or a.shape != shape or not np.isfinite(a).all():
                got = None if a is None else f"{a.dtype}{list(a.shape)}"
                return f"{name} must be finite float32{list(shape)} for hidden {hidden}, got {got}"
    return None


def _network_policy(arrays: Arrays, header: dict[str, Any]) -> Policy:
    layers = len(header["hidden"]) + 1
    dense = {
        f"Dense_{i}": {"kernel": arrays[f"layer_{i}.kernel"], "bias": arrays[f"layer_{i}.bias"]}
        for i in range(layers)
    }
    apply = NetworkApply(tuple(header["hidden"]), tuple(float(v) for v in header["obs_range"]))
    return Policy(apply, {"params": dense}, header["description"])


KINDS: dict[str, Kind] = {
    "table": Kind(
        "table",
        TableApply,
        _pack_table,
        _check_table,
        lambda a, h: table_act(a["action"], tuple(h["bins"]), tuple(h["obs_range"])),
        _table_policy,
    ),
    "lqr": Kind(
        "lqr",
        LqrApply,
        lambda p: {"gain": np.asarray(p.params, np.float32)},
        _check_lqr,
        lambda a, h: lqr_act(a["gain"]),
        lambda a, h: lqr_policy(a["gain"]),
    ),
    "network": Kind(
        "network",
        NetworkApply,
        _pack_network,
        _check_network,
        lambda a, h: network_act(a, h["hidden"], h["obs_range"]),
        _network_policy,
    ),
}


def kind_of(policy: Policy) -> Kind:
    """The ``Kind`` that exports ``policy``; ExportError for one no kind exports yet."""
    for kind in KINDS.values():
        if type(policy.apply) is kind.apply:
            return kind
    name = type(policy.apply).__name__
    raise ExportError(f"no export format for a {name} policy yet (mjxpend.export.KINDS)")


@dataclasses.dataclass(frozen=True)
class Exported:
    """A policy as plain data: the header (JSON-able) and the kind's arrays."""

    header: dict[str, Any]
    arrays: Arrays

    @property
    def kind(self) -> Kind:
        """The policy's kind."""
        return KINDS[self.header["kind"]]

    @property
    def history(self) -> int:
        """Past steps the policy reads beside the observation (``PastSteps``)."""
        return history_of(self.header)

    def act(self) -> NumpyPolicy:
        """The numpy policy: inputs (..., 4 + 5H) -> actions (...) (0 back, 1 forward)."""
        return self.kind.act(self.arrays, self.header)

    def policy(self) -> Policy:
        """The same policy for MJX (``evaluate.rollout_jit``)."""
        return self.kind.policy(self.arrays, self.header)


def header_of(policy: Policy, config: TrainConfig, control_dt: float) -> dict[str, Any]:
    """The header of ``policy`` played on ``config``'s task with period ``control_dt`` [s]."""
    env = config.env
    header: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind_of(policy).name,
        "description": policy.description,
        "robot": config.robot,
        "observation": ["x [m]", "v [m/s]", "c [rad]", "w [rad/s]"],
        "actions": ["body backward by delta_m", "body forward by delta_m"],
        "control_dt_s": control_dt,
        "substeps": env.substeps,
        "delta_m": env.delta_mm * 1e-3,
        "angle_limit_rad": math.radians(env.angle_limit_deg),
        "x_limit_m": env.x_limit_cm * 1e-2,
    }
    if isinstance(policy.apply, TableApply):
        header["bins"] = [int(b) for b in policy.apply.bins]
        header["obs_range"] = [float(v) for v in policy.apply.obs_range]
        header["tables"] = config.tables
        header["mirror"], header["fill_visits"] = config.mirror, config.fill_visits
    if isinstance(policy.apply, NetworkApply):
        header["hidden"] = [int(h) for h in policy.apply.hidden]
        header["obs_range"] = [float(v) for v in policy.apply.obs_scale]  # (4 + 5H,)
        header["obs_history"] = policy.apply.history
        if policy.apply.history:
            header["past_step"] = [*header["observation"], "action (-1 backward, +1 forward)"]
    return header


def pack(
    policy: Policy, config: TrainConfig, control_dt: float, source: dict[str, Any] | None = None
) -> Exported:
    """``policy`` as plain data (in memory); ``source`` says where it came from."""
    header = header_of(policy, config, control_dt) | {"source": source}
    return Exported(header, kind_of(policy).pack(policy))


def write(exported: Exported, path: Path) -> None:
    """Write ``exported`` to ``path`` atomically; ExportError if it cannot be written."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:  # a file object: np.savez adds no ".npz" to the name
            np.savez(f, header=np.array(json.dumps(exported.header)), **exported.arrays)
        os.replace(tmp, path)
    except OSError as err:
        raise ExportError(f"cannot write {path}: {err.strerror or err}") from None


def read(path: Path) -> Exported:
    """Read and check an export file; ExportError (one line) on any bad file."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"no such export file: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = {name: z[name] for name in z.files}
        header = json.loads(str(files.pop("header")[()]))
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise ExportError(f"{path}: not an export file, or corrupt or truncated ({err})") from None
    problem = _check_header(header)
    if problem is None:
        problem = KINDS[header["kind"]].check(files, header)
    if problem is not None:
        raise ExportError(f"{path}: {problem}")
    return Exported(header, files)


def _check_header(header: Any) -> str | None:
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        return f"not an export file (no {FORMAT!r} header)"
    if header.get("version") != VERSION:
        return f"format version {header.get('version')!r}; this mjxpend reads {VERSION}"
    if header.get("kind") not in KINDS:
        return f"unknown policy kind {header.get('kind')!r}; known: {', '.join(KINDS)}"
    if header.get("robot") not in ROBOTS:
        return f"unknown robot {header.get('robot')!r}; valid robots: {', '.join(ROBOTS)}"
    for name in ("substeps", "delta_m", "control_dt_s", "description"):
        if name not in header:
            return f"the header has no {name!r}"
    return None


def check_task(exported: Exported, config: TrainConfig, control_dt: float, what: str) -> None:
    """ExportError unless the file was exported for ``config``'s robot, layout and control.

    ``what`` names where ``config`` came from (e.g. the training directory).
    """
    h, env = exported.header, config.env
    wanted: list[tuple[str, Any, Any]] = [
        ("robot", config.robot, h["robot"]),
        ("substeps", env.substeps, h["substeps"]),
        ("delta_m", env.delta_mm * 1e-3, h["delta_m"]),
        ("control_dt_s", control_dt, h["control_dt_s"]),
    ]
    if h["kind"] == "table":  # a run without a table layout (a network) has none to match
        bins, ranges = getattr(config, "bins", None), getattr(config, "obs_range", None)
        wanted.append(("bins", None if bins is None else list(bins), h["bins"]))
        wanted.append(("obs_range", None if ranges is None else list(ranges), h["obs_range"]))
    for name, ours, theirs in wanted:
        same = ours == theirs
        if isinstance(ours, float):
            same = math.isclose(ours, float(theirs), rel_tol=1e-9)
        if not same:
            raise ExportError(
                f"the export file was written for {name} {theirs}, but {what} has {ours}"
            )


def control_period(env: EnvConfig) -> float:
    """Seconds per control step of ``env`` (its MJCF's timestep times the substeps)."""
    return float(load_model(env.robot).opt.timestep) * env.substeps


def played_task(
    exported: Exported, config: TrainConfig, path: Path, run_dir: Path | None
) -> tuple[TrainConfig, Policy, str]:
    """(task, policy, controller name) of playing the file at ``path``; ExportError on a misfit.

    With ``run_dir`` the task is that run's (``config``), and the file must be a table of
    its robot and layout; without, it is the file's robot, control and layout (``config``
    the default task of ``eval.py --robot``, if given, else the file's robot).
    """
    h = exported.header
    if run_dir is None:
        env = dataclasses.replace(
            config.env,
            substeps=h["substeps"],
            delta_mm=h["delta_m"] * 1e3,
            obs_history=exported.history,  # the env keeps the past steps the network reads
        )
        layout = (
            {"bins": tuple(h["bins"]), "obs_range": tuple(h["obs_range"])} if "bins" in h else {}
        )
        config = dataclasses.replace(config, env=env, **layout)
    elif h["kind"] != "table":
        raise ExportError(f"{path} holds a {h['kind']} policy: play it without DIR")
    what = f"the run in {run_dir}" if run_dir is not None else "--robot"
    check_task(exported, config, control_period(config.env), what)
    policy = exported.policy()
    policy = dataclasses.replace(policy, description=f"{policy.description}, from {path}")
    return config, policy, {"table": "qlearning"}.get(h["kind"], h["kind"])
