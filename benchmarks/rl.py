"""Do forecasts help an RL driver? PPO on highway-fast with and without predictive features.

    python benchmarks/rl.py [--short] [--features none cv s2tnet] [--seeds 0 1 2]
                            [--timesteps 20000] [--eval-episodes 10] [--json OUT]
                            [--ppo KEY=VALUE ...]

Every feature set trains PPO (``MultiInputPolicy``, same hyper-parameters, same budget) from
each seed on highway-fast-v0 at 2 Hz decisions (``make_highway_env``), then drives
``--eval-episodes`` held-out episodes (reset seeds 10000, 10001, ...; deterministic policy):

* ``none``: only highway-env's Kinematics observation (the wrapper's ``observation`` key,
  the other keys filtered out, so the input is exactly the same as in the others);
* ``cv``, ``s2tnet``, ...: that plus ``PredictiveFeatureWrapper``'s forecasts of the 5
  nearest vehicles from that predictor (a predictor that is not registered, or whose
  weights do not load, is skipped with the reason).

Reported per feature set: mean return, collision rate and episode length of the trained
agents, mean and standard deviation across seeds (each seed's value is its mean over the
evaluation episodes); and the always-IDLE driver on the same episodes for reference. The
JSON also counts each run's evaluation actions (LANE_LEFT, IDLE, LANE_RIGHT, FASTER,
SLOWER), which tells a policy that learned to drive from one that repeats an action.
``--short`` (2 seeds, 1024 steps, 3 episodes) runs in minutes, as a smoke test of the
pipeline; its numbers say nothing about whether forecasts help.
"""

from __future__ import annotations

import argparse
import ast
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import nonnegative_int, positive_int
from s2t_gym.data.highway import make_highway_env
from s2t_gym.predictors import make_predictor
from s2t_gym.wrappers import OBSERVATION_KEY, PredictiveFeatureWrapper

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "rl.json"
SCENARIO = "highway-fast-v0"
EVAL_SEED = 10_000
IDLE = 1
PPO_SETTINGS = {
    "n_steps": 256,
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 5e-4,
    "gamma": 0.8,
    "ent_coef": 0.01,
    "policy_kwargs": {"net_arch": [256, 256]},
}
"""highway-env's suggested PPO settings (gamma 0.8, 10 epochs, 256 x 256 nets) plus a small
entropy bonus: with 5 epochs, 64 x 64 nets and no bonus, 20000 steps gave agents that press
one action in every state."""


def make_env(features: str) -> gym.Env:
    """highway-fast with the wrapper; ``none`` keeps only the env's own observation."""
    predictor = "cv" if features == "none" else features
    env = PredictiveFeatureWrapper(
        make_highway_env(SCENARIO), predictor, score_online=features != "none"
    )
    if features == "none":
        env = gym.wrappers.FilterObservation(env, [OBSERVATION_KEY])
    return env


def drive(env: gym.Env, policy: Any, episodes: int) -> dict[str, float]:
    """Mean return, collision rate and length over the held-out evaluation episodes."""
    returns, crashes, lengths = [], [], []
    actions = [0] * int(env.action_space.n)
    for episode in range(episodes):
        observation, info = env.reset(seed=EVAL_SEED + episode)
        total, steps, done = 0.0, 0, False
        while not done:
            action = policy(observation)
            actions[action] += 1
            observation, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        crashes.append(float(info["crashed"]))
        lengths.append(float(steps))
    return {
        "return": statistics.fmean(returns),
        "collision_rate": statistics.fmean(crashes),
        "episode_length": statistics.fmean(lengths),
        "action_counts": actions,
    }


def train_and_evaluate(
    features: str, seed: int, timesteps: int, episodes: int, ppo: dict[str, Any]
) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    env = make_env(features)
    model = PPO("MultiInputPolicy", env, seed=seed, device="cpu", verbose=0, **ppo)
    # SB3's own logger would leave an empty SB3-<time> folder in the temp dir per run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    train_s = time.perf_counter() - start

    def policy(observation):
        return int(model.predict(observation, deterministic=True)[0])

    scores = drive(make_env(features), policy, episodes)
    return {"seed": seed, "train_seconds": train_s, **scores}


def parse_settings(items: list[str], parser: argparse.ArgumentParser) -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict; values are Python literals (``[256, 256]``, ``0.01``)."""
    settings = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            parser.error(f"--ppo {item!r}: expected KEY=VALUE")
        try:
            settings[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            parser.error(f"--ppo {item!r}: {text!r} is not a Python literal")
    return settings


def summarise(runs: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key in ("return", "collision_rate", "episode_length", "train_seconds"):
        values = [r[key] for r in runs]
        out[f"{key}_mean"] = statistics.fmean(values)
        out[f"{key}_std"] = statistics.stdev(values) if len(values) > 1 else 0.0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", nargs="+", default=["none", "cv", "s2tnet"])
    parser.add_argument("--seeds", nargs="+", type=nonnegative_int, default=None)
    parser.add_argument("--timesteps", type=positive_int, default=None)
    parser.add_argument("--eval-episodes", type=positive_int, default=None)
    parser.add_argument("--short", action="store_true", help="2 seeds, 1024 steps, 3 episodes")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument(
        "--ppo",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="PPO settings over the defaults, e.g. ent_coef=0.01 n_epochs=10 (Python literals)",
    )
    args = parser.parse_args()
    ppo = {**PPO_SETTINGS, **parse_settings(args.ppo, parser)}
    seeds = args.seeds if args.seeds is not None else ([0, 1] if args.short else [0, 1, 2])
    timesteps = args.timesteps if args.timesteps is not None else (1024 if args.short else 20_000)
    episodes = args.eval_episodes if args.eval_episodes is not None else (3 if args.short else 10)

    import torch

    import s2t_gym  # noqa: F401  (registers every shipped predictor)

    torch.set_num_threads(1)
    skipped = {}
    for name in args.features:
        if name != "none":
            try:
                make_predictor(name)
            except (ValueError, OSError, RuntimeError) as error:
                skipped[name] = str(error).splitlines()[0]
    features = [f for f in args.features if f not in skipped]
    start = time.perf_counter()
    results = {"idle": drive(make_env("none"), lambda observation: IDLE, episodes)}
    per_seed: dict[str, list[dict]] = {}
    args.json.parent.mkdir(parents=True, exist_ok=True)

    def save(complete: bool) -> None:
        """Write everything so far (after every run, so a stopped benchmark keeps its runs)."""
        write_json_atomic(
            args.json,
            {
                "machine": machine(),
                "scenario": SCENARIO,
                "timesteps": timesteps,
                "seeds": seeds,
                "eval_episodes": episodes,
                "ppo": ppo,
                "complete": complete,
                "wall_seconds": time.perf_counter() - start,
                "results": results,
                "runs": per_seed,
                "skipped": skipped,
            },
        )

    for name in features:
        per_seed[name] = []
        for seed in seeds:
            run = train_and_evaluate(name, seed, timesteps, episodes, ppo)
            per_seed[name].append(run)
            print(
                f"{name} seed {seed}: return {run['return']:.2f}, collisions "
                f"{run['collision_rate']:.2f}, length {run['episode_length']:.1f} "
                f"({run['train_seconds']:.0f} s training)",
                flush=True,
            )
            save(complete=False)
        results[name] = summarise(per_seed[name])
    wall = time.perf_counter() - start

    print(
        f"\nPPO on {SCENARIO}, {timesteps} steps x seeds {seeds}, {episodes} evaluation "
        f"episodes; mean +- std across seeds; {machine()}; {wall / 60:.1f} min"
    )
    print(f"{'features':<10} {'return':>14} {'collision rate':>15} {'episode length':>15}")
    idle = results["idle"]
    print(
        f"{'idle':<10} {idle['return']:>14.2f} {idle['collision_rate']:>15.2f} "
        f"{idle['episode_length']:>15.1f}   (always IDLE, no training)"
    )
    for name in features:
        r = results[name]
        print(
            f"{name:<10} {r['return_mean']:>7.2f} +- {r['return_std']:<4.2f} "
            f"{r['collision_rate_mean']:>8.2f} +- {r['collision_rate_std']:<4.2f} "
            f"{r['episode_length_mean']:>8.1f} +- {r['episode_length_std']:<4.1f}"
        )
    for name, reason in skipped.items():
        print(f"{name}: skipped ({reason})")
    save(complete=True)


if __name__ == "__main__":
    main()
