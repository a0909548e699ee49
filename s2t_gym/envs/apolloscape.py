"""The ApolloScape source: one episode walks one sequence file, window by window."""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s2t_gym.data.apolloscape import read_sequence, select_files, test_file
from s2t_gym.data.highway import recorded_scenario
from s2t_gym.data.scenes import BIG_VEHICLE, CATEGORIES, SMALL_VEHICLE, WINDOW_STEPS, SceneBatch
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.data.windows import make_test_windows, make_windows
from s2t_gym.envs.config import PredictionConfig, check_int
from s2t_gym.envs.source import EpisodeTooShort

SPLITS = ("all", "train", "validation", "test")


@dataclass(frozen=True)
class ApolloScapeConfig(PredictionConfig):
    """Options of ``s2t_gym/ApolloScape-v0`` (and the fields of ``PredictionConfig``)."""

    data_dir: str | None = None
    """Folder holding prediction_train/ and prediction_test/; None: $S2T_APOLLOSCAPE_DIR."""
    files: tuple[str, ...] | None = None
    """Sequence files to draw episodes from (names, stems or paths); None: the split's files."""
    stride: int = 1
    """Frames between the starts of consecutive windows of an episode."""
    split: str = "all"
    """'all' 53 training files, 'train' the 45 outside 'validation' (the held-out
    ``VALIDATION_FILES``), or 'test' (the official test file, no ground truth)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = type(self).__name__
        object.__setattr__(self, "stride", check_int(owner, "stride", self.stride, 1))
        if self.split not in SPLITS:
            # An abbreviation ("val") names its split; else the nearest spelling.
            close = [s for s in SPLITS if s.startswith(str(self.split))]
            close = close or difflib.get_close_matches(str(self.split), SPLITS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{owner}.split: expected one of {', '.join(SPLITS)}, got {self.split!r}{hint}"
            )
        if self.data_dir is not None:
            if not isinstance(self.data_dir, (str, os.PathLike)):
                raise TypeError(f"{owner}.data_dir: expected a path or None, got {self.data_dir!r}")
            object.__setattr__(self, "data_dir", os.fspath(self.data_dir))
        if self.files is not None:
            if isinstance(self.files, (str, os.PathLike)):
                raise TypeError(
                    f"{owner}.files: expected a list of file names, got the single value "
                    f"{self.files!r}; write files=[{os.fspath(self.files)!r}]"
                )
            files = tuple(os.fspath(f) for f in self.files)
            if not files:
                raise ValueError(f"{owner}.files: got an empty list; pass None for all files")
            if self.split != "all":
                raise ValueError(
                    f"{owner}.files: files={list(files)} are chosen by name, split="
                    f"{self.split!r} by its own list; give one of the two"
                )
            object.__setattr__(self, "files", files)
        if self.split == "test" and self.stride != 1:
            raise ValueError(
                f"{owner}.stride: the test split's windows are its file's blocks, so a stride of "
                f"{self.stride} has no meaning there; leave it at 1"
            )

    def make_source(self) -> ApolloScapeSource:
        return ApolloScapeSource(self)


class ApolloScapeSource:
    """Episodes of ApolloScape sequence files (``SceneSource``).

    A training or validation episode is every window of one file, ``stride`` frames apart; a
    test episode is every 6-frame history block of the official test file (no ground truth).
    Files are read on first use and kept in memory.
    """

    name = "apolloscape"
    categories: tuple[int, ...] = CATEGORIES

    def __init__(self, config: ApolloScapeConfig) -> None:
        self.config = config
        if config.split == "test":
            paths = [test_file(config.data_dir)]
        else:
            paths = select_files(config.data_dir, config.files)
            if config.files is None and config.split != "all":
                _check_split_files(config.split, paths)
                held_out = config.split == "validation"
                paths = [p for p in paths if (p.name in VALIDATION_FILES) == held_out]
        self.paths: tuple[Path, ...] = tuple(paths)
        if all(recorded_scenario(p) for p in self.paths):
            # Recordings of highway-env traffic (``s2t-gym record``) hold vehicles only.
            self.categories = (SMALL_VEHICLE, BIG_VEHICLE)
        file_names = [p.name for p in self.paths]
        # Two files of one name (recordings in two folders) are each named by their path.
        self._names = tuple(p.name if file_names.count(p.name) == 1 else str(p) for p in self.paths)
        self._by_name = {str(p): p for p in self.paths}
        for name, path in zip(self._names, self.paths, strict=True):
            if name == path.name:
                self._by_name |= {path.name: path, path.stem: path}
        self._windows: dict[Path, SceneBatch] = {}

    def episodes(self) -> tuple[str, ...]:
        """The file names (paths where two share a name), in the order given (sorted by name
        by default)."""
        return self._names

    def sample_episode(self, rng: np.random.Generator, episode: str | None = None) -> SceneBatch:
        if episode is None:
            path = self.paths[int(rng.integers(len(self.paths)))]
        else:
            path = self._lookup(episode)
        if path not in self._windows:
            self._windows[path] = self._load(path)
        return self._windows[path]

    def _lookup(self, episode: str) -> Path:
        key = os.fspath(episode)
        if key in self._by_name:
            return self._by_name[key]
        names = self.episodes()
        close = difflib.get_close_matches(key, names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"episode {key!r} is not one of this env's {len(names)} files{hint} "
            f"(e.g. {names[0]!r}; see env.unwrapped.source.episodes())"
        )

    def _load(self, path: Path) -> SceneBatch:
        sequence = read_sequence(path)
        if self.config.split == "test":
            return make_test_windows(sequence)
        windows = make_windows(sequence, self.config.stride)
        if windows.batch_size == 0:
            frames = int(sequence.frame_id.max() - sequence.frame_id.min() + 1)
            raise EpisodeTooShort(
                f"{path}: spans {frames} frames, fewer than the {WINDOW_STEPS} of one window; "
                "it has no episode to play"
            )
        return windows


def _check_split_files(split: str, paths: list[Path]) -> None:
    """Raise unless ``paths`` hold the files ``split`` divides: ApolloScape's, by name."""
    held = [p.name for p in paths]
    missing = [name for name in VALIDATION_FILES if name not in held]
    if missing:
        raise FileNotFoundError(
            f"split={split!r} divides ApolloScape's 53 training files, and the folder "
            f"lacks {len(missing)} of the {len(VALIDATION_FILES)} it holds out ({missing[0]}, "
            f"...; it holds {held[0]}, ...); choose its files with files=[...] (--files)"
        )
