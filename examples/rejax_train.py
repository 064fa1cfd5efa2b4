"""A learner nobody here wrote, unchanged, on mjxpend's gymnax environment: rejax's PPO or DQN.

rejax's own training loop runs jitted end to end (``jax.jit(algo.train)``); mjxpend
supplies only the environment: ``MjxpendGymnax`` behind ``legacy_step_api``, because
rejax 0.1.3 unpacks gymnax 0.x's five-value ``step`` (gymnax 1.x's own environments
fail in it the same way). The evaluation afterwards is mjxpend's ``eval.py`` rollout on
its starts (key ``jax.random.key(0)``, tilt U(±1°), rate U(±2°/s)), so its numbers sit
beside ``python eval.py DIR --seconds 60 --init-angle-deg 1 --episodes 100``'s.

    pip install -e '.[gym]' rejax==0.1.3
    python examples/rejax_train.py --robot model2 --algo ppo --json ppo_model2.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# isort: off
import mjxpend  # noqa: F401  (its XLA flags and compile-cache default before JAX starts)

# isort: on
import jax
import jax.numpy as jnp

try:
    import rejax
except ImportError:
    sys.exit("this example needs rejax: pip install rejax==0.1.3")

from mjxpend import env as envlib
from mjxpend import evaluate
from mjxpend.choices import ROBOTS
from mjxpend.config import validate_env
from mjxpend.envs import MjxpendGymnax, legacy_step_api
from mjxpend.task import EnvConfig

EVAL_KEY_SEED = 0  # eval.py's --seed default: the same 100 starts


def make_algo(args: argparse.Namespace) -> Any:
    """rejax's ``PPO`` or ``DQN`` on the gymnax env, configured only through its options."""
    env = MjxpendGymnax(args.robot)  # 60 s training episodes, as train.py's default
    common = dict(
        env=legacy_step_api(env),
        env_params=env.default_params,
        total_timesteps=args.total_timesteps,
        eval_freq=args.total_timesteps // args.progress_prints,
        skip_initial_evaluation=True,
        gamma=args.gamma,
        learning_rate=args.learning_rate,
        normalize_observations=True,  # x is in cm, c in hundredths of a rad
        normalize_rewards=True,  # returns near 1 / (1 - gamma): a critic starting at 0 lags
        agent_kwargs={"hidden_layer_sizes": (64, 64)},
    )
    if args.algo == "ppo":
        algo = rejax.PPO.create(
            **common, num_envs=args.num_envs, num_steps=64, num_epochs=4, num_minibatches=8
        )
    else:
        algo = rejax.DQN.create(
            **common, num_envs=args.num_envs, buffer_size=131_072, fill_buffer=8_192,
            batch_size=256, target_update_freq=1, polyak=0.995, exploration_fraction=0.2,
        )  # fmt: skip

    def progress(algo: Any, ts: Any, rng: jax.Array) -> jax.Array:
        """rejax's callback hook: a progress line instead of its 128-episode evaluation."""
        jax.debug.print("[rejax] {} transitions", ts.global_step)
        return ts.global_step

    return algo.replace(eval_callback=progress)


def greedy(algo: Any, ts: Any) -> Callable[[jax.Array], jax.Array]:
    """The trained network's greedy action for an observation (4,) (no sampling)."""

    def act(obs: jax.Array) -> jax.Array:
        x = algo.normalize_obs(ts.obs_rms_state, obs)[None]  # (1, 4), as its make_act does
        if isinstance(algo, rejax.PPO):
            scores = algo.actor.apply(
                ts.actor_ts.params, x, method=lambda m, o: m.action_logits(m.features(o))
            )
        else:
            scores = algo.agent.apply(ts.q_ts.params, x)  # Q-values (1, 2)
        return jnp.argmax(scores[0]).astype(jnp.int32)

    return act


def evaluate_policy(policy: Callable[[jax.Array], jax.Array], args: argparse.Namespace) -> dict:
    """eval.py's rollout: ``--episodes`` starts of key(0), ``--seconds`` long, nominal physics."""
    control_dt = float(envlib.make_params(EnvConfig(robot=args.robot)).control_dt)
    steps = evaluate.horizon_steps(args.seconds, control_dt)
    cfg = validate_env(
        EnvConfig(robot=args.robot, max_steps=steps, init_angle_deg=args.init_angle_deg)
    )
    params = envlib.make_params(cfg)
    run = jax.jit(lambda key: evaluate.rollout(policy, params, key, args.episodes, steps))
    res = jax.block_until_ready(run(jax.random.key(EVAL_KEY_SEED)))
    return evaluate.summarize(res, control_dt)


def main(argv: list[str] | None = None) -> int:
    """Train with rejax, evaluate with mjxpend's rollout, print and optionally save JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="model2", choices=ROBOTS)
    p.add_argument("--algo", default="ppo", choices=("ppo", "dqn"))
    p.add_argument("--total-timesteps", type=int, default=3_072_000)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--gamma", type=float, default=0.995)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--progress-prints", type=int, default=8)
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    p.add_argument("--seconds", type=float, default=60.0, help="evaluation horizon")
    p.add_argument("--init-angle-deg", type=float, default=1.0, help="evaluation start tilt")
    p.add_argument("--json", type=Path, help="write the result here")
    args = p.parse_args(argv)
    algo = make_algo(args)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    train = jax.jit(algo.train).lower(key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, _ = jax.block_until_ready(train(key))
    train_s = time.perf_counter() - t0
    transitions = int(ts.global_step)
    print(f"[rejax] {args.algo}: {transitions:,} transitions in {train_s:.1f} s "
          f"({transitions / train_s:,.0f}/s) after a {compile_s:.1f} s compile")  # fmt: skip
    t0 = time.perf_counter()
    summary = evaluate_policy(greedy(algo, ts), args)
    result = {
        "learner": f"rejax {importlib.metadata.version('rejax')} {args.algo.upper()}",
        "robot": args.robot,
        "seed": args.seed,
        "transitions": transitions,
        "compile_s": compile_s,
        "train_s": train_s,
        "transitions_per_s": transitions / train_s,
        "eval_s": time.perf_counter() - t0,
        "config": {k: v for k, v in vars(args).items() if k != "json"},
        "eval": summary,
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
