"""Model-error study: Q-tables trained on the nominal robot and with ``--randomize``, a
network trained with ``--randomize`` (``train.py --algo ppo``), against the nominal LQR
and an LQR re-designed with the true parameters, on 60 s episodes.

For one robot, every factor of ``perturb.model_factors`` (pole mass and length, torso
mass, friction, servo gain, joint speed cap, sensor noise, sensor bias, actuation delay)
and each of its values, every controller plays the same ``--episodes`` fresh starts
(tilt U(±1°), rate U(±2 °/s), the training runs' own start range) through the one
rollout of ``mjxpend.evaluate``. Writes ``OUT/robustness.json`` (the robot's entry is
added to or replaces the one there) and ``OUT/robustness_ROBOT.png``. ``--controllers
lqr_cells`` adds the nominal LQR written into the table layout (its action at every
cell's centre): what a table of those cells can hold with no learning.

python experiments/robustness.py --robot model2 --nominal runs/nominal_model2 \\
    --randomized runs/rand_model2 --network runs/ppo_rand_model2 --episodes 16 \\
    --seconds 60 --out docs/robustness
python experiments/robustness.py --robot model2 --controllers network_randomized,lqr \\
    --network runs/ppo_rand_model2 --episodes 16 --add --out docs/robustness
python experiments/robustness.py --robot model2 --controllers lqr --episodes 8 --out /tmp/probe
python experiments/robustness.py --robot model2 --controllers lqr_cells,lqr --episodes 16 \\
    --out docs/robustness/lqr_cells
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import mjxpend  # noqa: F401  (XLA flags and the compilation cache before JAX starts)

# isort: split
import numpy as np

from mjxpend import checkpoint, perturb, plots, study
from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.cli import fail
from mjxpend.config import TrainConfig
from mjxpend.evaluate import horizon_steps
from mjxpend.lqr import lqr_gain
from mjxpend.policy import RunArrays, lqr_cell_table, mixed_policy, policy_params, run_policy
from mjxpend.ppoconfig import is_network
from mjxpend.robot import load_model, read_geometry

CONTROLLERS: tuple[str, ...] = (
    "qlearning_nominal",
    "qlearning_randomized",
    "network_randomized",
    "lqr",
    "lqr_informed",
)
# The network target's margin: where the nominal LQR fails, the network must beat it by this.
BEAT_MARGIN = 0.25
# Not in the default study: the nominal LQR written into the table layout (cell centres),
# the best a table of those cells holds without learning (docs/robustness.md).
EXTRA_CONTROLLERS: tuple[str, ...] = ("lqr_cells",)
# The wide grid ``--probe`` runs (nominal LQR only) to find where the LQR falls below 0.5;
# ``perturb.MODEL_GRIDS`` is cut from it.
PROBE_GRID: dict[str, tuple[float, ...]] = {
    "pole_mass": (0.25, 1.0, 4.0, 16.0, 64.0),
    "pole_length": (0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0),
    "torso_mass": (0.5, 1.0, 1.5, 2.0, 3.0),
    "friction": (0.02, 0.05, 0.1, 0.3, 1.0, 2.0),
    "gain": (0.1, 0.2, 0.4, 1.0, 2.0),
    "joint_speed": (0.2, 0.4, 0.6, 1.0, 2.0),
    "noise": (0.0, 1.0, 2.0, 4.0, 8.0),
    "bias": (0.0, 1.0, 2.0, 4.0, 8.0),
    "delay": (0.0, 1.0, 2.0, 4.0, 6.0, 10.0),
}
LOG_X = frozenset({"pole_mass", "friction", "gain", "joint_speed", "torso_mass", "pole_length"})


def load_table(
    path: Path, robot: str, fill_visits: int | None = None
) -> tuple[TrainConfig, np.ndarray, int, str]:
    """(config, the run's policy table, checkpoint step, which table) of a training dir.

    ``fill_visits`` overrides the run's ``--fill-visits`` (a read-time choice).
    """
    config, flat, step, _ = checkpoint.load(path, None)
    checkpoint.check_arrays(config, flat, step)
    if fill_visits is not None:
        config = dataclasses.replace(config, fill_visits=fill_visits)
    if config.robot != robot:
        fail(f"{path} was trained on {config.robot}, not {robot}")
    policy = run_policy(config, RunArrays.of(flat), "selected")
    return config, policy.params, step, policy.description


def load_network(path: Path, robot: str) -> tuple[Any, Any, int, str]:
    """(config, the run's policy, checkpoint step, which network) of a network run's dir."""
    config, flat, step, _ = checkpoint.load(path, None)
    if not is_network(config):
        fail(f"{path} holds a Q-table (--algo qlearning), not a network")
    checkpoint.check_arrays(config, flat, step)
    if config.robot != robot:
        fail(f"{path} was trained on {config.robot}, not {robot}")
    policy = run_policy(config, flat, "selected")
    return config, policy, step, policy.description


def targets(
    entry: dict[str, Any], controller: str = "qlearning_randomized", margin: float = 0.0
) -> dict[str, Any]:
    """The issue's targets on one robot's entry: where the nominal LQR holds (>= 0.9)
    ``controller`` must too; where it does not, ``controller`` must beat it (by more than
    ``margin``; with a margin, by at least it) for at least half of those values."""
    held, beaten, lost = [], [], []
    seen_nominal = False
    for name, f in entry["factors"].items():
        for i, value in enumerate(f["values"]):
            if value == f["nominal"]:  # the one shared nominal cell counts once
                if seen_nominal:
                    continue
                seen_nominal = True
            lqr = f["lqr"]["success_rate"][i]
            rand = f[controller]["success_rate"][i]
            point = {"factor": name, "value": value, "lqr": lqr, "randomized": rand}
            if lqr >= 0.9:
                held.append({**point, "met": rand >= 0.9})
            else:
                wins = rand >= lqr + margin - 1e-9 if margin else rand > lqr
                (beaten if wins else lost).append(point)
    below = len(beaten) + len(lost)
    return {
        "controller": controller,
        "beat_margin": margin,
        "lqr_holds_points": len(held),
        "randomized_also_holds": sum(p["met"] for p in held),
        "randomized_misses_where_lqr_holds": [p for p in held if not p["met"]],
        "lqr_below_0.9_points": below,
        "randomized_beats_lqr": len(beaten),
        "target_hold_met": all(p["met"] for p in held),
        "target_beat_met": below == 0 or len(beaten) >= below / 2,
        "beaten_points": beaten,
        "not_beaten_points": lost,
    }


def markdown(data: dict[str, Any]) -> str:
    """Both robots side by side: one row per factor value, the four success rates each."""
    robots = [r for r in ROBOTS if r in data]
    short = {"qlearning_nominal": "Q nom", "qlearning_randomized": "Q rand", "lqr": "LQR",
             "lqr_informed": "LQR true", "lqr_cells": "LQR cells",
             "network_randomized": "NN rand"}  # fmt: skip
    head = "| factor | value | " + " | ".join(
        f"{r}: {short[c]}" for r in robots for c in data[r]["controllers"]
    )
    lines = [head + " |", "|" + "---|" * (2 + sum(len(data[r]["controllers"]) for r in robots))]
    first = data[robots[0]]["factors"]
    for name, f in first.items():
        values = sorted({v for r in robots for v in data[r]["factors"][name]["values"]})
        for v in values:
            cells = []
            for r in robots:
                fr = data[r]["factors"][name]
                for c in data[r]["controllers"]:
                    if v in fr["values"]:
                        cells.append(f"{fr[c]['success_rate'][fr['values'].index(v)]:.2f}")
                    else:
                        cells.append("")
            lines.append(f"| {f['label']} | {v:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """The study's command line."""
    p = argparse.ArgumentParser(prog="robustness.py", description=__doc__.splitlines()[0])
    p.add_argument("--robot", choices=ROBOTS, help="the robot studied (not with --summarize)")
    p.add_argument("--nominal", type=Path, help="training dir of the nominal Q-table")
    p.add_argument("--randomized", type=Path, help="training dir of the --randomize Q-table")
    p.add_argument(
        "--network", type=Path, help="training dir of the --randomize network (--algo ppo)"
    )
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated subset")
    p.add_argument("--episodes", type=int, default=32, help="episodes per factor value")
    p.add_argument("--seconds", type=float, default=60.0, help="episode length [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--fill-visits", type=int, help="read both tables with this --fill-visits (default: theirs)"
    )
    p.add_argument("--out", type=Path, default=Path("docs/robustness"))
    p.add_argument(
        "--probe", action="store_true", help="the wide PROBE_GRID; writes probe.json, no figure"
    )
    p.add_argument(
        "--add",
        action="store_true",
        help="add the controllers studied to the robot's entry in OUT/robustness.json (same "
        "seed, episodes and seconds); one also stored there, e.g. lqr, must replay exactly",
    )
    p.add_argument(
        "--summarize",
        action="store_true",
        help="print OUT/robustness.json as markdown and check the targets",
    )
    return p


def summarize(out: Path) -> int:
    """Print ``out/robustness.json`` as markdown; count and store the targets per robot."""
    path = out / "robustness.json"
    data = json.loads(path.read_text())
    for robot in data:
        played = data[robot]["controllers"]
        if "qlearning_randomized" in played:  # a study of the network alone has no table
            data[robot]["targets"] = targets(data[robot])
            t = data[robot]["targets"]
            print(f"{robot}: LQR >= 0.9 at {t['lqr_holds_points']} points, randomized >= 0.9 "
                  f"at {t['randomized_also_holds']}; LQR < 0.9 at {t['lqr_below_0.9_points']}, "
                  f"randomized beats it at {t['randomized_beats_lqr']}")  # fmt: skip
        # The network's targets (issue 36): beaten means by BEAT_MARGIN; the table beside it.
        for name in ("qlearning_randomized", "network_randomized"):
            if name not in played:
                continue
            data[robot][f"targets_{name}_margin"] = t = targets(data[robot], name, BEAT_MARGIN)
            print(f"{robot} {name}: held {t['randomized_also_holds']} of {t['lqr_holds_points']}"
                  f", beaten by >= {BEAT_MARGIN:g} at {t['randomized_beats_lqr']} of "
                  f"{t['lqr_below_0.9_points']}")  # fmt: skip
    checkpoint.write_json_atomic(path, data)
    print(markdown(data))
    return 0


def load_learned(ns: argparse.Namespace, names: list[str]) -> dict[str, dict[str, Any]]:
    """The learned controllers asked for: name -> config, params, apply and provenance."""
    learned: dict[str, dict[str, Any]] = {}
    dirs = {"qlearning_nominal": ns.nominal, "qlearning_randomized": ns.randomized,
            "network_randomized": ns.network}  # fmt: skip
    for name, path in dirs.items():
        if name not in names:
            continue
        if path is None:
            fail(f"{name} needs --{name.split('_')[1] if 'qlearning' in name else 'network'} DIR")
        if name == "network_randomized":
            cfg, policy, step, which = load_network(path, ns.robot)
            learned[name] = {"config": cfg, "q": policy.params, "apply": mixed_policy(cfg)}
        else:
            cfg, q, step, which = load_table(path, ns.robot, ns.fill_visits)
            learned[name] = {"config": cfg, "q": q}
        learned[name].update(dir=str(path), step=step, table=which)
    tables = [t["config"] for t in learned.values() if not is_network(t["config"])]
    if len({(tuple(c.bins), tuple(c.obs_range)) for c in tables}) > 1:
        fail("the two Q-tables have different bins or ranges; one compiled study needs one")
    return learned


def study_controllers(
    names: list[str], learned: dict[str, dict[str, Any]], cfg: Any, gain: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(name -> params, name -> apply for those not played by ``mixed_policy(cfg)``)."""
    controllers: dict[str, Any] = {}
    for name in names:
        if name in learned:
            own = learned[name]["config"] if "apply" in learned[name] else cfg
            controllers[name] = policy_params(own, learned[name]["q"], gain, "qlearning")
        elif name == "lqr":
            controllers[name] = policy_params(cfg, None, gain, "lqr")
        elif name == "lqr_cells":
            controllers[name] = policy_params(cfg, lqr_cell_table(cfg, gain), gain, "qlearning")
        else:
            controllers[name] = "lqr_informed"
    policies = {n: t["apply"] for n, t in learned.items() if "apply" in t}
    return controllers, policies


def main(argv: list[str] | None = None) -> int:
    """Run the study for one robot and write its JSON entry and figure."""
    ns = parser().parse_args(argv)
    if ns.summarize:
        return summarize(ns.out)
    if ns.robot is None:
        fail("--robot is required")
    names = [c for c in ns.controllers.split(",") if c]
    valid = CONTROLLERS + EXTRA_CONTROLLERS
    unknown = sorted(set(names) - set(valid))
    if unknown:
        fail(f"unknown controllers {unknown}; valid: {', '.join(valid)}")
    if "lqr_informed" in names and "lqr" not in names:
        fail("lqr_informed needs lqr (it reuses the nominal LQR's episodes where they agree)")
    learned = load_learned(ns, names)
    tables = [t["config"] for t in learned.values() if "apply" not in t]
    # The study's task and the shared apply: a table's (the LQRs ride on it), else the robot's.
    cfg = tables[0] if tables else TrainConfig(env=envlib.EnvConfig(robot=ns.robot))
    model = load_model(ns.robot)
    steps = horizon_steps(ns.seconds, model.opt.timestep * cfg.env.substeps)
    # Centred starts for every controller, whatever start range a table trained on; the
    # past steps a network reads (--obs-history: the tables and LQRs read the observation).
    history = max((t["config"].env.obs_history for t in learned.values()), default=0)
    env = dataclasses.replace(cfg.env, max_steps=steps, randomize=False, obs_history=history)
    cfg = dataclasses.replace(cfg, env=env)
    params = envlib.make_params(env)
    geom = read_geometry(model)
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    controllers, policies = study_controllers(names, learned, cfg, gain)
    table = perturb.model_factors(ns.robot)
    if ns.probe:
        table = tuple(dataclasses.replace(f, values=PROBE_GRID[f.name]) for f in table)
    t0 = time.perf_counter()
    _, results, starts = study.run_study(
        mixed_policy(cfg), controllers, params, geom, env.init_angle_deg, ns.episodes, ns.seed,
        lambda m: print(f"[robustness] {m}", flush=True), table=table, with_starts=True,
        policies=policies,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    same = all(np.array_equal(starts[n], starts[names[0]]) for n in names)
    entry = {
        "robot": ns.robot,
        "seconds": steps * float(params.control_dt),
        "horizon_steps": steps,
        "init_angle_deg": env.init_angle_deg,
        "init_rate_deg": env.init_rate_deg,
        "controllers": names,
        "q_tables": {n: {k: t[k] for k in ("dir", "step", "table")} for n, t in learned.items()},
        "lqr_gain": [float(g) for g in np.asarray(gain)],
        "same_starts_for_every_controller": bool(same),
        "episodes_run": {n: int(starts[n].shape[0]) for n in names},
        "wall_s": wall,
        **study.report(table, results, ns.episodes, ns.seed),
    }
    write(ns, entry, table, results)
    print(f"[robustness] wrote {ns.out} ({wall:.0f} s; same starts: {same})")
    for f in table:
        row = "  ".join(
            f"{n}=" + ",".join(f"{r:.2f}" for r in results[n][f.name]["success_rate"])
            for n in names
        )
        print(f"{f.name:12s} {list(f.values)}  {row}")
    return 0


def added(old: dict[str, Any], entry: dict[str, Any], results: Any) -> tuple[dict, dict]:
    """(entry, results) of ``old`` with this run's controllers added (``--add``).

    The pairing is checked, not assumed: a controller in both must have replayed the
    stored success rates exactly, so the new controllers met the stored starts too.
    """
    for name in ("seed", "episodes_per_value", "horizon_steps"):
        if old[name] != entry[name]:
            fail(f"--add: the stored entry has {name} {old[name]}, this run {entry[name]}")
    for c in set(old["controllers"]) & set(entry["controllers"]):
        for f, stored in old["factors"].items():
            if stored[c]["success_rate"] != results[c][f]["success_rate"]:
                fail(f"--add: {c} at {f} did not replay the stored study: other starts")
    merged = {**old, "factors": {f: {**v} for f, v in old["factors"].items()}}
    new = [c for c in entry["controllers"] if c not in old["controllers"]]
    for f in merged["factors"]:
        merged["factors"][f].update({c: results[c][f] for c in new})
    merged["controllers"] = [*old["controllers"], *new]
    merged["q_tables"] = {**old["q_tables"], **entry["q_tables"]}
    merged["episodes_run"] = {**old["episodes_run"], **entry["episodes_run"]}
    every = {
        c: {f: merged["factors"][f][c] for f in merged["factors"]} for c in merged["controllers"]
    }
    return merged, every


def write(ns: argparse.Namespace, entry: dict[str, Any], table: Any, results: Any) -> None:
    """The robot's entry into ``robustness.json`` (or ``probe.json``), and its figure."""
    ns.out.mkdir(parents=True, exist_ok=True)
    path = ns.out / ("probe.json" if ns.probe else "robustness.json")
    data = json.loads(path.read_text()) if path.exists() else {}
    if ns.add:
        if ns.robot not in data:
            fail(f"--add: {path} has no {ns.robot} entry to add to")
        entry, results = added(data[ns.robot], entry, results)
    data[ns.robot] = entry
    checkpoint.write_json_atomic(path, data)
    if not ns.probe:
        plots.robustness(
            table,
            results,
            entry["episodes_per_value"],
            f"{ns.robot}: success over {entry['seconds']:g} s from the same starts",
            ns.out / f"robustness_{ns.robot}.png",
            log_x=LOG_X,
        )


if __name__ == "__main__":
    sys.exit(main())
