"""ApolloScape trajectory files: reading, writing and finding them, and their windows.

A sequence file has one line per object per frame, space separated (``COLUMNS``)::

    frame_id object_id object_type x y z length width height heading

Types: 1 small vehicle, 2 big vehicle, 3 pedestrian, 4 cyclist, 5 others; frames are 0.5 s
apart. Every malformed line is an error naming the file, the line and the field.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from s2t_gym.atomic import write_text_atomic
from s2t_gym.data.scenes import SceneBatch
from s2t_gym.data.sequence import COLUMNS, DataFormatError, Sequence, played_backwards
from s2t_gym.data.windows import make_windows

DATA_DIR_VARIABLE = "S2T_APOLLOSCAPE_DIR"
TRAIN_SUBDIR = "prediction_train"
TEST_FILE = Path("prediction_test") / "prediction_test.txt"


def _locate_bad_token(path: str, lines: list[str], numbers: np.ndarray) -> DataFormatError:
    for line, number in zip(lines, numbers, strict=True):
        tokens = line.split()
        if len(tokens) != len(COLUMNS):
            return DataFormatError.at(
                path,
                int(number),
                f"expected {len(COLUMNS)} fields ({' '.join(COLUMNS)}), got {len(tokens)}",
            )
        for column, token in zip(COLUMNS, tokens, strict=True):
            try:
                float(token)
            except ValueError:
                return DataFormatError.at(
                    path, int(number), f"field {column}: {token!r} is not a number"
                )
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
        return Sequence.from_table(name, table, np.arange(1, len(table) + 1))
    lines = text.splitlines()
    numbers = np.array([i for i, line in enumerate(lines, 1) if line.strip()], np.int64)
    if table is None or table.shape != (numbers.size, len(COLUMNS)):
        raise _locate_bad_token(name, [lines[i - 1] for i in numbers], numbers)
    return Sequence.from_table(name, table, numbers)


def read_sequence(path: str | os.PathLike[str]) -> Sequence:
    """Read and validate one ApolloScape sequence file (training or test)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise DataFormatError(f"{path}: cannot read the file ({error.strerror})") from error
    return parse_sequence_text(text, str(path))


def format_sequence(sequence: Sequence) -> str:
    """The sequence as ApolloScape text: ``frame object type x y z length width height heading``.

    Rows are sorted by frame then object; z and height, which a ``Sequence`` does not keep,
    are 0; values have the dataset's 3 decimals.
    """
    order = np.lexsort((sequence.object_id, sequence.frame_id))
    lines = [
        f"{f} {o} {t} {x:.3f} {y:.3f} 0.000 {length:.3f} {width:.3f} 0.000 {h:.3f}\n"
        for f, o, t, (x, y), length, width, h in zip(
            sequence.frame_id[order].tolist(),
            sequence.object_id[order].tolist(),
            sequence.object_type[order].tolist(),
            sequence.position[order].tolist(),
            sequence.length[order].tolist(),
            sequence.width[order].tolist(),
            sequence.heading[order].tolist(),
            strict=True,
        )
    ]
    # "-0.000" and "0.000" would make otherwise equal recordings differ byte for byte.
    return "".join(lines).replace("-0.000", "0.000")


def write_sequence(sequence: Sequence, path: str | os.PathLike[str]) -> Path:
    """Write ``sequence`` as an ApolloScape file (atomically) that ``read_sequence`` loads."""
    return write_text_atomic(path, format_sequence(sequence))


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
