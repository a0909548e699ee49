"""Do weights learned on one highway-env scenario carry over to the others?

    python benchmarks/highway_scenarios.py [--scenarios highway-v0 merge-v0 ...]
        [--episodes 40] [--seed 900] [--predictors cv s2tnet:highway ...] [--json OUT]

Records ``--episodes`` episodes of every scenario (seeds ``--seed``, +1, ...; the shipped
``highway`` weights were trained on highway-fast-v0's seeds 0-79, ``highway-mix`` on those
and on seeds 0-149 of merge, roundabout and intersection, never 900 or above) and scores
every predictor on all their windows with the official metric. The JSON is written after
each scenario. The traffic has
only vehicles, so ADEv and FDEv are the columns. A predictor is ``NAME`` or
``NAME:CHECKPOINT`` (a file, or shipped weights: ``highway``, ``highway-mix``,
``apolloscape``). Episodes shorter than one window (12 frames, an early crash) are skipped;
a warning names them.
"""

from __future__ import annotations

import argparse
import datetime
import sys
import tempfile
import time
from pathlib import Path

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import nonnegative_int, positive_int
from s2t_gym.data.apolloscape import write_sequence
from s2t_gym.data.highway import check_scenario, record_episodes
from s2t_gym.envs import PredictionEnv
from s2t_gym.evaluation import evaluate
from s2t_gym.predictors import make_predictor

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "highway_scenarios.json"
SCENARIOS = ["highway-fast-v0", "highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"]
PREDICTORS = [
    "cv",
    "s2tnet:highway",
    "s2tnet:highway-mix",
    "grip:highway",
    "s2tnet:apolloscape",
    "grip:apolloscape",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=SCENARIOS)
    parser.add_argument("--episodes", type=positive_int, default=40)
    parser.add_argument("--seed", type=nonnegative_int, default=900)
    parser.add_argument("--predictors", nargs="+", default=PREDICTORS)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    try:
        for scenario in args.scenarios:
            check_scenario(scenario)
        predictors = {spec: make_predictor(*spec.split(":", 1)) for spec in args.predictors}
    except (ValueError, OSError) as error:
        parser.error(str(error))
    start = time.perf_counter()
    scores: dict[str, dict[str, dict[str, float]]] = {}
    windows: dict[str, int] = {}
    for scenario in args.scenarios:
        with tempfile.TemporaryDirectory() as folder:
            recordings = Path(folder) / "prediction_train"
            recordings.mkdir()
            for sequence in record_episodes(scenario, args.episodes, args.seed):
                write_sequence(sequence, recordings / f"{sequence.name}.txt")
            # One env for every predictor: its source reads each recording once.
            env = PredictionEnv("apolloscape", data_dir=folder)
            scores[scenario] = {}
            for spec, predictor in predictors.items():
                result = evaluate(predictor, env, batched=True, progress=False).result()
                scores[scenario][spec] = {key: result[key] for key in ("ADEv", "FDEv")}
                windows[scenario] = result["windows"]
            env.close()
        print(f"{scenario}: {windows[scenario]} windows", flush=True)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(
            args.json,
            {
                "machine": machine(),
                "date": datetime.date.today().isoformat(),
                "episodes": args.episodes,
                "seed": args.seed,
                "windows": windows,
                "scores": scores,
            },
        )
    print(f"\n| predictor | {' | '.join(f'{s} ADEv / FDEv' for s in args.scenarios)} |")
    print(f"| --- |{' --- |' * len(args.scenarios)}")
    for spec in predictors:
        cells = (f"{scores[s][spec]['ADEv']:.4f} / {scores[s][spec]['FDEv']:.4f}" for s in scores)
        print(f"| {spec} | {' | '.join(cells)} |")
    print(f"| windows | {' | '.join(str(windows[s]) for s in scores)} |")
    minutes = (time.perf_counter() - start) / 60
    print(f"\n{args.episodes} episodes from seed {args.seed}; {machine()}; {minutes:.1f} min")


if __name__ == "__main__":
    main()
