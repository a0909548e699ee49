"""How often a heading points where its agent goes, raw and turned by ``heading_offset``.

    python benchmarks/headings.py [--data-dir DIR] [--json OUT]

ApolloScape's headings are turned from the positions' frame by an angle shared within a
scene. For the 45 training files, the 8 held-out files and the official test histories this
prints how many windows get an angle from ``s2t_gym.predictors.frames.heading_offset`` (which
reads the history only), and, where the future is known, the share of agents moving more than
3 m by the last future frame whose heading at the last history frame points within 20
degrees of that future position, raw and turned, by frames seen and category, and the share
whose turned heading points the opposite way (within 20 degrees of it).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from s2t_gym.atomic import write_json_atomic
from s2t_gym.data.apolloscape import load_windows, read_sequence, test_file, train_files
from s2t_gym.data.scenes import HEADING, SceneBatch
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.data.windows import make_test_windows
from s2t_gym.metrics import CATEGORY_TYPES
from s2t_gym.predictors.frames import heading_offset

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "headings.json"
FRAME_GROUPS = {"1": (1, 1), "2-5": (2, 5), "6": (6, 6)}
MOVED_METRES = 3.0
WITHIN = math.radians(20)


def shared_angle(history: torch.Tensor, mask: torch.Tensor) -> float:
    """Median over windows of the mean resultant length of (direction of motion - heading)
    over agents seen in all frames that moved > 5 m (windows with 3 or more): 1 is one angle."""
    moved = history[:, :, -1, :2] - history[:, :, 0, :2]
    chosen = mask.all(dim=2) & (moved.norm(dim=-1) > 5.0)  # (B, N)
    angle = torch.atan2(moved[..., 1], moved[..., 0]) - history[:, :, -1, HEADING]
    unit = torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1) * chosen[..., None]
    count = chosen.sum(dim=1)
    length = unit.sum(dim=1).norm(dim=-1) / count.clamp(min=1)
    enough = count >= 3
    return float(length[enough].median()) if enough.any() else float("nan")


def heading_agreement(windows: SceneBatch) -> dict:
    """Windows with an angle; per frames-seen group and category: agents and the share of
    headings pointing their way raw, turned, and turned but reversed."""
    history = torch.from_numpy(windows.history)
    mask = torch.from_numpy(windows.history_mask)
    offset = heading_offset(history[..., :2], history[..., HEADING], mask)
    result = {
        "windows": windows.batch_size,
        "with_angle": float((offset != 0).float().mean()),
        "shared_angle": shared_angle(history, mask),
    }
    if not windows.future_mask.any():
        return result
    ahead = torch.from_numpy(windows.future[:, :, -1]) - history[:, :, -1, :2]
    goes = mask[:, :, -1] & torch.from_numpy(windows.future_mask[:, :, -1])
    goes &= ahead.norm(dim=-1) > MOVED_METRES
    direction = torch.atan2(ahead[..., 1], ahead[..., 0])
    heading = history[:, :, -1, HEADING]
    frames = mask.sum(dim=2)
    category = torch.from_numpy(windows.category)

    def share(chosen: torch.Tensor, turn: torch.Tensor | float) -> float:
        error = (direction - heading - turn + math.pi) % (2 * math.pi) - math.pi
        return float((error.abs()[chosen] < WITHIN).float().mean())

    for group, (fewest, most) in FRAME_GROUPS.items():
        for name, types in CATEGORY_TYPES.items():
            chosen = goes & (frames >= fewest) & (frames <= most)
            chosen &= torch.isin(category, torch.tensor(types))
            result[f"{group}/{name}"] = {
                "agents": int(chosen.sum()),
                "raw": share(chosen, 0.0),
                "turned": share(chosen, offset[:, None]),
                "reversed": share(chosen, offset[:, None] + math.pi),
            }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None, help="default: $S2T_APOLLOSCAPE_DIR")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    files = train_files(args.data_dir)
    sets = {
        "training files": [f for f in files if f.name not in VALIDATION_FILES],
        "held-out files": [f for f in files if f.name in VALIDATION_FILES],
    }
    results = {name: heading_agreement(load_windows(chosen)) for name, chosen in sets.items()}
    test = make_test_windows(read_sequence(test_file(args.data_dir)))
    results["official test histories"] = heading_agreement(test)
    print(f"{machine()}; agents moving > {MOVED_METRES:g} m; heading within 20 degrees")
    for name, result in results.items():
        print(
            f"{name}: {result['windows']} windows, {result['with_angle']:.3f} with an angle, "
            f"shared angle {result['shared_angle']:.4f}"
        )
        for group in FRAME_GROUPS:
            cells = [
                f"{category} {row['raw']:.2f} -> {row['turned']:.2f}, "
                f"{row['reversed']:.2f} reversed ({row['agents']})"
                for category in CATEGORY_TYPES
                if (row := result.get(f"{group}/{category}"))
            ]
            if cells:
                print(f"  seen {group:>3}: " + "; ".join(cells))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.json, {"machine": machine(), "results": results})


if __name__ == "__main__":
    main()
