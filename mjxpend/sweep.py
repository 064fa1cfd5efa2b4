"""Hyperparameter x seed sweeps trained as one vmapped program.

Each run has its own Q-table, environments and RNG; the env params are shared. The
whole grid advances one chunk at a time with ``vmap(chunk)`` (``loop.run_chunks``), so
a 4 x 5 sweep costs one compilation instead of twenty. A run's score is its policy as
``train.py`` reads it before selection (``policy.run_policy``'s ``average``: the chunk
average by default) on 100 of the paper's 500-step episodes: a sweep does not select a
best table.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxpend import checkpoint
from mjxpend.checkpoint import prepare_dir
from mjxpend.config import PAPER_EPISODE_STEPS, ConfigError, TrainConfig, validate
from mjxpend.evaluate import FINAL_EVAL_EPISODES, eval_key, scorer, success_rate
from mjxpend.loop import Chunk, ProgressBar, run_chunks
from mjxpend.policy import RunArrays, run_policy, table_apply
from mjxpend.trainer import Hyper, TrainState, make_train

SWEEPABLE: tuple[str, ...] = ("eps_min", "alpha_min", "gamma")
# Sweeps whose train states would exceed this are refused (24 GiB machines).
MEMORY_LIMIT_BYTES = 16 * 2**30


def parse_grid(items: list[str]) -> dict[str, list[float]]:
    """``["eps_min=0.1,0.01", "alpha_min=0.3"]`` -> {"eps_min": [0.1, 0.01], ...}."""
    grid: dict[str, list[float]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in SWEEPABLE:
            raise ConfigError(
                f"--sweep takes NAME=V1,V2 with NAME in {', '.join(SWEEPABLE)}; got {item!r}"
            )
        try:
            grid[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"--sweep {name} values must be numbers, got {values!r}") from None
        if not grid[name]:
            raise ConfigError(f"--sweep {name} has no values")
    return grid


def expand(config: TrainConfig, grid: dict[str, list[float]], seeds: int) -> list[dict]:
    """One dict of hyperparameters and seed per run, validated."""
    if seeds <= 0:
        raise ConfigError(f"--seeds must be positive, got {seeds}")
    names = list(grid)
    runs = []
    for values in itertools.product(*(grid[n] for n in names)):
        for seed in range(config.seed, config.seed + seeds):
            run_cfg = dataclasses.replace(
                config, seed=seed, **dict(zip(names, values, strict=True))
            )
            validate(run_cfg)
            runs.append(
                {
                    "eps_min": run_cfg.eps_final,
                    "alpha_min": run_cfg.alpha_final,
                    "gamma": run_cfg.gamma,
                    "seed": seed,
                }
            )
    return runs


def state_bytes(config: TrainConfig, trainer: Any) -> int:
    """Bytes of one run's TrainState (Q-table, counts, env states)."""
    shapes = jax.eval_shape(trainer.init, jax.random.key(0))
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(shapes))


def run_sweep(config: TrainConfig, grid: dict[str, list[float]], seeds: int) -> list[dict]:
    """Train every (hyperparameters, seed) of the grid at once; write sweep.json."""
    validate(config)
    runs = expand(config, grid, seeds)
    out = prepare_dir(config.ckpt_dir)
    with checkpoint.dir_lock(out):
        return _train_grid(config, runs, out)


def _train_grid(config: TrainConfig, runs: list[dict], out: Path) -> list[dict]:
    if config.select_every:
        print(
            "sweep: no best-table selection (a single run's --select-every); each run's "
            "policy table as trained is scored on the paper's 500-step episodes",
            file=sys.stderr,
        )
    trainer = make_train(config)
    per_run = state_bytes(config, trainer)
    total = per_run * len(runs)
    print(
        f"sweep: {len(runs)} runs x {config.num_envs} envs, "
        f"{per_run / 2**20:.1f} MiB state per run, {total / 2**20:.1f} MiB in all",
        file=sys.stderr,
    )
    if total > MEMORY_LIMIT_BYTES:
        raise ConfigError(
            f"sweep needs {total / 2**30:.1f} GiB of state ({len(runs)} runs x "
            f"{per_run / 2**20:.1f} MiB); limit {MEMORY_LIMIT_BYTES / 2**30:.0f} GiB: "
            "use fewer runs or --num-envs"
        )
    hyper = Hyper(
        eps_min=jnp.array([r["eps_min"] for r in runs], jnp.float32),
        alpha_min=jnp.array([r["alpha_min"] for r in runs], jnp.float32),
        gamma=jnp.array([r["gamma"] for r in runs], jnp.float32),
    )
    keys = jax.vmap(jax.random.key)(jnp.array([r["seed"] for r in runs]))
    ts: TrainState = jax.jit(jax.vmap(trainer.init))(keys)
    t0 = time.perf_counter()
    chunk = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0).lower(ts, hyper).compile()
    compile_s = time.perf_counter() - t0
    n_runs = len(runs)

    def solved(chunk: Chunk) -> dict[str, str]:
        return {"solved": f"{int(np.asarray(chunk.state.solved).sum())}/{n_runs}"}

    bar = ProgressBar(config.num_chunks, 0, 1, solved, unit="chunk")
    t_train = time.perf_counter()
    try:
        ts = run_chunks(
            chunk, ts, hyper, range(config.num_chunks), [bar],
            is_final=lambda s: config.stop_when_solved and bool(np.asarray(s.solved).all()),
        )  # fmt: skip
    finally:
        bar.close()
    train_s = time.perf_counter() - t_train
    success = greedy_success_batch(
        config, trainer.params, policy_tables(config, ts), FINAL_EVAL_EPISODES
    )
    results = []
    for i, r in enumerate(runs):
        results.append(
            {
                **r,
                "robot": config.robot,
                "solved": bool(ts.solved[i]),
                "solved_at_episode": int(ts.solved_at_episode[i]) if ts.solved[i] else None,
                "solved_at_env_step": int(ts.solved_at_step[i]) if ts.solved[i] else None,
                "episodes": int(ts.episodes[i]),
                "env_steps": int(ts.env_steps[i]),
                "greedy_success_rate": float(success[i]),
            }
        )
    checkpoint.write_json_atomic(out / "sweep.json", results)
    (out / "sweep.md").write_text(markdown_table(results))
    print(f"sweep: compile {compile_s:.1f}s, train {train_s:.1f}s", file=sys.stderr)
    return results


def policy_tables(config: TrainConfig, ts: TrainState) -> np.ndarray:
    """(R, K * S, 2) each run's policy table as ``train.py`` reads it (no selection)."""
    tables = {n: np.asarray(getattr(ts, n)) for n in ("q", "avg_q", "visits")}  # (R, ...)
    runs = [RunArrays.of({n: a[i] for n, a in tables.items()}) for i in range(len(tables["q"]))]
    return np.stack([run_policy(config, r, "average").params for r in runs])


def greedy_success_batch(
    config: TrainConfig, params: Any, q: jax.Array, episodes: int
) -> np.ndarray:
    """Greedy success rate (R,) of each run's Q-table (R, S, 2) on the same starts."""
    score = scorer(table_apply(config), params, episodes, PAPER_EPISODE_STEPS)

    def one(q_run: jax.Array) -> jax.Array:
        return success_rate(score(q_run, eval_key(config.seed)), PAPER_EPISODE_STEPS)

    return np.asarray(jax.jit(jax.vmap(one))(q))


def summarize(results: list[dict]) -> list[dict]:
    """Mean and std over seeds per hyperparameter setting."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["eps_min"], r["alpha_min"], r["gamma"]), []).append(r)
    rows = []
    for (eps, alpha, gamma), rs in groups.items():
        eps_solved = [r["solved_at_episode"] for r in rs if r["solved"]]
        greedy = [r["greedy_success_rate"] for r in rs]
        rows.append(
            {
                "eps_min": eps,
                "alpha_min": alpha,
                "gamma": gamma,
                "seeds": len(rs),
                "solved": len(eps_solved),
                "episodes_mean": float(np.mean(eps_solved)) if eps_solved else None,
                "episodes_std": float(np.std(eps_solved)) if eps_solved else None,
                "greedy_mean": float(np.mean(greedy)),
                "greedy_std": float(np.std(greedy)),
            }
        )
    return rows


def markdown_table(results: list[dict]) -> str:
    """Markdown summary: one row per setting, mean +- std over seeds."""
    lines = [
        "| eps_min | alpha_min | gamma | solved | episodes to solve | greedy success |",
        "|---|---|---|---|---|---|",
    ]
    for row in summarize(results):
        ep = (
            f"{row['episodes_mean']:.0f} ± {row['episodes_std']:.0f}"
            if row["episodes_mean"] is not None
            else "—"
        )
        lines.append(
            f"| {row['eps_min']:g} | {row['alpha_min']:g} | {row['gamma']:g} | "
            f"{row['solved']}/{row['seeds']} | {ep} | "
            f"{row['greedy_mean']:.2f} ± {row['greedy_std']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def plot(results: list[dict], path: Path) -> None:
    """Bar chart of greedy success and episodes-to-solve per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summarize(results)
    labels = [f"ε={r['eps_min']:g}\nα={r['alpha_min']:g}" for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(rows))
    ax1.bar(x, [r["greedy_mean"] for r in rows], yerr=[r["greedy_std"] for r in rows])
    ax1.set_xticks(x, labels)
    ax1.set_ylabel("greedy success rate")
    ax1.set_ylim(0, 1.05)
    means = [r["episodes_mean"] or 0.0 for r in rows]
    ax2.bar(x, means, yerr=[r["episodes_std"] or 0.0 for r in rows], color="tab:orange")
    ax2.set_xticks(x, labels)
    ax2.set_ylabel("episodes to solve (solved runs)")
    fig.suptitle(f"{results[0]['robot']}: sweep over seeds (mean ± std)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
