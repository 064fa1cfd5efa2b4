"""Evaluation figures (matplotlib, Agg backend): trajectory, learning curve, policy maps."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")  # files only; never needs a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap, LogNorm
from matplotlib.patches import Patch

from mjxpend.config import TrainConfig
from mjxpend.qlearning import vote

ANGLE_COLOR = "#c0392b"
X_COLOR = "#2c6fbb"
Q_COLOR = "#2c6fbb"
LQR_COLOR = "#e67e22"
RAND_COLOR = "#27ae60"
NET_COLOR = "#8e44ad"
ACTION_CMAP = ListedColormap(["#5d8ec9", "#e9a03b"])  # 0 backward, 1 forward
ACTION_NAMES = ("0: move back", "1: move forward")
DPI = 130


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def trajectory(
    episodes: Sequence[tuple[str, np.ndarray]],
    dt: float,
    angle_limit_deg: float,
    x_limit_cm: float,
    title: str,
    path: Path,
) -> Path:
    """Pole tilt (deg) over body displacement (cm) vs time of labelled episodes (L + 1, 4)."""
    fig, (ax_c, ax_x) = plt.subplots(2, 1, figsize=(9, 5.6), sharex=True)
    panels = (
        (ax_c, 2, 180.0 / np.pi, angle_limit_deg, "pole angle c [deg]", "(a) pole angle", "deg"),
        (ax_x, 0, 100.0, x_limit_cm, "body displacement x [cm]", "(b) body displacement", "cm"),
    )
    t_end = dt
    for ax, dim, scale, limit, ylabel, name, unit in panels:
        ax.axhspan(-limit, limit, color="0.93", zorder=0)
        for sign in (-1, 1):
            ax.axhline(sign * limit, color="0.35", lw=1.0, ls="--", zorder=1)
        ax.axhline(0.0, color="0.6", lw=0.6, zorder=1)
        for i, (label, obs) in enumerate(episodes):
            t = np.arange(obs.shape[0]) * dt  # (L + 1,) s
            t_end = max(t_end, t[-1])
            # Thin lines: a minute at 5 ms is 12,000 points per episode.
            ax.plot(t, obs[:, dim] * scale, color=f"C{i}", lw=0.8, label=label, zorder=2)
        ax.set_ylim(-1.25 * limit, 1.25 * limit)
        ax.set_ylabel(ylabel)
        ax.set_title(
            f"{name}; the episode fails outside ±{limit:g} {unit}", loc="left", fontsize=10
        )
        ax.grid(alpha=0.3)
    ax_c.legend(loc="upper right", fontsize=8)
    ax_x.set_xlabel("time [s]")
    ax_x.set_xlim(0.0, t_end)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean over the last ``window`` values at each index (shorter at the start)."""
    csum = np.concatenate([[0.0], np.cumsum(values, dtype=np.float64)])
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (csum[idx] - csum[lo]) / (idx - lo)


def learning_curve(
    records: Sequence[dict[str, Any]],
    window: int,
    target: float,
    title: str,
    path: Path,
) -> Path:
    """Episode returns and their running mean vs episodes, the target and the solve."""
    returns = np.array([r for rec in records for r in rec.get("returns", [])], dtype=float)
    episodes = np.arange(1, len(returns) + 1)
    fig, ax = plt.subplots(figsize=(8, 4.2))
    if len(returns):
        ax.plot(episodes, returns, color="0.75", lw=0.6, label="episode return")
        ax.plot(
            episodes,
            running_mean(returns, window),
            color=Q_COLOR,
            lw=2.0,
            label=f"{window}-episode running mean",
        )
    else:
        ax.text(
            0.5, 0.5, "no completed episodes in metrics.jsonl", ha="center", transform=ax.transAxes
        )
    ax.axhline(target, color="#27ae60", ls="--", lw=1.3, label=f"solved threshold ({target:g})")
    last = records[-1] if records else {}
    if last.get("solved") and last.get("solved_at_episode", -1) > 0:
        at = int(last["solved_at_episode"])
        ax.axvline(at, color="#c0392b", lw=1.3, label=f"solved at episode {at:,}")
    ax.set_xlabel("episode")
    ax.set_ylabel("reward per episode")
    ax.set_xlim(0, max(len(returns), 1))
    ax.set_ylim(0, None)
    ax.grid(alpha=0.3)
    # Below the axes: inside, it would hide the threshold line or the curve's end.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4, fontsize=9, frameon=False)
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def _edges(n: int, half: float, scale: float) -> np.ndarray:
    return np.linspace(-half, half, n + 1) * scale


def _action_panel(
    ax: plt.Axes, action: np.ndarray, edges: tuple[np.ndarray, ...], cells: tuple[int, int]
) -> None:
    """The greedy action (C, W) on the slice, unvisited cells (NaN) in grey."""
    c_edges, w_edges, x_edges, v_edges = edges
    ix, iv = cells
    ax.set_facecolor("0.85")
    ax.pcolormesh(
        w_edges, c_edges, action, cmap=ACTION_CMAP, vmin=0, vmax=1, edgecolors="w", linewidth=0.4
    )
    ax.legend(
        handles=[
            Patch(color=ACTION_CMAP(0), label="0: move back"),
            Patch(color=ACTION_CMAP(1), label="1: move forward"),
            Patch(color="0.85", label="never visited"),
        ],
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),  # where the other panels have their colour bar
        fontsize=8,
        frameon=False,
    )
    ax.set_title(
        f"greedy action at x ∈ [{x_edges[ix]:.2g}, {x_edges[ix + 1]:.2g}] cm, "
        f"v ∈ [{v_edges[iv]:.2g}, {v_edges[iv + 1]:.2g}] cm/s",
        fontsize=10,
    )


def _count_panel(
    fig: plt.Figure,
    ax: plt.Axes,
    data: np.ndarray,
    xe: np.ndarray,
    ye: np.ndarray,
    name: str,
    unit: str = "updates",
) -> None:
    """Visit counts on a log colour scale, unvisited cells in grey."""
    ax.set_facecolor("0.85")
    positive = data[data > 0]
    norm = (
        LogNorm(vmin=max(positive.min(), 1), vmax=max(positive.max(), 2)) if len(positive) else None
    )
    mesh = ax.pcolormesh(
        xe, ye, np.where(data > 0, data, np.nan), cmap="viridis", norm=norm, edgecolors="w",
        linewidth=0.4,
    )  # fmt: skip
    fig.colorbar(mesh, ax=ax, label=f"{unit} (log scale)")
    ax.set_title(name, fontsize=10)


def _finish_maps(fig: plt.Figure, axes: np.ndarray, visited: str, title: str, path: Path) -> Path:
    """The 2 x 2 state maps' axis labels and title (``visited``: the coverage line); save."""
    for ax_m in (axes[0, 0], axes[0, 1], axes[1, 0]):
        ax_m.set_xlabel("pole rate w [deg/s]")
        ax_m.set_ylabel("pole angle c [deg]")
    axes[1, 1].set_xlabel("body velocity v [cm/s]")
    axes[1, 1].set_ylabel("body displacement x [cm]")
    fig.suptitle(f"{title}\n{visited}; outer cells also hold everything beyond the binned range")
    fig.tight_layout()
    return _save(fig, path)


def policy_maps(
    q: np.ndarray,
    visits: np.ndarray,
    bins: tuple[int, ...],
    obs_range: tuple[float, ...],
    title: str,
    path: Path,
) -> Path:
    """Greedy (voted) action on the (c, w) slice at x, v nearest 0, and visit coverage.

    ``q`` and ``visits`` are the K stacked tables (K * S, 2); counts add over tables.
    """
    shape = tuple(bins)
    rows = q.reshape(-1, int(np.prod(shape)), q.shape[-1])  # (K, S, A)
    voted = np.asarray(jax.vmap(vote, in_axes=1)(jnp.asarray(rows)))  # (S,) the policy's
    action_all = voted.reshape(shape)  # (X, V, C, W)
    counts = visits.reshape(-1, *shape, visits.shape[-1]).sum(axis=(0, -1))  # (X, V, C, W)
    # The bin holding x = 0 (and v = 0), as ``discretize`` would index it.
    ix, iv = (min(int(np.floor(0.5 * n)), n - 1) for n in shape[:2])
    action = np.where(counts[ix, iv] > 0, action_all[ix, iv].astype(float), np.nan)  # (C, W)
    c_edges = _edges(shape[2], obs_range[2], 180 / np.pi)  # [deg]
    w_edges = _edges(shape[3], obs_range[3], 180 / np.pi)  # [deg/s]
    x_edges = _edges(shape[0], obs_range[0], 100.0)  # [cm]
    v_edges = _edges(shape[1], obs_range[1], 100.0)  # [cm/s]

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.6))
    _action_panel(axes[0, 0], action, (c_edges, w_edges, x_edges, v_edges), (ix, iv))
    maps = (
        (axes[0, 1], counts[ix, iv], w_edges, c_edges, "visits on the same slice"),
        (axes[1, 0], counts.sum(axis=(0, 1)), w_edges, c_edges, "visits summed over x, v"),
        (axes[1, 1], counts.sum(axis=(2, 3)), v_edges, x_edges, "visits summed over c, w"),
    )
    for ax_m, data, xe, ye, name in maps:
        _count_panel(fig, ax_m, data, xe, ye, name)
    covered = np.count_nonzero(counts) / counts.size
    return _finish_maps(fig, axes, f"{covered:.0%} of {counts.size:,} states visited", title, path)


def _cells(obs: np.ndarray, bins: tuple[int, ...], obs_range: tuple[float, ...]) -> np.ndarray:
    """Cell index per dimension (N, 4) of observations, as ``qlearning.discretize`` bins them."""
    n, r = np.asarray(bins), np.asarray(obs_range)
    return np.clip(np.floor((obs + r) / (2 * r) * n), 0, n - 1).astype(int)


def network_maps(policy: Any, res: Any, title: str, path: Path, layout: Any = None) -> Path:
    """A network's greedy action on the table's (c, w) slice at x, v nearest 0, and coverage.

    The action is the network ``policy``'s (a ``policy.Policy`` of a ``NetworkApply``) at
    the slice's cell centres: ``policy_maps``'s slice of the table ``layout`` (a config
    with ``bins`` and ``obs_range``; the default table's). Beside it the logit margin on a
    fine grid of the same slice, and the states the evaluation ``res`` (an
    ``evaluate.Rollout`` with its trajectory) visited, counted in the table's cells.
    """
    layout = TrainConfig() if layout is None else layout
    apply, params = policy.apply, policy.params
    shape, obs_range = tuple(layout.bins), tuple(layout.obs_range)
    lengths = np.asarray(res.length)  # (E,)
    visited = np.concatenate(
        [np.asarray(res.trajectory[i, : int(n) + 1]) for i, n in enumerate(lengths)]
    )  # (N, 4) every evaluation step, starts included
    ix, iv = (min(int(np.floor(0.5 * n)), n - 1) for n in shape[:2])
    c_edges = _edges(shape[2], obs_range[2], 180 / np.pi)  # [deg]
    w_edges = _edges(shape[3], obs_range[3], 180 / np.pi)  # [deg/s]
    x_edges = _edges(shape[0], obs_range[0], 100.0)  # [cm]
    v_edges = _edges(shape[1], obs_range[1], 100.0)  # [cm/s]
    centre = lambda n, r, i: -r + (i + 0.5) * 2 * r / n  # noqa: E731
    x0, v0 = centre(shape[0], obs_range[0], ix), centre(shape[1], obs_range[1], iv)  # SI

    def slice_obs(nc: int, nw: int) -> np.ndarray:
        c = np.array([centre(nc, obs_range[2], i) for i in range(nc)])
        w = np.array([centre(nw, obs_range[3], i) for i in range(nw)])
        cc, ww = np.meshgrid(c, w, indexing="ij")  # (nc, nw)
        return np.stack([np.full_like(cc, x0), np.full_like(cc, v0), cc, ww], axis=-1)

    def steady(obs: np.ndarray) -> np.ndarray:
        # With --obs-history the network also reads its past steps: here the same state
        # seen H times, the actions between backward and forward (0).
        past = np.concatenate([obs, np.zeros_like(obs[..., :1])], axis=-1)  # (..., 5)
        return np.concatenate([obs, *([past] * apply.history)], axis=-1)  # (..., 4 + 5H)

    grid = jnp.asarray(steady(slice_obs(shape[2], shape[3])), jnp.float32)  # (C, W, F)
    action = np.asarray(jax.vmap(jax.vmap(lambda o: apply(params, o)))(grid)).astype(float)
    fine = jnp.asarray(steady(slice_obs(8 * shape[2], 8 * shape[3])), jnp.float32)  # (8C, 8W, F)
    logits = np.asarray(jax.vmap(jax.vmap(lambda o: apply.logits(params, o)))(fine))
    margin = logits[..., 1] - logits[..., 0]  # (8C, 8W) forward minus backward
    cells = _cells(visited, shape, obs_range)  # (N, 4)
    counts = np.zeros(shape)
    np.add.at(counts, tuple(cells.T), 1)  # (X, V, C, W) evaluation steps per cell

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.6))
    _action_panel(axes[0, 0], action, (c_edges, w_edges, x_edges, v_edges), (ix, iv))
    # A network acts everywhere: no "never visited" cells in its legend.
    axes[0, 0].legend(
        handles=[Patch(color=ACTION_CMAP(a), label=t) for a, t in enumerate(ACTION_NAMES)],
        loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
    )  # fmt: skip
    top = max(float(np.abs(margin).max()), 1e-6)
    fc = _edges(8 * shape[2], obs_range[2], 180 / np.pi)  # [deg]
    fw = _edges(8 * shape[3], obs_range[3], 180 / np.pi)  # [deg/s]
    mesh = axes[0, 1].pcolormesh(fw, fc, margin, cmap="coolwarm", vmin=-top, vmax=top)
    mid = lambda e: 0.5 * (e[1:] + e[:-1])  # noqa: E731
    if margin.min() < 0 < margin.max():
        axes[0, 1].contour(mid(fw), mid(fc), margin, [0.0], colors="k", linewidths=1.0)
    fig.colorbar(mesh, ax=axes[0, 1], label="logit forward − backward")
    axes[0, 1].set_title("the same x, v, finely: the logit margin (black: 0)", fontsize=10)
    maps = (
        (axes[1, 0], counts.sum(axis=(0, 1)), w_edges, c_edges, "evaluation steps over x, v"),
        (axes[1, 1], counts.sum(axis=(2, 3)), v_edges, x_edges, "evaluation steps over c, w"),
    )
    for ax_m, data, xe, ye, name in maps:
        _count_panel(fig, ax_m, data, xe, ye, name, unit="steps")
    covered = np.count_nonzero(counts) / counts.size
    visited = f"the evaluation visited {covered:.0%} of the table's {counts.size:,} cells"
    return _finish_maps(fig, axes, visited, title, path)


def robustness(
    table: Sequence[Any],
    results: dict[str, dict[str, dict[str, list[float]]]],
    episodes: int,
    title: str,
    path: Path,
    log_x: frozenset[str] = frozenset(),
) -> Path:
    """Success rate vs each perturbation factor, one line per controller (``log_x``: log2 axes)."""
    cols = 3
    rows = int(np.ceil(len(table) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False)
    styles = {
        "qlearning": ("Q-learning", Q_COLOR, "o"),
        "lqr": ("LQR baseline", LQR_COLOR, "s"),
        "qlearning_nominal": ("Q-table, nominal training", Q_COLOR, "o"),
        "qlearning_randomized": ("Q-table, --randomize", RAND_COLOR, "D"),
        "lqr_informed": ("LQR re-designed (true params)", LQR_COLOR, "^"),
        "lqr_cells": ("LQR read at cell centres (a table)", LQR_COLOR, "v"),
        "network_randomized": ("network (PPO), --randomize", NET_COLOR, "P"),
        "network": ("network (PPO)", NET_COLOR, "P"),
    }
    dashed = {"lqr_informed", "lqr_cells"}
    for ax, factor in zip(axes.flat, table, strict=False):
        for name, per_factor in results.items():
            label, color, marker = styles.get(name, (name, "0.3", "^"))
            ax.plot(
                factor.values,
                per_factor[factor.name]["success_rate"],
                color=color,
                marker=marker,
                lw=1.6,
                ls="--" if name in dashed else "-",
                alpha=0.8 if name in dashed else 1.0,
                label=label,
            )
        if factor.name in log_x:
            ax.set_xscale("log", base=2)
        ax.axvline(factor.nominal, color="0.5", ls=":", lw=1.0)
        ax.set_ylim(-0.04, 1.04)
        ax.set_xlabel(f"{factor.label} [{factor.unit}]")
        ax.set_ylabel("success rate")
        ax.set_title(factor.label, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(table) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.suptitle(f"{title}\n{episodes} episodes per point; dotted line: nominal value")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    # One legend for all panels, under them, so no curve is hidden.
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
    return _save(fig, path)
