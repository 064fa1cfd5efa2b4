"""A Gymnasium-API agent in numpy on mjxpend's vector env: cross-entropy search of a linear policy.

Only Gymnasium's API is used: ``gymnasium.make_vec`` (the vector entry point: N envs as
one MJX program), ``reset(seed=...)`` and ``step`` with numpy in and out, and the
SAME_STEP autoreset (an env that ends starts its next episode in the same step; the
last observation is in ``info["final_obs"]``). Each generation scores one candidate
policy ``a = [w · obs > 0]`` per env on one episode and keeps the best tenth.

    pip install -e '.[gym]'
    python examples/gymnasium_agent.py --robot model2
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import mjxpend.envs  # noqa: F401  (registers mjxpend/Model1-v0 and mjxpend/Model2-v0)
from mjxpend.choices import ROBOTS
from mjxpend.envs import GYM_IDS

# Observation scales (x [m], v [m/s], c [rad], w [rad/s]): weights act on unit-sized inputs.
OBS_SCALE = np.array([0.04, 0.1, 0.07, 0.3])


def linear_actions(w: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Actions (N,) int64 of the linear policies ``w`` (N, 4) at observations (N, 4)."""
    return (np.einsum("nd,nd->n", w, obs / OBS_SCALE) > 0).astype(np.int64)


def episode_lengths(
    env: gymnasium.vector.VectorEnv, w: np.ndarray, seed: int, steps: int
) -> np.ndarray:
    """Steps (N,) each env's first episode lasted under its policy (``steps`` if it held)."""
    obs, _ = env.reset(seed=seed)
    alive = np.ones(env.num_envs, dtype=bool)  # (N,) still in its first episode
    length = np.zeros(env.num_envs, dtype=np.int64)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(linear_actions(w, obs))
        length += alive
        # SAME_STEP: an ended env already shows its next start; that episode is not scored.
        alive &= ~(terminated | truncated)
        if not alive.any():
            break
    return length


def main(argv: list[str] | None = None) -> int:
    """Search, then report the best policy's 500-step success on fresh starts."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="model2", choices=ROBOTS)
    p.add_argument("--num-envs", type=int, default=64, help="candidates per generation")
    p.add_argument("--generations", type=int, default=8)
    p.add_argument("--steps", type=int, default=500, help="episode length scored")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    env = gymnasium.make_vec(GYM_IDS[args.robot], num_envs=args.num_envs, max_steps=args.steps)
    rng = np.random.default_rng(args.seed)
    mean, std = np.zeros(4), np.ones(4)
    elite_n = max(2, args.num_envs // 10)
    t0 = time.perf_counter()
    for gen in range(args.generations):
        w = mean + std * rng.standard_normal((args.num_envs, 4))  # (N, 4) candidates
        length = episode_lengths(env, w, args.seed + gen * args.num_envs, args.steps)
        elite = w[np.argsort(length)[-elite_n:]]  # (elite_n, 4)
        mean, std = elite.mean(axis=0), elite.std(axis=0) + 0.05
        print(f"generation {gen}: best {length.max()} steps, mean {length.mean():.0f}")
    # The mean policy in every env, on starts no generation saw.
    final = episode_lengths(env, np.tile(mean, (args.num_envs, 1)), 10**6, args.steps)
    env.close()
    print(f"policy w = {np.round(mean, 3).tolist()}: {np.mean(final >= args.steps):.2f} of "
          f"{args.num_envs} fresh episodes held {args.steps} steps "
          f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
