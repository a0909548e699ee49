"""Predictors backed by a torch model: checkpoints, shipped weights, test-time rotations.

A learned predictor names a model class and its config dataclass. The model maps::

    history       (B, N, 6, 6) float32  x, y, length, width, heading, category
    history_mask  (B, N, 6)    bool
    category      (B, N)       int64
    ->            (B, N, 6, 2) float32  future x, y in the same (centred) frame

A checkpoint is a dict ``{"predictor": name, "config": asdict(config), "model": state_dict,
...}``; training writes its optimizer and step beside it (``<out>.state.pt``), so that a run
can resume (its randomness is a function of seed, step and rank, so no RNG state). Shipped
weights live in ``s2t_gym/predictors/weights/<name>_<dataset>.pt`` (``apolloscape`` is the
default; ``load("highway")`` picks weights trained on highway-env traffic).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import nn

from s2t_gym.atomic import replace_atomically
from s2t_gym.data.highway import recorded_scenario
from s2t_gym.data.scenes import HEADING, X, Y
from s2t_gym.predictors.base import Predictor, predictor_class, registered_predictors

if TYPE_CHECKING:
    # typing.Self is Python 3.11; annotations only, so 3.10 runs without typing_extensions.
    from typing_extensions import Self

WEIGHTS_DIR = Path(__file__).with_name("weights")


def rotate_xy(xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) points about the origin by ``angle`` (broadcast to ``xy[..., 0]``)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


def rotate_history(history: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate (B, N, T, 6) history features by a per-scene (B,) angle, heading included.

    Positions turn about the scene centre (the origin of the centred frame), so every
    velocity derived from them turns by the same angle. Padding stays zero at its positions
    but its heading moves: models must ignore unobserved entries anyway.
    """
    out = history.clone()
    out[..., [X, Y]] = rotate_xy(history[..., [X, Y]], angle[:, None, None])
    out[..., HEADING] = history[..., HEADING] + angle[:, None, None]
    return out


def save_checkpoint(path: str | os.PathLike[str], checkpoint: dict[str, Any]) -> None:
    """Write a checkpoint atomically: a temporary file in the same folder, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_atomically(path, lambda temporary: torch.save(checkpoint, temporary))


def load_checkpoint_file(
    path: str | os.PathLike[str],
    what: str = "checkpoint",
    remedy: str = "point at a file written by `s2t-gym train --out`",
) -> Any:
    """``torch.load`` a file that ``save_checkpoint`` wrote (tensors and plain values only).

    Raises ValueError naming the file and what is wrong with it, never torch's own advice
    to load untrusted objects.
    """
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
        # torch does not check the archive's checksums: a flipped byte would load as a weight.
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
        if damaged is not None:
            raise ValueError(f"its entry {damaged} fails its checksum")
        return loaded
    except Exception as error:
        if not zipfile.is_zipfile(path):
            reason = "it is not a torch archive (another kind of file, or one cut short)"
        elif isinstance(error, pickle.UnpicklingError):
            reason = "it holds Python objects besides tensors and plain values"
        else:
            reason = f"it is damaged ({type(error).__name__}: {error})"
        raise ValueError(f"{path}: cannot read the {what}: {reason}; {remedy}") from error


def config_from_dict(config_class: type, values: dict[str, Any]) -> Any:
    """Build a config dataclass from a dict, each value checked against its field's type.

    An int serves a float field, and a flag also takes "true" or "false" in any case. An
    unknown key, or a value of another type, is an error naming the field.
    """
    fields = {f.name: f for f in dataclasses.fields(config_class)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(
            f"{config_class.__name__}: unknown field(s) {unknown}; valid: {sorted(fields)}"
        )
    typed = {key: _typed(config_class, fields[key], value) for key, value in values.items()}
    return config_class(**typed)


_FIELD_TYPES = {"int": (numbers.Integral, int), "float": (numbers.Real, float), "str": (str, str)}
"""Per field type: the values it takes (numpy scalars too) and their conversion."""


def _typed(config_class: type, field: dataclasses.Field, value: Any) -> Any:
    kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")
    flag = isinstance(value, (bool, np.bool_))
    if kind == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if flag:
            return bool(value)
    elif kind not in _FIELD_TYPES:
        return value  # a type this check does not know: the config's own checks apply
    elif isinstance(value, _FIELD_TYPES[kind][0]) and not flag:  # a flag is no number here
        return _FIELD_TYPES[kind][1](value)
    raise ValueError(f"{config_class.__name__}.{field.name}: expected {kind}, got {value!r}")


class LearnedPredictor(Predictor):
    """A ``Predictor`` around a torch ``nn.Module`` built from a config dataclass.

    Subclasses set ``name``, ``model_class`` and ``config_class``. ``test_rotations`` > 1
    averages predictions over that many evenly spaced rotations of the scene, turned back.
    """

    model_class: ClassVar[type[nn.Module]]
    config_class: ClassVar[type]
    default_test_rotations: ClassVar[int] = 1
    max_batch: ClassVar[int] = 128

    def __init__(
        self,
        config: Any = None,
        model: nn.Module | None = None,
        test_rotations: int | None = None,
        train_files: list[str] | None = None,
    ) -> None:
        self.config = config if config is not None else self.config_class()
        self.model = model if model is not None else self.model_class(self.config)
        self.model.eval()
        rotations = self.default_test_rotations if test_rotations is None else test_rotations
        if not isinstance(rotations, int) or isinstance(rotations, bool) or rotations < 1:
            raise ValueError(f"test_rotations must be an integer >= 1, got {rotations!r}")
        self.test_rotations = rotations
        self.train_files = train_files
        """Names of the sequence files the weights were trained on; None where unknown."""
        self._forward: Any = self.model

    def compile(self, **options: Any) -> Self:
        """Run inference through ``torch.compile``; returns the predictor itself.

        Fused kernels cut the per-operation overhead that dominates small batches (S2TNet
        at batch 1: two to three times as fast, see ``benchmarks/RESULTS.md``). The price is
        paid at the first predictions: compiling takes minutes on a 2-core CPU, and once
        more for the first batch of another shape class; torch caches the kernels on disk,
        so later processes start faster. The kernels are built for the torch thread count in
        force when they compile and kept if it changes later, and the disk cache serves only
        that count: set it first (a second thread speeds large batches up; one window at a
        time gains nothing from it). Checkpoints and training are unaffected.
        ``options`` go to ``torch.compile`` (default: inductor, ``dynamic=True``, as the
        number of agents changes from scene to scene).
        """
        options.setdefault("dynamic", True)
        self._forward = torch.compile(self.model, **options)
        return self

    @torch.inference_mode()
    def predict_tensors(
        self, history: torch.Tensor, history_mask: torch.Tensor, category: torch.Tensor
    ) -> torch.Tensor:
        """Torch-level prediction (B, N, 6, 2), averaged over the test-time rotations.

        The rotated copies go through the model as one batch of R * B scenes: one pass of
        R-times larger tensors costs far less than R passes at small batch sizes.
        """
        r, b = self.test_rotations, history.shape[0]
        if r == 1:
            return self._forward(history, history_mask, category)
        angle = (2 * math.pi / r) * torch.arange(r, device=history.device).repeat_interleave(b)
        turned = rotate_history(history.repeat(r, 1, 1, 1), angle)  # (R*B, N, T, F)
        prediction = self._forward(turned, history_mask.repeat(r, 1, 1), category.repeat(r, 1))
        back = rotate_xy(prediction, -angle[:, None, None])  # (R*B, N, 6, 2)
        return back.unflatten(0, (r, b)).mean(dim=0)

    def predict_batch(
        self, history: np.ndarray, history_mask: np.ndarray, category: np.ndarray
    ) -> np.ndarray:
        b, n = history.shape[:2]
        # Trailing padding slots never change real predictions: drop them to save time.
        used = history_mask.any(axis=2)
        width = int(np.flatnonzero(used.any(axis=0)).max()) + 1 if used.any() else 1
        out = np.zeros((b, n, 6, 2), np.float32)
        device = next(self.model.parameters()).device
        for start in range(0, b, self.max_batch):
            stop = min(start + self.max_batch, b)
            prediction = self.predict_tensors(
                *(
                    torch.from_numpy(np.ascontiguousarray(a[start:stop, :width])).to(device)
                    for a in (history, history_mask, category)
                )
            )
            out[start:stop, :width] = prediction.cpu().numpy()
        return out

    def checkpoint(self, **extra: Any) -> dict[str, Any]:
        """The checkpoint dict of this predictor (``extra`` entries are added to it)."""
        return {
            "predictor": self.name,
            "config": dataclasses.asdict(self.config),
            "model": self.model.state_dict(),
            "test_rotations": self.test_rotations,
            "train_files": self.train_files,
            **extra,
        }

    def save(self, path: str | os.PathLike[str], **extra: Any) -> None:
        """Save the weights and config atomically to ``path``."""
        save_checkpoint(path, self.checkpoint(**extra))

    @classmethod
    def shipped_weights(cls, dataset: str = "apolloscape") -> Path:
        """Where the package keeps this predictor's weights trained on ``dataset``."""
        return WEIGHTS_DIR / f"{cls.name}_{dataset}.pt"

    @classmethod
    def default_checkpoint(cls, traffic: str) -> str | None:
        """The shipped weights trained on ``traffic``; the ApolloScape ones where there are none."""
        if traffic == "apolloscape" or traffic in cls.shipped_datasets():
            return traffic
        warnings.warn(
            f"no {cls.name} weights trained on {traffic!r} traffic are shipped; using the "
            "ApolloScape ones (pass a checkpoint to choose)",
            stacklevel=3,
        )
        return "apolloscape"

    @classmethod
    def shipped_datasets(cls) -> list[str]:
        """Names of the shipped weights of this predictor (e.g. apolloscape, highway)."""
        prefix = f"{cls.name}_"
        return sorted(p.stem.removeprefix(prefix) for p in WEIGHTS_DIR.glob(f"{prefix}*.pt"))

    @classmethod
    def from_checkpoint(cls, checkpoint: dict[str, Any], source: str = "checkpoint") -> Any:
        """Build the predictor from a checkpoint dict (as written by ``save`` or training)."""
        if not isinstance(checkpoint, dict) or "model" not in checkpoint:
            raise ValueError(f"{source}: not a {cls.name} checkpoint (no 'model' entry)")
        found = checkpoint.get("predictor")
        if found != cls.name:
            raise ValueError(f"{source}: checkpoint of predictor {found!r}, expected {cls.name!r}")
        if "optimizer" in checkpoint:
            raise ValueError(
                f"{source}: a training state, the raw weights a run resumes from; load the "
                "model it publishes beside it (the --out file, without .state.pt)"
            )
        if not isinstance(checkpoint["model"], dict):
            raise ValueError(f"{source}: 'model' is not a state dict of weights")
        try:
            config = config_from_dict(cls.config_class, checkpoint.get("config", {}))
            model = cls.model_class(config)
            model.load_state_dict(checkpoint["model"])
            return cls(
                config, model, checkpoint.get("test_rotations"), checkpoint.get("train_files")
            )
        except RuntimeError as error:
            # torch lists one line per tensor after a heading: the first, and how many more.
            lines = [line.strip() for line in str(error).splitlines() if line.strip()]
            detail = lines[1] if len(lines) > 1 else lines[0] if lines else type(error).__name__
            more = f" (and {len(lines) - 2} more)" if len(lines) > 2 else ""
            raise ValueError(
                f"{source}: weights do not fit {cls.name}'s model: {detail}{more}"
            ) from error
        except (ValueError, TypeError) as error:
            raise ValueError(f"{source}: {error}") from error

    @classmethod
    def load(cls, checkpoint: str | os.PathLike[str] | None = None) -> Any:
        """Load ``checkpoint``: a file, or the name of shipped weights (default apolloscape).

        ``"highway"`` names the weights trained on highway-env traffic, where shipped.
        """
        return cls.from_checkpoint(*cls.read_checkpoint(checkpoint))

    @classmethod
    def read_checkpoint(
        cls, checkpoint: str | os.PathLike[str] | None = None
    ) -> tuple[dict[str, Any], str]:
        """The checkpoint dict of ``checkpoint`` (as ``load`` finds it) and the file it is in."""
        path = Path(checkpoint) if checkpoint is not None else cls.shipped_weights()
        if checkpoint is not None and not path.is_file() and path.name == str(checkpoint):
            shipped = cls.shipped_weights(str(checkpoint))
            path = shipped if shipped.is_file() else path
        if not path.is_file():
            if checkpoint is None:
                raise FileNotFoundError(
                    f"no shipped weights for predictor {cls.name!r} at {path}; train them with "
                    f"`s2t-gym train --predictor {cls.name} --data-dir DIR --out {path}` "
                    "or pass --checkpoint PATH"
                )
            raise FileNotFoundError(
                f"{path}: no such checkpoint file, nor shipped weights of {cls.name!r} "
                f"(shipped: {', '.join(cls.shipped_datasets()) or 'none'})"
            )
        return load_checkpoint_file(path), str(path)


def learned_predictor_class(name: str) -> type[LearnedPredictor]:
    """The class registered as ``name``, or a ValueError where it is not a learned predictor
    (one with weights to train)."""
    cls = predictor_class(name)
    if isinstance(cls, type) and issubclass(cls, LearnedPredictor):
        return cls
    learned = [
        n
        for n in registered_predictors()
        if isinstance(c := predictor_class(n), type) and issubclass(c, LearnedPredictor)
    ]
    raise ValueError(
        f"predictor {name!r} is not a learned predictor, so it has no weights to train or "
        f"load; the learned ones: {', '.join(learned)}"
    )


def warn_if_not_trained_on(predictor: Predictor, scenario: str) -> None:
    """Warn where a predictor's training files are none of ``scenario``'s recordings.

    Weights learned on one scenario's traffic can predict another's worse than constant
    velocity (S2TNet's highway-fast weights on roundabout-v0 and intersection-v0, see
    ``benchmarks/RESULTS.md``); ApolloScape's weights have never seen highway speeds.
    Predictors without recorded training files pass silently.
    """
    files = getattr(predictor, "train_files", None) or ()
    scenarios = sorted({s for s in map(recorded_scenario, files) if s is not None})
    if not files or scenario in scenarios:
        return
    learned = f"{', '.join(scenarios)} traffic" if scenarios else f"other traffic ({files[0]}, ...)"
    name = predictor.name or type(predictor).__name__
    mix = isinstance(predictor, LearnedPredictor) and "highway-mix" in predictor.shipped_datasets()
    warnings.warn(
        f"the {name} weights were trained on {learned}, not {scenario}'s, where they may "
        "predict worse than constant velocity; pass weights trained on it"
        f"{f' ({name} ships `highway-mix`, see the README)' if mix else ''} or make them with "
        f"`s2t-gym record --scenario {scenario}` and `s2t-gym train`",
        stacklevel=3,
    )
