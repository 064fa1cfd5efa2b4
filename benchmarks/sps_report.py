"""Reporting side of the CPU benchmark: markdown tables and a plot of an ``sps.py`` result.

``sps.py`` measures and calls ``write`` for its ``--md`` and ``--plot``; this script
re-renders a saved result without measuring anything:

python benchmarks/sps_report.py results/sps.json --md results/sps.md --plot results/sps.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import common

Row = dict[str, Any]


def by_n(rows: list[Row], n: int) -> Row | None:
    """The row of ``rows`` measured at ``n`` envs, or None."""
    return next((r for r in rows if r["num_envs"] == n), None)


def _group_physics(runs: list[Row]) -> list[tuple[str, list[Row]]]:
    """The batched peer's runs grouped by physics backend, in first-seen order."""
    kinds = list(dict.fromkeys(r["physics"] for r in runs))
    return [(k, [r for r in runs if r["physics"] == k]) for k in kinds]


def _rate(rows: list[Row], n: int) -> float | None:
    """Control steps per second of the row for ``n`` envs, if measured."""
    row = by_n(rows, n)
    return None if row is None else row["control_steps_per_s"]


def _batch_table(result: dict[str, Any]) -> str:
    """Every engine at every batch size, with the per-batch ratios and compile time."""
    s = result["settings"]
    rows = []
    for n in s["num_envs"]:
        phys, ctrl = by_n(result["mjx_physics"], n), by_n(result["mjx_control"], n)
        train, roll = by_n(result["train"], n), by_n(result["rollout"], n)
        ratio = by_n(result["ratios"]["per_num_envs"], n)
        procs = by_n(result.get("mjx_physics_procs", []), n)
        rows.append(
            [
                str(n),
                common.fmt(phys["physics_steps_per_s"]),
                common.fmt(None if procs is None else procs["physics_steps_per_s"]),
                common.fmt(roll["physics_steps_per_s"]),
                common.fmt(ctrl["control_steps_per_s"]),
                common.fmt(train["control_steps_per_s"]),
                common.fmt(_rate(result.get("train_one_core", []), n)),
                common.fmt(ratio["train_all_cores_vs_one"], 2),
                common.fmt(ratio["train_vs_native_peer"], 2),
                common.fmt(ratio["mjx_vs_rollout"], 2),
                common.fmt(ratio["mjx_procs_vs_rollout"], 2),
                common.fmt(train["compile_s"], 1),
            ]
        )
    header = [
        "num envs",
        "MJX physics steps/s",
        f"MJX physics, {s['procs']} processes",
        f"rollout ({s['rollout_threads']} thr) physics steps/s",
        "MJX env control steps/s",
        "train control steps/s (every core)",
        "train, one core",
        "every core / one",
        "train / native peer",
        "MJX / rollout",
        f"MJX {s['procs']} proc / rollout",
        "train compile s",
    ]
    return common.md_table(header, rows)


def _peer_section(result: dict[str, Any]) -> list[str]:
    """The one-env native peer's figure and the batched peer's runs per backend."""
    native, batched = result["native_peer"], result["native_batched_peer"]
    rows = [
        [
            physics,
            str(runs[0]["threads"]),
            ", ".join(common.fmt(r["control_steps_per_s"]) for r in runs),
            common.fmt(max(r["control_steps_per_s"] for r in runs)),
        ]
        for physics, runs in _group_physics(batched["runs"])
    ]
    return [
        "",
        f"Native peer (mj_step + numpy Q-learning, 1 env): "
        f"{common.fmt(native['control_steps_per_s'])} control steps/s "
        f"({common.fmt(native['physics_steps_per_s'])} physics steps/s).",
        "",
        "Native batched peer (NativeTrainer, numpy Q-learning, the training step's config), "
        f"{batched['num_envs']} envs:",
        "",
        common.md_table(["physics", "threads", "control steps/s (each run)", "best"], rows),
    ]


def _headline_section(result: dict[str, Any]) -> list[str]:
    """The headline ratios, the paired ones beside their separate-block figures."""
    n, procs = result["ratio_num_envs"], result["settings"]["procs"]
    return [
        "",
        f"**ratio_train_vs_native_peer** ({n} envs): {result['ratio_train_vs_native_peer']:.2f}  ",
        f"**ratio_train_vs_native_batched_peer** ({n} envs, paired): "
        f"{result['ratio_train_vs_native_batched_peer']:.2f} (separate blocks: "
        f"{result['ratio_train_vs_native_batched_peer_blocks']:.2f})  ",
        f"**ratio_train_all_cores_vs_one** ({n} envs, paired): "
        f"{common.fmt(result.get('ratio_train_all_cores_vs_one'), 2)} (separate blocks: "
        f"{common.fmt(result.get('ratio_train_all_cores_vs_one_blocks'), 2)})  ",
        f"**ratio_mjx_vs_rollout** ({n} envs): {result['ratio_mjx_vs_rollout']:.2f}  ",
        f"**ratio_mjx_procs_vs_rollout** ({n} envs, {procs} processes): "
        f"{common.fmt(result['ratio_mjx_procs_vs_rollout'], 2)}",
    ]


def _paired_section(result: dict[str, Any]) -> list[str]:
    """The paired rounds: each headline ratio's median and its range over the rounds."""
    paired = result["paired"]
    keys = ("ratio_train_vs_native_batched_peer", "ratio_train_all_cores_vs_one")
    rows = []
    for key in keys:
        rounds = paired["rounds_" + key.removeprefix("ratio_")]
        rows.append([key, f"{paired[key]:.2f}", f"{min(rounds):.2f}", f"{max(rounds):.2f}"])
    return [
        "",
        f"Paired rounds ({paired['rounds']} rounds at {paired['num_envs']} envs, one call of "
        f"{paired['steps_per_call']} steps of each engine per round, in turn; the native "
        f"peer on `{paired['native_batched_peer_physics']}`): each headline ratio is the "
        "median of its per-round ratios.",
        "",
        common.md_table(["ratio", "median", "lowest round", "highest round"], rows),
    ]


def _first_step_section(result: dict[str, Any]) -> list[str]:
    """Time to the first training step in fresh processes, if measured."""
    fs = result.get("first_step")
    if not fs:
        return []
    keys = ("import_s", "lower_s", "compile_s", "to_first_step_s", "process_wall_s")
    rows = [
        [mode, *(common.fmt(fs[mode][k], 1) for k in keys)]
        for mode in ("no_cache", "cache_cold", "cache_warm")
    ]
    header = ["cache", "import s", "lower s", "compile s", "to first step s", "process s"]
    return [
        "",
        f"## Time to first training step ({fs['num_envs']} envs, fresh process)",
        "",
        common.md_table(header, rows),
    ]


def _time_to_solve_section(result: dict[str, Any]) -> list[str]:
    """``train.py``'s time to solve per robot, if measured."""
    tts = result.get("time_to_solve")
    if not tts:
        return []
    robots = [k for k, v in tts.items() if isinstance(v, dict)]  # beside num_envs, extra_args
    rows = [
        [
            robot,
            str(tts[robot]["solved"]),
            common.fmt(tts[robot]["solved_wall_s"], 1),
            common.fmt(tts[robot]["compile_s"], 1),
            common.fmt(tts[robot]["wall_s"], 1),
        ]
        for robot in robots
    ]
    return [
        "",
        f"## Time to solve (train.py, {tts['num_envs']} envs)",
        "",
        common.md_table(["robot", "solved", "solved wall s", "compile s", "wall s"], rows),
    ]


def to_markdown(result: dict[str, Any]) -> str:
    """The benchmark as markdown tables."""
    s = result["settings"]
    parts = [
        f"# mjxpend CPU benchmark ({s['robot']})",
        "",
        common.machine_md(result["machine"]),
        "",
        f"Control step = {s['substeps']} physics steps of {s['timestep_s'] * 1e3:g} ms; "
        f"{s['steps']} control steps per timed call; median of {s['repeats']} repeats "
        "after one warm-up call.",
        "",
        _batch_table(result),
        *_peer_section(result),
        *_headline_section(result),
        *_paired_section(result),
        *_first_step_section(result),
        *_time_to_solve_section(result),
    ]
    return "\n".join(parts) + "\n"


def plot(result: dict[str, Any], path: str | Path) -> None:
    """PNG: physics and control steps/s versus number of envs, one line per engine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["settings"]
    fig, (ax_p, ax_c) = plt.subplots(1, 2, figsize=(11, 4.2))
    # (label, rows, marker style, colour); one colour per engine across both panels.
    series_p = [
        ("MJX mjx.step", result["mjx_physics"], "o-", "C0"),
        (f"MJX mjx.step, {s['procs']} processes", result.get("mjx_physics_procs", []), "o--", "C4"),
        ("MJX env.step", result["mjx_control"], "s-", "C1"),
        (f"mujoco.rollout ({s['rollout_threads']} thr)", result["rollout"], "^-", "C2"),
    ]
    series_c = [
        ("MJX env.step", result["mjx_control"], "s-", "C1"),
        ("training step (every core)", result["train"], "D-", "C3"),
        ("training step, one core", result.get("train_one_core", []), "d--", "C3"),
    ]
    for ax, series, unit in ((ax_p, series_p, "physics"), (ax_c, series_c, "control")):
        for label, rows, style, colour in series:
            pts = [(n, by_n(rows, n)) for n in s["num_envs"]]
            pts = [(n, row[f"{unit}_steps_per_s"]) for n, row in pts if row is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), style, color=colour, label=label)
    native, nb = result["native_peer"], result["native_batched_peer"]
    batched_label = f"native batched peer ({nb['physics']}, {nb['threads']} thr)"
    for ax, unit in ((ax_p, "physics"), (ax_c, "control")):
        ax.axhline(native[f"{unit}_steps_per_s"], ls="--", c="k", label="native peer (1 env)")
        ax.plot([nb["num_envs"]], [nb[f"{unit}_steps_per_s"]], "kP", ms=9, label=batched_label)
    for ax, title in ((ax_p, "physics steps/s"), (ax_c, "control steps/s")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("num envs")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    # The CPU the result was measured on, not the one rendering it.
    cpu = result["machine"].get("cpu_model") or common.cpu_model()
    fig.suptitle(f"mjxpend CPU benchmark, {s['robot']}, {cpu}")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(result: dict[str, Any], md: str | Path | None, png: str | Path | None) -> None:
    """Write the markdown to ``md`` and the plot to ``png``, each when given."""
    if md:
        Path(md).parent.mkdir(parents=True, exist_ok=True)
        Path(md).write_text(to_markdown(result))
    if png:
        plot(result, png)


def build_parser() -> argparse.ArgumentParser:
    """Command line of the report: a saved result in, markdown and plot out."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("json", help="a result JSON written by sps.py --json")
    p.add_argument("--md", default=None, help="write the markdown here (default: print it)")
    p.add_argument("--plot", default=None, help="write the PNG plot here")
    return p


def main(argv: list[str] | None = None) -> int:
    """Re-render a saved ``sps.py`` result as markdown and plot."""
    args = build_parser().parse_args(argv)
    result = json.loads(Path(args.json).read_text())
    write(result, args.md, args.plot)
    if not args.md:
        print(to_markdown(result), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
