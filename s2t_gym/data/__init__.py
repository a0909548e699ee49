"""Sources of scenes: ApolloScape files and highway-env traffic, as the rows of a ``Sequence``
cut into the windows of a ``SceneBatch``."""

from s2t_gym.data.apolloscape import (
    load_windows,
    read_sequence,
    resolve_data_dir,
    select_files,
    test_file,
    train_files,
)
from s2t_gym.data.scenes import SceneBatch
from s2t_gym.data.sequence import DataFormatError, Sequence, played_backwards
from s2t_gym.data.windows import make_test_windows, make_windows

__all__ = [
    "DataFormatError",
    "SceneBatch",
    "Sequence",
    "load_windows",
    "make_test_windows",
    "make_windows",
    "played_backwards",
    "read_sequence",
    "resolve_data_dir",
    "select_files",
    "test_file",
    "train_files",
]
