"""Cost of PredictiveFeatureWrapper over the bare highway-env step, per predictor.

    python benchmarks/wrapper_speed.py [--predictors cv s2tnet] [--scenario highway-fast-v0]
                                       [--episodes 6] [--untrained] [--compile]
                                       [--threads 1] [--json OUT]

The wrapped env's own highway-env step is timed inside each wrapped step (a timing layer
between the two), so the overhead (wrapped step / bare step - 1, on total time) compares
the very same simulated traffic, and the machine's load hits both sides alike. A second
bare env stepping in lockstep gives the same ratio from medians as a cross-check. The env
runs at the 2 Hz frames the wrapper needs (simulation_frequency 10); the ego drives with
the "headway" policy. Goal for ``cv``: <= 10 %. A learned predictor loads the weights the
wrapper loads for its name (those trained on highway-env traffic, where shipped); with
``--untrained`` one without shipped weights is timed with freshly initialised ones (the
same computation, meaningless forecasts), labelled so. With ``--compile`` the learned
predictors run through ``predictor.compile()``, timed after one untimed warm-up episode
(compiling included), whose wall time is printed. Torch runs ``--threads`` threads
(default 1: one scene at a time gains nothing measurable from a second).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import positive_int
from s2t_gym.data.highway import ego_action, make_highway_env
from s2t_gym.predictors import Predictor, make_predictor, predictor_class
from s2t_gym.predictors.learned import LearnedPredictor
from s2t_gym.wrappers import PredictiveFeatureWrapper

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "wrapper_speed.json"


class StepTimer(gym.Wrapper):
    """Records how long each ``step`` of the env below takes."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seconds: list[float] = []

    def step(self, action):
        start = time.perf_counter()
        result = self.env.step(action)
        self.seconds.append(time.perf_counter() - start)
        return result


def lockstep(predictor: Predictor, scenario: str, episodes: int, threads: int) -> dict[str, float]:
    """Step times of the wrapped env, of its own inner env, and of a bare twin."""
    import torch

    torch.set_num_threads(threads)
    twin = make_highway_env(scenario)
    inner = StepTimer(make_highway_env(scenario))
    wrapped = PredictiveFeatureWrapper(inner, predictor)
    twin_s, wrapped_s = [], []
    for episode in range(episodes):
        twin.reset(seed=episode)
        wrapped.reset(seed=episode)
        done = False
        while not done:
            action = ego_action(twin, "headway")
            start = time.perf_counter()
            _, _, terminated, truncated, _ = twin.step(action)
            middle = time.perf_counter()
            wrapped.step(action)
            twin_s.append(middle - start)
            wrapped_s.append(time.perf_counter() - middle)
            done = terminated or truncated
    inner_s = inner.seconds
    return {
        "steps": len(wrapped_s),
        "bare_step_ms": 1e3 * sum(inner_s) / len(inner_s),
        "wrapped_step_ms": 1e3 * sum(wrapped_s) / len(wrapped_s),
        "wrapper_ms_per_step": 1e3 * (sum(wrapped_s) - sum(inner_s)) / len(wrapped_s),
        "overhead_percent": 100 * (sum(wrapped_s) / sum(inner_s) - 1),
        "twin_median_step_ms": 1e3 * statistics.median(twin_s),
        "overhead_percent_vs_twin_medians": 100
        * (statistics.median(wrapped_s) / statistics.median(twin_s) - 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictors", nargs="+", default=["cv", "s2tnet"])
    parser.add_argument("--scenario", default="highway-fast-v0")
    parser.add_argument("--episodes", type=positive_int, default=6)
    parser.add_argument("--untrained", action="store_true", help="time missing weights fresh")
    parser.add_argument("--compile", action="store_true", help="learned predictors compiled")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()

    import s2t_gym  # noqa: F401  (registers every shipped predictor)

    rows = {}
    for name in args.predictors:
        label = name
        try:
            predictor = make_predictor(name, traffic="highway")
        except FileNotFoundError as error:
            if not args.untrained:
                print(f"{name}: skipped ({str(error).splitlines()[0]})")
                continue
            predictor, label = predictor_class(name)(), f"{name} (untrained)"
        except ValueError as error:
            print(f"{name}: skipped ({str(error).splitlines()[0]})")
            continue
        if args.compile and isinstance(predictor, LearnedPredictor):
            predictor.compile()
            start = time.perf_counter()
            lockstep(predictor, args.scenario, 1, args.threads)
            print(f"{name}: compiled, warm-up episode {time.perf_counter() - start:.0f} s")
            label += " (compiled)"
        rows[label] = lockstep(predictor, args.scenario, args.episodes, args.threads)
    print(
        f"{args.scenario}, {args.episodes} episodes in lockstep, means (vs twin: medians); "
        f"{machine()}"
    )
    print(
        f"{'predictor':<20} {'steps':>6} {'bare ms':>8} {'wrapped ms':>11} {'wrapper ms':>11} "
        f"{'overhead':>9} {'vs twin':>8}"
    )
    for name, row in rows.items():
        print(
            f"{name:<20} {row['steps']:>6} {row['bare_step_ms']:>8.2f} "
            f"{row['wrapped_step_ms']:>11.2f} {row['wrapper_ms_per_step']:>11.3f} "
            f"{row['overhead_percent']:>8.1f}% {row['overhead_percent_vs_twin_medians']:>7.1f}%"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        args.json,
        {
            "machine": machine(),
            "scenario": args.scenario,
            "episodes": args.episodes,
            "threads": args.threads,
            **rows,
        },
    )


if __name__ == "__main__":
    main()
