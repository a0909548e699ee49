"""The ApolloScape loader on the real shared data and on each kind of malformed file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from s2t_gym.data import (
    DataFormatError,
    SceneBatch,
    Sequence,
    load_windows,
    make_test_windows,
    make_windows,
    played_backwards,
    read_sequence,
    resolve_data_dir,
    select_files,
    train_files,
)
from s2t_gym.data import test_file as official_test_file
from s2t_gym.data.scenes import HISTORY_STEPS, WINDOW_STEPS
from s2t_gym.data.splits import VALIDATION_FILES

# A few files of different sizes, for the checks that compare against the raw numbers.
SAMPLE_FILES = ("result_9048_1_frame.txt", "result_9050_2_frame.txt", "result_9063_3_frame.txt")

GOOD_LINE = "10 7 1 1.5 2.5 0.0 4.0 2.0 1.5 0.25"


@pytest.fixture(scope="module")
def raw_tables(data_dir: Path) -> dict[str, np.ndarray]:
    """Every training file as plain numbers, read independently of the loader."""
    return {f.name: np.loadtxt(f, ndmin=2) for f in train_files(data_dir)}


def test_all_training_files_load(data_dir: Path, raw_tables: dict[str, np.ndarray]) -> None:
    files = train_files(data_dir)
    assert len(files) == 53
    for path in files:
        sequence = read_sequence(path)
        raw = raw_tables[path.name]
        assert sequence.num_rows == len(raw)
        np.testing.assert_array_equal(sequence.frame_id, raw[:, 0])
        np.testing.assert_array_equal(sequence.object_id, raw[:, 1])
        np.testing.assert_array_equal(sequence.position, raw[:, 3:5])
        np.testing.assert_array_equal(sequence.heading, raw[:, 9])


@pytest.mark.parametrize("stride", [1, 3])
def test_window_counts(data_dir: Path, raw_tables: dict[str, np.ndarray], stride: int) -> None:
    expected = 0
    for raw in raw_tables.values():
        frames = int(raw[:, 0].max() - raw[:, 0].min() + 1)
        expected += max(0, (frames - WINDOW_STEPS) // stride + 1)
    batch = load_windows(train_files(data_dir), stride=stride)
    assert batch.batch_size == expected
    steps = np.diff(batch.frame_id, axis=1)
    assert (steps == 1).all()
    if stride == 1:
        assert expected == 5010


def test_validation_split_names_real_files(data_dir: Path) -> None:
    assert len(select_files(data_dir, VALIDATION_FILES)) == 8
    stems = select_files(data_dir, [Path(n).stem for n in VALIDATION_FILES])
    assert [p.name for p in stems] == list(VALIDATION_FILES)


def test_a_training_file_name_is_not_shadowed_by_a_file_of_the_working_folder(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    name = VALIDATION_FILES[0]
    (tmp_path / name).write_text(GOOD_LINE + "\n")
    own = tmp_path / "my_recording.txt"
    own.write_text(GOOD_LINE + "\n")
    monkeypatch.chdir(tmp_path)
    chosen = select_files(data_dir, [name, str(own)])
    assert chosen == [data_dir / "prediction_train" / name, own]


def _lookup(raw: np.ndarray, frames: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """Indices of the raw rows for (frame, object) pairs; every pair must exist."""
    scale = int(raw[:, 1].max()) + 1
    keys = raw[:, 0].astype(np.int64) * scale + raw[:, 1].astype(np.int64)
    order = np.argsort(keys)
    wanted = frames * scale + objects
    found = order[np.searchsorted(keys, wanted, sorter=order)]
    np.testing.assert_array_equal(keys[found], wanted)
    return found


@pytest.mark.parametrize("name", SAMPLE_FILES)
def test_windows_match_the_raw_rows(
    data_dir: Path, raw_tables: dict[str, np.ndarray], name: str
) -> None:
    raw = raw_tables[name]
    batch = make_windows(read_sequence(data_dir / "prediction_train" / name))
    b, n, t = np.nonzero(np.concatenate([batch.history_mask, batch.future_mask], axis=2))
    rows = _lookup(raw, batch.frame_id[b, t], batch.agent_id[b, n])
    local = np.concatenate([batch.history[..., :2], batch.future], axis=2)[b, n, t]
    # The only rounding is the float32 local coordinate: within half a float32 ulp of it.
    exact_local = raw[rows, 3:5] - batch.offset[b]
    tolerance = 0.5 * np.spacing(np.abs(exact_local).astype(np.float32)).astype(np.float64)
    assert (np.abs(local.astype(np.float64) - exact_local) <= tolerance).all()
    np.testing.assert_allclose(local + batch.offset[b], raw[rows, 3:5], rtol=0, atol=1e-4)
    history = t < HISTORY_STEPS
    features = batch.history[b[history], n[history], t[history]]
    np.testing.assert_allclose(features[:, 2:5], raw[rows[history]][:, [6, 7, 9]], rtol=1e-6)
    np.testing.assert_array_equal(features[:, 5], raw[rows[history], 2])
    np.testing.assert_array_equal(
        batch.future_category[b[~history], n[~history], t[~history] - 6], raw[rows[~history], 2]
    )


@pytest.mark.parametrize("name", SAMPLE_FILES)
def test_windows_lose_no_row(data_dir: Path, raw_tables: dict[str, np.ndarray], name: str) -> None:
    raw = raw_tables[name]
    batch = make_windows(read_sequence(data_dir / "prediction_train" / name))
    expected_history = expected_future = expected_agents = 0
    for frames in batch.frame_id:
        in_history = np.isin(raw[:, 0], frames[:HISTORY_STEPS])
        agents = np.unique(raw[in_history, 1])
        in_future = np.isin(raw[:, 0], frames[HISTORY_STEPS:]) & np.isin(raw[:, 1], agents)
        expected_history += in_history.sum()
        expected_future += in_future.sum()
        expected_agents += agents.size
    assert batch.history_mask.sum() == expected_history
    assert batch.future_mask.sum() == expected_future
    assert batch.agent_mask.sum() == expected_agents
    # Padding is inert: no mask, id -1, zero features.
    padding = ~batch.agent_mask
    assert not batch.history_mask[padding].any() and not batch.future_mask[padding].any()
    assert (batch.agent_id[padding] == -1).all() and (batch.history[padding] == 0).all()


def test_offset_centres_the_last_history_frame(data_dir: Path) -> None:
    batch = load_windows(select_files(data_dir, SAMPLE_FILES))
    considered = batch.considered
    last_xy = batch.history[:, :, -1, :2].astype(np.float64)
    centre = (last_xy * considered[..., None]).sum(axis=1) / considered.sum(axis=1)[:, None]
    np.testing.assert_allclose(centre, 0.0, atol=1e-3)


@pytest.mark.parametrize("name", SAMPLE_FILES)
def test_played_backwards_keeps_turns_and_traffic_side(data_dir: Path, name: str) -> None:
    sequence = read_sequence(data_dir / "prediction_train" / name)
    backwards = played_backwards(sequence)
    first, last = sequence.frame_id.min(), sequence.frame_id.max()
    np.testing.assert_array_equal(backwards.frame_id, first + last - sequence.frame_id)
    np.testing.assert_array_equal(backwards.heading, -sequence.heading)

    def tracks(s: Sequence) -> dict[int, np.ndarray]:
        """Each agent's positions in the order its sequence plays them."""
        order = np.lexsort((s.frame_id, s.object_id))
        split = np.flatnonzero(np.diff(s.object_id[order])) + 1
        return {int(s.object_id[i[0]]): s.position[i] for i in np.split(order, split)}

    def turns(path: np.ndarray) -> np.ndarray:
        """+1 where an agent turns left between two steps, -1 right."""
        step = np.diff(path, axis=0)
        return np.sign(step[:-1, 0] * step[1:, 1] - step[:-1, 1] * step[1:, 0])

    forwards, played = tracks(sequence), tracks(backwards)
    assert forwards.keys() == played.keys()
    forward_turns, backward_turns = [], []
    for agent, path in forwards.items():
        np.testing.assert_array_equal(played[agent][::-1], path * [-1.0, 1.0])
        forward_turns.append(turns(path))
        backward_turns.append(turns(played[agent])[::-1])
    # Reversal alone would make every left turn a right one; the mirror turns it back.
    forward_turns = np.concatenate(forward_turns)
    assert (forward_turns > 0).sum() > 10 and (forward_turns < 0).sum() > 10
    np.testing.assert_array_equal(np.concatenate(backward_turns), forward_turns)
    both = load_windows([data_dir / "prediction_train" / name], backwards=True)
    assert len(both) == 2 * len(make_windows(sequence))


def test_official_test_file(data_dir: Path) -> None:
    path = official_test_file(data_dir)
    raw = np.loadtxt(path, ndmin=2)
    batch = make_test_windows(read_sequence(path))
    assert batch.batch_size == 415
    history_frames = batch.frame_id[:, :HISTORY_STEPS]
    np.testing.assert_array_equal(np.sort(history_frames.ravel()), np.unique(raw[:, 0]))
    expected_future = history_frames[:, -1:] + np.arange(1, 7)
    np.testing.assert_array_equal(batch.frame_id[:, HISTORY_STEPS:], expected_future)
    assert not batch.future_mask.any()
    assert batch.history_mask.sum() == len(raw)
    last_frame_rows = np.isin(raw[:, 0], history_frames[:, -1])
    assert batch.considered.sum() == last_frame_rows.sum()


def test_resolve_data_dir(data_dir: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("S2T_APOLLOSCAPE_DIR", str(data_dir))
    assert resolve_data_dir() == data_dir
    with pytest.raises(FileNotFoundError, match="not an ApolloScape folder"):
        resolve_data_dir(tmp_path)  # an explicit folder wins over the variable
    monkeypatch.delenv("S2T_APOLLOSCAPE_DIR")
    with pytest.raises(FileNotFoundError, match="S2T_APOLLOSCAPE_DIR"):
        resolve_data_dir()
    with pytest.raises(FileNotFoundError, match="no such training sequence"):
        select_files(data_dir, ["result_0000_0_frame.txt"])
    with pytest.raises(FileNotFoundError, match=rf"^{tmp_path}: a folder; name the sequence files"):
        select_files(data_dir, [str(tmp_path)])
    # Without a folder, a file of one's own that is not there is what is named.
    own = tmp_path / "own.txt"
    own.write_text("")
    with pytest.raises(FileNotFoundError, match=r"^gone.txt: no such file; a training sequence's"):
        select_files(None, [str(own), "gone.txt"])
    with pytest.raises(FileNotFoundError, match=rf"^{tmp_path}: a folder; name the sequence files"):
        select_files(None, [str(tmp_path)])
    name = VALIDATION_FILES[0]
    twice = [name, str(data_dir / "prediction_train" / name)]
    with pytest.raises(ValueError, match=rf"{twice[1]}: the file '{name}' is named already"):
        select_files(data_dir, twice)  # by name, then by path: trained on twice


def test_empty_batch_from_a_short_file(tmp_path: Path) -> None:
    path = tmp_path / "short.txt"
    path.write_text("\n".join(f"{f} 1 1 {f}.0 0 0 4 2 1.5 0" for f in range(11)) + "\n")
    batch = make_windows(read_sequence(path))
    assert isinstance(batch, SceneBatch) and batch.batch_size == 0
    with pytest.raises(ValueError, match="stride"):
        make_windows(read_sequence(path), stride=0)


def test_windows_with_nothing_in_their_history_are_skipped_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Frames 0-5 and 20-31 only: the windows starting at 6..14 see no agent in their history.
    path = tmp_path / "gap.txt"
    frames = [*range(6), *range(20, 32)]
    path.write_text("\n".join(f"{f} 1 1 {f}.0 3.0 0 4 2 1.5 0" for f in frames) + "\n")
    with caplog.at_level("WARNING", logger="s2t_gym.data.windows"):
        batch = make_windows(read_sequence(path))
    assert batch.frame_id[:, 0].tolist() == [*range(6), *range(15, 21)]
    assert batch.agent_mask.any(axis=1).all() and np.isfinite(batch.offset).all()
    assert "9 of its 21 windows skipped" in caplog.text
    assert "none between frames 5 and 20" in caplog.text


def test_a_mistyped_frame_id_costs_neither_memory_nor_empty_windows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "typo.txt"
    frames = [*range(20), 10**9]
    path.write_text("\n".join(f"{f} 1 1 {f % 100}.0 3.0 0 4 2 1.5 0" for f in frames) + "\n")
    with caplog.at_level("WARNING", logger="s2t_gym.data.windows"):
        batch = make_windows(read_sequence(path))
    # Windows start at frames 0..19 only (those from 9 on run out of rows in their future);
    # the stray row, the file's last frame, has no future to be a window's history.
    assert batch.frame_id[:, 0].tolist() == list(range(20))
    assert "999999970 of its 999999990 windows skipped" in caplog.text
    assert f"none between frames 19 and {10**9}" in caplog.text


def test_columns_of_the_wrong_shape_are_named() -> None:
    columns = {
        "frame_id": np.arange(4),
        "object_id": np.ones(4),
        "object_type": np.ones(4),
        "position": np.zeros((4, 2)),
        "length": np.full(4, 4.0),
        "width": np.full(4, 2.0),
        "heading": np.zeros(4),
    }
    assert Sequence.from_columns("sim", **columns).num_rows == 4
    with pytest.raises(
        ValueError, match=r"sim: column position has shape \(2, 4\), expected \(4, 2\)"
    ):
        Sequence.from_columns("sim", **{**columns, "position": np.zeros((2, 4))})
    with pytest.raises(ValueError, match=r"sim: column length has shape \(5,\), expected \(4,\)"):
        Sequence.from_columns("sim", **{**columns, "length": np.ones(5)})
    with pytest.raises(
        ValueError, match=r"sim: column frame_id has shape \(4, 1\), expected \(R,\)"
    ):
        Sequence.from_columns("sim", **{**columns, "frame_id": np.zeros((4, 1))})


BAD_LINES = {
    "wrong column count": ("10 8 1 1.5 2.5 0.0 4.0 2.0 1.5", "expected 10 fields"),
    "non-numeric field": ("10 8 1 1.5 abc 0.0 4.0 2.0 1.5 0.25", "field y: 'abc' is not a number"),
    "non-finite value": ("10 8 1 1.5 2.5 0.0 4.0 2.0 1.5 nan", "field heading: nan is not finite"),
    "infinite value": ("10 8 1 inf 2.5 0.0 4.0 2.0 1.5 0.2", "field x: inf is not finite"),
    "unknown type": ("10 8 6 1.5 2.5 0.0 4.0 2.0 1.5 0.25", "field object_type: unknown type 6"),
    "non-integer id": ("10 8.5 1 1.5 2.5 0.0 4.0 2.0 1.5 0.25", "field object_id: 8.5 is not an"),
    "huge id": (
        "10 100000000000000000 1 1.5 2.5 0 4 2 1.5 0.2",
        "field object_id: 100000000000000000 is 2**53 or beyond",
    ),
    "negative length": ("10 8 1 1.5 2.5 0.0 -4.0 2.0 1.5 0.25", "field length: -4.0 is negative"),
    "negative width": ("10 8 1 1.5 2.5 0.0 4.0 -2.0 1.5 0.25", "field width: -2.0 is negative"),
    "heading in degrees": (
        "10 8 1 1.5 2.5 0.0 4.0 2.0 1.5 270",
        "field heading: 270.0 is beyond 2 pi; headings are radians",
    ),
    "duplicate row": (
        "10 7 2 9.5 2.5 0.0 4.0 2.0 1.5 0.25",
        "duplicate row for frame 10, object 7",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_malformed_line_names_file_line_and_field(tmp_path: Path, case: str) -> None:
    bad_line, message = BAD_LINES[case]
    path = tmp_path / "broken_sequence.txt"
    # The bad line is line 4, after a blank line: line numbers count every line of the file.
    path.write_text(f"{GOOD_LINE}\n11 7 1 1.6 2.6 0 4 2 1.5 0.25\n\n{bad_line}\n")
    with pytest.raises(DataFormatError) as error:
        read_sequence(path)
    text = str(error.value)
    assert str(path) in text
    assert "line 4" in text
    assert message in text


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_line_numbers_without_blank_lines(tmp_path: Path, newline: str) -> None:
    path = tmp_path / "no_blank_lines.txt"
    lines = [GOOD_LINE, "11 7 1 1.6 2.6 0 4 2 1.5 0.25", "12 7 1 1.7 inf 0 4 2 1.5 0.25"]
    path.write_bytes(newline.join(lines).encode())  # and no newline at the end
    with pytest.raises(DataFormatError, match=f"{path}, line 3: field y: inf is not finite"):
        read_sequence(path)


def test_every_line_short_is_a_column_count_error(tmp_path: Path) -> None:
    path = tmp_path / "nine_columns.txt"
    path.write_text("10 7 1 1.5 2.5 0.0 4.0 2.0 1.5\n11 7 1 1.5 2.5 0.0 4.0 2.0 1.5\n")
    with pytest.raises(DataFormatError, match=f"{path}, line 1: expected 10 fields"):
        read_sequence(path)


@pytest.mark.parametrize("content", ["", "\n  \n"])
def test_empty_file(tmp_path: Path, content: str) -> None:
    path = tmp_path / "empty.txt"
    path.write_text(content)
    with pytest.raises(DataFormatError, match=f"{path}: the file is empty"):
        read_sequence(path)


def test_unreadable_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match="cannot read"):
        read_sequence(tmp_path / "missing.txt")
