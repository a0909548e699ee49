"""ApolloScape trajectory files: parsing, validation and windowing into ``SceneBatch``.

A sequence file has one line per object per frame, space separated::

    frame_id object_id object_type x y z length width height heading

Types: 1 small vehicle, 2 big vehicle, 3 pedestrian, 4 cyclist, 5 others; frames are 0.5 s
apart. Every malformed line is an error naming the file, the line and the field.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s2t_gym.data.scenes import (
    CATEGORIES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    NUM_FEATURES,
    WINDOW_STEPS,
    SceneBatch,
)

COLUMNS = (
    "frame_id",
    "object_id",
    "object_type",
    "x",
    "y",
    "z",
    "length",
    "width",
    "height",
    "heading",
)
_INTEGER_COLUMNS = (0, 1, 2)
DATA_DIR_VARIABLE = "S2T_APOLLOSCAPE_DIR"
TRAIN_SUBDIR = "prediction_train"
TEST_FILE = Path("prediction_test") / "prediction_test.txt"

logger = logging.getLogger(__name__)


class DataFormatError(ValueError):
    """A sequence file is malformed; the message names the file, line and field."""


@dataclass(frozen=True)
class Sequence:
    """All rows of one sequence file, one row per (frame, object)."""

    name: str
    frame_id: np.ndarray
    """(R,) int64."""
    object_id: np.ndarray
    """(R,) int64."""
    object_type: np.ndarray
    """(R,) int64, one of ``CATEGORIES``."""
    position: np.ndarray
    """(R, 2) float64, global x, y in metres."""
    length: np.ndarray
    """(R,) float64, metres."""
    width: np.ndarray
    """(R,) float64, metres."""
    heading: np.ndarray
    """(R,) float64, radians."""

    @property
    def num_rows(self) -> int:
        return int(self.frame_id.shape[0])

    def take(self, rows: np.ndarray) -> Sequence:
        """The sequence of the rows ``rows`` only (indices into every column)."""
        columns = {
            f.name: getattr(self, f.name)[rows]
            for f in dataclasses.fields(self)
            if f.name != "name"
        }
        return Sequence(name=self.name, **columns)

    @staticmethod
    def from_columns(
        name: str,
        frame_id: np.ndarray,
        object_id: np.ndarray,
        object_type: np.ndarray,
        position: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        heading: np.ndarray,
    ) -> Sequence:
        """Build a sequence from in-memory columns (e.g. a simulator), validated like a file.

        ``position`` is (R, 2); every other column is (R,).
        """
        columns = {
            "frame_id": frame_id,
            "object_id": object_id,
            "object_type": object_type,
            "length": length,
            "width": width,
            "heading": heading,
        }
        columns = {key: np.asarray(value, np.float64) for key, value in columns.items()}
        rows = columns["frame_id"].shape[0] if columns["frame_id"].ndim == 1 else -1
        position = np.asarray(position, np.float64)
        for key, value in {**columns, "position": position}.items():
            expected = (rows, 2) if key == "position" else (rows,)
            if rows < 0 or value.shape != expected:
                raise ValueError(
                    f"{name}: column {key} has shape {value.shape}, expected "
                    f"{expected if rows >= 0 else '(R,)'} (R rows, one per frame and object)"
                )
        zeros = np.zeros(rows)
        table = np.column_stack(
            [
                columns["frame_id"],
                columns["object_id"],
                columns["object_type"],
                position,
                zeros,
                columns["length"],
                columns["width"],
                zeros,
                columns["heading"],
            ]
        )
        return _sequence_from_table(name, table, np.arange(1, rows + 1))


def _parse_error(path: str, line_number: int, message: str) -> DataFormatError:
    return DataFormatError(f"{path}, line {line_number}: {message}")


def _locate_bad_token(path: str, lines: list[str], numbers: np.ndarray) -> DataFormatError:
    for line, number in zip(lines, numbers, strict=True):
        tokens = line.split()
        if len(tokens) != len(COLUMNS):
            return _parse_error(
                path,
                int(number),
                f"expected {len(COLUMNS)} fields ({' '.join(COLUMNS)}), got {len(tokens)}",
            )
        for column, token in zip(COLUMNS, tokens, strict=True):
            try:
                float(token)
            except ValueError:
                return _parse_error(path, int(number), f"field {column}: {token!r} is not a number")
    return DataFormatError(f"{path}: could not parse the file")


def parse_sequence_text(text: str, name: str) -> Sequence:
    """Parse the text of a sequence file; ``name`` is used in error messages."""
    if not text.strip():
        raise DataFormatError(f"{name}: the file is empty; expected lines of {' '.join(COLUMNS)}")
    try:
        table = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        table = None
    lines_in_text = text.count("\n") + (not text.endswith("\n"))
    if table is not None and table.shape == (lines_in_text, len(COLUMNS)):
        # No blank line: row i is line i + 1 (the common case, without a loop over lines).
        return _sequence_from_table(name, table, np.arange(1, len(table) + 1))
    lines = text.splitlines()
    numbers = np.array([i for i, line in enumerate(lines, 1) if line.strip()], np.int64)
    if table is None or table.shape != (numbers.size, len(COLUMNS)):
        raise _locate_bad_token(name, [lines[i - 1] for i in numbers], numbers)
    return _sequence_from_table(name, table, numbers)


def _sequence_from_table(name: str, table: np.ndarray, numbers: np.ndarray) -> Sequence:
    finite = np.isfinite(table)
    if not finite.all():
        row, column = np.argwhere(~finite)[0]
        raise _parse_error(
            name, int(numbers[row]), f"field {COLUMNS[column]}: {table[row, column]} is not finite"
        )
    for column in _INTEGER_COLUMNS:
        values = table[:, column]
        bad = np.flatnonzero(values != np.round(values))
        if bad.size:
            raise _parse_error(
                name,
                int(numbers[bad[0]]),
                f"field {COLUMNS[column]}: {values[bad[0]]} is not an integer",
            )
        # Beyond 2**53 a float64 no longer holds every integer: two ids could read as one.
        huge = np.flatnonzero(np.abs(values) >= 2**53)
        if huge.size:
            raise _parse_error(
                name,
                int(numbers[huge[0]]),
                f"field {COLUMNS[column]}: {values[huge[0]]:.0f} is 2**53 or beyond",
            )
    object_type = table[:, 2].astype(np.int64)
    unknown = np.flatnonzero(~np.isin(object_type, CATEGORIES))
    if unknown.size:
        raise _parse_error(
            name,
            int(numbers[unknown[0]]),
            f"field object_type: unknown type {object_type[unknown[0]]}, expected one of "
            f"{', '.join(map(str, CATEGORIES))}",
        )
    for column in (6, 7):
        negative = np.flatnonzero(table[:, column] < 0)
        if negative.size:
            raise _parse_error(
                name,
                int(numbers[negative[0]]),
                f"field {COLUMNS[column]}: {table[negative[0], column]} is negative",
            )
    turned = np.flatnonzero(np.abs(table[:, 9]) > 2 * np.pi)
    if turned.size:
        raise _parse_error(
            name,
            int(numbers[turned[0]]),
            f"field heading: {table[turned[0], 9]} is beyond 2 pi; headings are radians",
        )
    frame_id = table[:, 0].astype(np.int64)
    object_id = table[:, 1].astype(np.int64)
    key = np.stack([frame_id, object_id], axis=1)
    order = np.lexsort((object_id, frame_id))
    sorted_key = key[order]
    repeated = np.flatnonzero((sorted_key[1:] == sorted_key[:-1]).all(axis=1))
    if repeated.size:
        first, second = sorted(numbers[order[[repeated[0], repeated[0] + 1]]])
        raise _parse_error(
            name,
            int(second),
            f"fields frame_id, object_id: duplicate row for frame {sorted_key[repeated[0], 0]}, "
            f"object {sorted_key[repeated[0], 1]} (first at line {first})",
        )
    return Sequence(
        name=name,
        frame_id=frame_id,
        object_id=object_id,
        object_type=object_type,
        position=table[:, 3:5].copy(),
        length=table[:, 6].copy(),
        width=table[:, 7].copy(),
        heading=table[:, 9].copy(),
    )


def read_sequence(path: str | os.PathLike[str]) -> Sequence:
    """Read and validate one ApolloScape sequence file (training or test)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise DataFormatError(f"{path}: cannot read the file ({error.strerror})") from error
    return parse_sequence_text(text, str(path))


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The ApolloScape folder: ``data_dir``, else ``$S2T_APOLLOSCAPE_DIR``.

    The folder holds ``prediction_train/`` and ``prediction_test/``.
    """
    chosen = data_dir if data_dir is not None else os.environ.get(DATA_DIR_VARIABLE)
    if chosen is None:
        raise FileNotFoundError(
            f"no ApolloScape folder given: pass --data-dir DIR (data_dir= in Python) or set "
            f"{DATA_DIR_VARIABLE}"
        )
    path = Path(chosen)
    if not (path / TRAIN_SUBDIR).is_dir() and not (path / TEST_FILE).is_file():
        raise FileNotFoundError(
            f"{path}: not an ApolloScape folder (expected {TRAIN_SUBDIR}/ or {TEST_FILE})"
        )
    return path


def train_files(data_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """All training sequence files, sorted by name."""
    folder = resolve_data_dir(data_dir) / TRAIN_SUBDIR
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"{folder}: no sequence files (*.txt)")
    return files


def select_files(
    data_dir: str | os.PathLike[str] | None, names: Iterable[str] | None = None
) -> list[Path]:
    """Training files by name (``result_9048_1_frame.txt`` or its stem), or all of them.

    A name that is not a training file's is read as a path to a file of one's own; files of
    one's own alone need no ApolloScape folder.
    """
    if names is not None:
        names = list(names)
    try:
        files = train_files(data_dir)
    except FileNotFoundError as error:
        missing = [name for name in names or () if not Path(name).is_file()]
        if not names:
            raise
        if missing:
            reason = _not_a_file(missing[0])
            if not Path(missing[0]).is_dir():
                reason += f"; a training sequence's name needs the ApolloScape folder ({error})"
            raise FileNotFoundError(reason) from None
        files = []
    if names is None:
        return files
    by_name = {f.name: f for f in files} | {f.stem: f for f in files}
    chosen: list[Path] = []  # the files
    named_by: dict[Path, str] = {}  # the name that chose each (resolved) one
    for name in names:
        if name in by_name:
            path = by_name[name]
        elif Path(name).is_file():
            path = Path(name)
        elif Path(name).is_dir():
            raise FileNotFoundError(_not_a_file(name))
        else:
            raise FileNotFoundError(
                f"{name}: no such training sequence; names look like {files[0].name}"
            )
        if path.resolve() in named_by:
            raise ValueError(
                f"{name}: the file {named_by[path.resolve()]!r} is named already; "
                "name each file once"
            )
        named_by[path.resolve()] = name
        chosen.append(path)
    return chosen


def _not_a_file(name: str) -> str:
    if Path(name).is_dir():
        return f"{name}: a folder; name the sequence files in it"
    return f"{name}: no such file"


def test_file(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The official test histories ``prediction_test/prediction_test.txt``."""
    path = resolve_data_dir(data_dir) / TEST_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the official test file is missing")
    return path


def _gather(sequence: Sequence, window_frames: np.ndarray) -> SceneBatch:
    """Cut windows out of a sequence; ``window_frames`` is (W, WINDOW_STEPS) frame ids."""
    objects, object_index = np.unique(sequence.object_id, return_inverse=True)
    # One grid row per frame id in use, not per frame of the range: gaps cost nothing.
    frame_ids = np.unique(np.concatenate([sequence.frame_id, window_frames.ravel()]))
    grid = np.full((frame_ids.size, objects.size), -1, np.int64)
    grid[np.searchsorted(frame_ids, sequence.frame_id), object_index] = np.arange(sequence.num_rows)
    rows = grid[np.searchsorted(frame_ids, window_frames)]  # (W, WINDOW_STEPS, M)
    in_history = (rows[:, :HISTORY_STEPS] >= 0).any(axis=1)  # (W, M)
    width = max(int(in_history.sum(axis=1).max()), 1)
    # Stable sort puts each window's agents first, in order of object id.
    slots = np.argsort(~in_history, axis=1, kind="stable")[:, :width]  # (W, N)
    used = np.take_along_axis(in_history, slots, axis=1)  # (W, N)
    rows = np.take_along_axis(rows, slots[:, None, :], axis=2).transpose(0, 2, 1)  # (W, N, T)
    present = (rows >= 0) & used[:, :, None]
    safe = np.where(present, rows, 0)

    history_mask = present[:, :, :HISTORY_STEPS]
    future_mask = present[:, :, HISTORY_STEPS:]
    position = sequence.position[safe]  # (W, N, T, 2)
    weights = history_mask[:, :, -1]
    offset = np.zeros((rows.shape[0], 2))
    count = weights.sum(axis=1)
    has_any = count > 0
    offset[has_any] = (position[:, :, HISTORY_STEPS - 1] * weights[:, :, None]).sum(axis=1)[
        has_any
    ] / count[has_any, None]
    fallback = ~has_any
    if fallback.any():
        seen = history_mask[fallback]
        offset[fallback] = (position[fallback, :, :HISTORY_STEPS] * seen[..., None]).sum(
            axis=(1, 2)
        ) / np.maximum(seen.sum(axis=(1, 2)), 1)[:, None]  # a window with no agent stays at 0
    local = position  # centred in place: the global positions are not needed any more
    local -= offset[:, None, None, :]

    history = np.zeros(history_mask.shape + (NUM_FEATURES,), np.float32)
    h = slice(0, HISTORY_STEPS)
    history[..., 0:2] = local[:, :, h]
    history[..., 2] = sequence.length[safe[:, :, h]]
    history[..., 3] = sequence.width[safe[:, :, h]]
    history[..., 4] = sequence.heading[safe[:, :, h]]
    history[..., 5] = sequence.object_type[safe[:, :, h]]
    history *= history_mask[..., None]

    types = np.where(present, sequence.object_type[safe], 0)
    last_seen = HISTORY_STEPS - 1 - np.argmax(history_mask[:, :, ::-1], axis=2)
    category = np.take_along_axis(types[:, :, :HISTORY_STEPS], last_seen[..., None], axis=2)[..., 0]
    future = np.multiply(local[:, :, HISTORY_STEPS:], future_mask[..., None], dtype=np.float32)
    return SceneBatch(
        history=history,
        history_mask=history_mask,
        category=np.where(used, category, 0).astype(np.int64),
        future=future,
        future_mask=future_mask,
        future_category=types[:, :, HISTORY_STEPS:].astype(np.int64),
        agent_mask=used,
        agent_id=np.where(used, objects[slots], -1).astype(np.int64),
        frame_id=window_frames.astype(np.int64),
        offset=offset,
        source=np.array([sequence.name] * rows.shape[0], dtype=object),
    )


def make_windows(sequence: Sequence, stride: int = 1) -> SceneBatch:
    """Every window of 6 history + 6 future consecutive frames, starting every ``stride`` frames.

    Windows are cut over the file's frame-id range, so every window has all twelve frames;
    a file shorter than twelve frames gives an empty batch. A window whose six history frames
    hold no row has nothing to predict and is skipped, with a warning naming the gap.
    """
    if stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    frames = np.unique(sequence.frame_id)
    first, last = int(frames[0]), int(frames[-1])
    # The starts whose history holds a row, found from the rows, so that a long gap (a
    # pause, or a mistyped frame id) is never walked frame by frame.
    starts = np.unique(frames[:, None] - np.arange(HISTORY_STEPS)[None, :])
    starts = starts[(starts >= first) & (starts <= last - WINDOW_STEPS + 1)]
    starts = starts[(starts - first) % stride == 0]
    every = len(range(first, last - WINDOW_STEPS + 2, stride))
    if starts.size < every:
        gap = np.argmax(np.diff(frames))
        logger.warning(
            "%s: %d of its %d windows skipped, their history frames hold no row (e.g. none "
            "between frames %d and %d)",
            sequence.name,
            every - starts.size,
            every,
            frames[gap],
            frames[gap + 1],
        )
    if starts.size == 0:
        return SceneBatch.empty()
    return _gather(sequence, starts[:, None] + np.arange(WINDOW_STEPS)[None, :])


def make_test_windows(sequence: Sequence) -> SceneBatch:
    """The official test file's scenes: runs of 6 consecutive history frames each.

    The 6 frame ids after each run's last frame are the ones to predict (no ground truth).
    """
    frames = np.unique(sequence.frame_id)
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    blocks = []
    for run in np.split(frames, breaks):
        if run.size % HISTORY_STEPS:
            raise DataFormatError(
                f"{sequence.name}: frames {run[0]}..{run[-1]} form a run of {run.size} frames, "
                f"not a multiple of {HISTORY_STEPS} history frames"
            )
        blocks.append(run.reshape(-1, HISTORY_STEPS))
    history = np.concatenate(blocks)
    future = history[:, -1:] + np.arange(1, FUTURE_STEPS + 1)[None, :]
    windows = np.concatenate([history, future], axis=1)  # (W, WINDOW_STEPS)
    # Each block from its own rows: one grid would span every frame and object of the file
    # (10 000 frames by 6 000 objects for the official one).
    order = np.argsort(sequence.frame_id, kind="stable")
    starts = np.searchsorted(sequence.frame_id[order], windows[:, 0], side="left")
    stops = np.searchsorted(sequence.frame_id[order], windows[:, -1], side="right")
    return SceneBatch.concatenate(
        [
            _gather(sequence.take(order[start:stop]), block[None])
            for block, start, stop in zip(windows, starts, stops, strict=True)
        ]
    )


def played_backwards(sequence: Sequence) -> Sequence:
    """The sequence run backwards in time and mirrored (x -> -x): new traffic for training.

    Backwards alone would put right-hand traffic on the left of its road; the mirror puts it
    back on the right, and a right turn stays a right turn. Headings follow both: theta ->
    pi - theta (mirror), + pi (motion reversed) = -theta.
    """
    frames = sequence.frame_id.max() + sequence.frame_id.min() - sequence.frame_id
    return Sequence(
        name=sequence.name,
        frame_id=frames,
        object_id=sequence.object_id,
        object_type=sequence.object_type,
        position=sequence.position * np.array([-1.0, 1.0]),
        length=sequence.length,
        width=sequence.width,
        heading=-sequence.heading,
    )


def load_windows(
    files: Iterable[str | os.PathLike[str]], stride: int = 1, backwards: bool = False
) -> SceneBatch:
    """Read, validate and window several sequence files into one batch.

    ``backwards``: also every window of each file ``played_backwards`` (twice the windows).
    """
    sequences = [read_sequence(f) for f in files]
    if backwards:
        sequences += [played_backwards(s) for s in sequences]
    batches = [make_windows(s, stride) for s in sequences]
    batches = [b for b in batches if b.batch_size] or [SceneBatch.empty()]
    return SceneBatch.concatenate(batches)
