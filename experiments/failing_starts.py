"""Which fresh starts a run's policy fails, next to the LQR and the LQR in the table's cells.

Plays each checkpoint's policy (``eval.py``'s table choice) on the same ``--episodes``
fresh starts of ``--steps`` steps, and prints, per controller, the success rate and
every failed start: its index, start tilt c0 [deg] and rate w0 [deg/s], the steps it
lasted and its last x [cm]. The first checkpoint's layout also plays the LQR and the
LQR written into its cells (``policy.lqr_cell_table``). ``docs/learning.md`` ("Where
the last 500-step misses are") reports its runs, e.g.

PYTHONPATH=. python experiments/failing_starts.py runs/s0 runs/s6 --episodes 400 --json f.json
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
from typing import Any

import common  # noqa: F401  (the project's XLA flags before JAX starts)
import jax
import numpy as np

from mjxpend import checkpoint
from mjxpend import env as envlib
from mjxpend.checkpoint import CheckpointError
from mjxpend.config import PAPER_EPISODE_STEPS, TrainConfig
from mjxpend.evaluate import rollout_jit, success_rate, survived
from mjxpend.lqr import lqr_gain
from mjxpend.policy import RunArrays, lqr_cell_table, mixed_policy, policy_params, run_policy
from mjxpend.robot import load_model, read_geometry


def failures(
    config: TrainConfig, q: np.ndarray | None, controller: str, gain: jax.Array, ns: Any
) -> dict[str, Any]:
    """Success rate and the failed starts of one controller on the shared starts."""
    params = envlib.make_params(config.env)
    pp = policy_params(config, q, gain, controller)
    res = rollout_jit(
        mixed_policy(config), pp, params, jax.random.key(ns.seed), ns.episodes, trajectory=True
    )
    length = np.asarray(res.length)  # (E,)
    alive = np.asarray(survived(res))  # (E,) steps survived
    obs = np.asarray(res.trajectory)  # (E, T + 1, 4) x, v, c, w from each start on
    failed = np.nonzero(alive < ns.steps)[0]
    rows = [
        {
            "start": int(i),
            "c0_deg": round(float(np.degrees(obs[i, 0, 2])), 2),
            "w0_deg_s": round(float(np.degrees(obs[i, 0, 3])), 2),
            "steps": int(length[i]),
            "last_x_cm": round(float(obs[i, length[i], 0] * 100), 2),
        }
        for i in failed
    ]
    return {"success_rate": float(success_rate(alive, ns.steps)), "failed": rows}


def main(argv: list[str] | None = None) -> int:
    """Parse, play every controller on the same starts, print and optionally write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ckpt_dirs", nargs="+", help="train.py --ckpt-dir directories")
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--steps", type=int, default=PAPER_EPISODE_STEPS)
    parser.add_argument("--seed", type=int, default=0, help="key of the shared starts")
    parser.add_argument("--json", default=None, help="write the results here")
    ns = parser.parse_args(argv)
    if ns.episodes <= 0 or ns.steps <= 0:
        parser.error("--episodes and --steps must be positive")
    results: dict[str, Any] = {}
    for n, path in enumerate(ns.ckpt_dirs):
        try:
            config, flat, _, _ = checkpoint.load(path)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        env = dataclasses.replace(config.env, max_steps=ns.steps, randomize=False)
        config = dataclasses.replace(config, env=env)
        control_dt = load_model(config.robot).opt.timestep * env.substeps
        gain = lqr_gain(read_geometry(load_model(config.robot)).pole_length, control_dt)
        table = run_policy(config, RunArrays.of(flat), "selected").params
        results[path] = failures(config, table, "qlearning", gain, ns)
        if n == 0:
            cells = lqr_cell_table(config, gain)
            results["lqr_cells"] = failures(config, cells, "qlearning", gain, ns)
            results["lqr"] = failures(config, None, "lqr", gain, ns)
    starts = collections.Counter(r["start"] for v in results.values() for r in v["failed"])
    for name, res in results.items():
        print(f"{name}: success {res['success_rate']:.4f}, {len(res['failed'])} failed")
        for r in res["failed"]:
            print("   ", r)
    print("starts failed by more than one controller:", [s for s, k in starts.items() if k > 1])
    if ns.json:
        with open(ns.json, "w") as f:
            json.dump({"episodes": ns.episodes, "steps": ns.steps, "results": results}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
