"""Sources of scenes: ApolloScape files, highway-env traffic, and the SceneBatch they share."""

from s2t_gym.data.apolloscape import (
    DataFormatError,
    Sequence,
    load_windows,
    make_test_windows,
    make_windows,
    played_backwards,
    read_sequence,
    resolve_data_dir,
    select_files,
    test_file,
    train_files,
)
from s2t_gym.data.scenes import SceneBatch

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
