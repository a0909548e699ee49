"""The type every source of scenes shares: a ``Sequence``, one row per (frame, object).

A row holds a frame id, an object id, the object's category (``CATEGORIES``), its global
x, y (m), length, width (m) and heading (rad). A sequence file writes each row as one line
of ``COLUMNS``, with z and height besides. Rows are validated like a file's wherever they
come from (a file, a simulator): every invalid row is an error naming the sequence, the
line (the row, counted from 1, for a sequence built in memory) and the field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from s2t_gym.data.scenes import CATEGORIES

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
"""The fields of a sequence file's line, in order: the columns of ``Sequence.from_table``."""
_INTEGER_COLUMNS = ("frame_id", "object_id", "object_type")


class DataFormatError(ValueError):
    """A sequence file is malformed; the message names the file, line and field."""

    @classmethod
    def at(cls, name: str, line_number: int, message: str) -> DataFormatError:
        """The error for line ``line_number`` of the sequence ``name``."""
        return cls(f"{name}, line {line_number}: {message}")


@dataclass(frozen=True)
class Sequence:
    """All rows of one sequence, one row per (frame, object)."""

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
        columns |= {"x": position[:, 0], "y": position[:, 1], "z": zeros, "height": zeros}
        table = np.column_stack([columns[key] for key in COLUMNS])
        return Sequence.from_table(name, table, np.arange(1, rows + 1))

    @staticmethod
    def from_table(name: str, table: np.ndarray, line_numbers: np.ndarray) -> Sequence:
        """Validate a (R, len(COLUMNS)) float64 table of rows into a sequence.

        ``line_numbers`` (R,) int: each row's line, for the error messages.
        """
        finite = np.isfinite(table)
        if not finite.all():
            row, index = np.argwhere(~finite)[0]
            raise DataFormatError.at(
                name,
                int(line_numbers[row]),
                f"field {COLUMNS[index]}: {table[row, index]} is not finite",
            )
        column = dict(zip(COLUMNS, table.T, strict=True))  # views, (R,) each
        for field in _INTEGER_COLUMNS:
            values = column[field]
            bad = np.flatnonzero(values != np.round(values))
            if bad.size:
                raise DataFormatError.at(
                    name,
                    int(line_numbers[bad[0]]),
                    f"field {field}: {values[bad[0]]} is not an integer",
                )
            # Beyond 2**53 a float64 no longer holds every integer: two ids could read as one.
            huge = np.flatnonzero(np.abs(values) >= 2**53)
            if huge.size:
                raise DataFormatError.at(
                    name,
                    int(line_numbers[huge[0]]),
                    f"field {field}: {values[huge[0]]:.0f} is 2**53 or beyond",
                )
        object_type = column["object_type"].astype(np.int64)
        unknown = np.flatnonzero(~np.isin(object_type, CATEGORIES))
        if unknown.size:
            raise DataFormatError.at(
                name,
                int(line_numbers[unknown[0]]),
                f"field object_type: unknown type {object_type[unknown[0]]}, expected one of "
                f"{', '.join(map(str, CATEGORIES))}",
            )
        for field in ("length", "width"):
            negative = np.flatnonzero(column[field] < 0)
            if negative.size:
                raise DataFormatError.at(
                    name,
                    int(line_numbers[negative[0]]),
                    f"field {field}: {column[field][negative[0]]} is negative",
                )
        turned = np.flatnonzero(np.abs(column["heading"]) > 2 * np.pi)
        if turned.size:
            raise DataFormatError.at(
                name,
                int(line_numbers[turned[0]]),
                f"field heading: {column['heading'][turned[0]]} is beyond 2 pi; headings are "
                "radians",
            )
        frame_id = column["frame_id"].astype(np.int64)
        object_id = column["object_id"].astype(np.int64)
        key = np.stack([frame_id, object_id], axis=1)
        order = np.lexsort((object_id, frame_id))
        sorted_key = key[order]
        repeated = np.flatnonzero((sorted_key[1:] == sorted_key[:-1]).all(axis=1))
        if repeated.size:
            first, second = sorted(line_numbers[order[[repeated[0], repeated[0] + 1]]])
            raise DataFormatError.at(
                name,
                int(second),
                f"fields frame_id, object_id: duplicate row for frame "
                f"{sorted_key[repeated[0], 0]}, object {sorted_key[repeated[0], 1]} (first at "
                f"line {first})",
            )
        return Sequence(
            name=name,
            frame_id=frame_id,
            object_id=object_id,
            object_type=object_type,
            position=np.column_stack([column["x"], column["y"]]),
            length=column["length"].copy(),
            width=column["width"].copy(),
            heading=column["heading"].copy(),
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
