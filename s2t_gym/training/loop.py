"""The training loop: ``train`` and the validation that selects its checkpoint."""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from s2t_gym.data.scenes import WINDOW_STEPS, SceneBatch
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors.learned import (
    LearnedPredictor,
    learned_predictor_class,
    save_checkpoint,
)
from s2t_gym.training.batches import WindowSet, augmented, category_weights, seeded_generator
from s2t_gym.training.config import TrainConfig, noam_rate
from s2t_gym.training.resume import check_out, load_state
from s2t_gym.training.runtime import (
    Interrupts,
    across_ranks,
    progress_bar,
    run_lock,
    tensorboard_writer,
)
from s2t_gym.training.step import make_optimizer, optimizer_step, update_average

logger = logging.getLogger(__name__)

SELECTION_KEY = "weighted_ADE"
"""Validation key that picks the best checkpoint: WSADE renormalised over present categories."""


def selection_score(scores: dict[str, float]) -> float:
    """The validation score that selects checkpoints (states saved before ``SELECTION_KEY``
    existed select on their WSADE)."""
    return scores.get(SELECTION_KEY, scores["WSADE"])


def validation_scores(
    predictor: LearnedPredictor, windows: WindowSet, batch_size: int = 128
) -> dict[str, float]:
    """The official metric of ``predictor`` over ``windows`` (batched by agent count)."""
    metrics = DisplacementMetrics()
    order = np.argsort(windows.width, kind="stable")
    device = next(predictor.model.parameters()).device
    for start in range(0, order.size, batch_size):
        index = order[start : start + batch_size]
        batch = windows.batch(index)
        prediction = predictor.predict_tensors(
            *(batch[k].to(device) for k in ("history", "history_mask", "category"))
        )
        metrics.update(
            prediction.cpu().numpy(),
            batch["future"].numpy(),
            batch["future_mask"].numpy(),
            batch["future_category"].numpy(),
            batch["history_mask"][:, :, -1].numpy(),
        )
    # WSADE is NaN where a category never occurs (highway traffic has vehicles only); the
    # renormalised weighted error equals WSADE otherwise, so it selects checkpoints everywhere.
    return {**metrics.result(), SELECTION_KEY: metrics.weighted_error()}


def train(
    predictor_name: str,
    train_windows: SceneBatch,
    val_windows: SceneBatch | None,
    out: str | os.PathLike[str],
    config: TrainConfig | None = None,
    model_config: Any = None,
    resume: bool = False,
    minutes: float | None = None,
    log_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Train ``predictor_name``; write the best (or last) model to ``out``.

    The resumable training state goes to ``<out>.state.pt`` every ``checkpoint_every`` steps;
    ``resume=True`` continues from it. Without ``resume``, an ``out`` or state already there
    is an error, never overwritten; so is a resume whose predictor, configs, training or
    validation files or processes differ from the state's, except a new ``checkpoint_every``,
    or a new ``steps`` (not below the state's step) or ``decay_steps`` that leaves the rates
    of the steps taken unchanged. An ``out`` without its state is refused too, unless a run of
    these very settings wrote it before its first state was saved: that run starts afresh.

    Stops after ``config.steps`` steps, or at the first step to end past ``minutes`` of
    wall-clock time; a SIGINT or SIGTERM ends the step in progress, saves the state and
    raises ``KeyboardInterrupt``. Returns a summary: step reached, best validation scores,
    seconds spent by this call and by all the calls of the run (``train_seconds``, resumed
    ones included), and this process's trained ``model`` (the nn.Module).
    """
    distributed = dist.is_available() and dist.is_initialized()
    with run_lock(Path(out), enabled=not distributed or dist.get_rank() == 0):
        return _train(
            predictor_name,
            train_windows,
            val_windows,
            out,
            config=config,
            model_config=model_config,
            resume=resume,
            minutes=minutes,
            log_dir=log_dir,
            progress=progress,
            device=device,
        )


def _train(
    predictor_name: str,
    train_windows: SceneBatch,
    val_windows: SceneBatch | None,
    out: str | os.PathLike[str],
    *,
    config: TrainConfig | None,
    model_config: Any,
    resume: bool,
    minutes: float | None,
    log_dir: str | os.PathLike[str] | None,
    progress: bool,
    device: str | torch.device,
) -> dict[str, Any]:
    config = config or TrainConfig()
    cls = learned_predictor_class(predictor_name)
    model_config = model_config if model_config is not None else cls.config_class()
    out = Path(out)
    state_path = out.with_name(out.name + ".state.pt")
    distributed = dist.is_available() and dist.is_initialized()
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)

    train_files = sorted({Path(str(source)).name for source in train_windows.source})
    if val_windows is not None and len(val_windows) == 0:
        raise ValueError(
            "val_windows: no validation windows (a file shorter than one window of "
            f"{WINDOW_STEPS} frames has none); validate on longer files, or pass None to "
            "train without validation"
        )
    val_files = (
        sorted({Path(str(s)).name for s in val_windows.source}) if val_windows is not None else []
    )
    shared = sorted(set(train_files) & set(val_files))
    if shared:
        raise ValueError(
            f"the files {shared} are both trained on and validated on, so validation would "
            "pick weights by data they learned; validate on other files (or on none)"
        )
    check_out(out, state_path, resume, cls.name, model_config, config, train_files)
    device = torch.device(device)
    torch.manual_seed(config.seed)
    model = cls.model_class(model_config).to(device)
    ema = copy.deepcopy(model) if config.ema_decay else None
    optimizer = make_optimizer(model, config)
    summary: dict[str, Any] = {"best": None, "best_step": None, "history": []}
    step = 0
    width = getattr(model_config, "d_model", None)
    d_model = int(width or 1)  # unused by the constant schedule
    if resume and state_path.is_file():
        recorded = {"train_files": train_files, "val_files": val_files, "processes": world}
        state = load_state(state_path, cls, model_config, config, d_model, recorded)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        step, summary = state["step"], state["summary"]
        logger.info("resuming %s from step %d", state_path, step)

    if config.schedule == "noam" and width is None:
        raise ValueError(
            f"schedule 'noam' scales the rate by the model's width d_model, which "
            f"{type(model_config).__name__} has not; train {cls.name} with schedule "
            "'constant' (--schedule constant --lr RATE) or its recipe (--recipe apolloscape)"
        )
    trained: nn.Module = model
    if distributed:
        ids = [device.index] if device.type == "cuda" else None
        trained = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    data = WindowSet(train_windows)
    validation = WindowSet(val_windows) if val_windows is not None else None
    weights = category_weights(data.windows).to(device) if config.category_weights else None
    per_epoch = len(data.batches(config.batch_size, torch.Generator())) // world
    if per_epoch < 1:
        raise ValueError(f"{data.size} training windows are too few for {world} x batch size")
    if data.size < config.batch_size and rank == 0:
        logger.warning(
            "batch size %d is more than the %d training windows: each step trains on all of them",
            config.batch_size,
            data.size,
        )
    # A resumed run's log drops what a killed call logged after its last saved step.
    writer = tensorboard_writer(log_dir, step) if rank == 0 and log_dir is not None else None
    bar = progress_bar(step, config.steps, enabled=progress and rank == 0)
    started = time.monotonic()
    epoch_cache: tuple[int, list[np.ndarray]] = (-1, [])
    earlier_seconds = summary.get("train_seconds", 0.0)  # of the runs this one resumes

    def save_state() -> None:
        summary["train_seconds"] = earlier_seconds + time.monotonic() - started
        state = {
            "predictor": cls.name,
            "config": dataclasses.asdict(model_config),
            "train_config": dataclasses.asdict(config),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "ema": ema.state_dict() if ema is not None else None,
            "step": step,
            "summary": summary,
            "train_files": train_files,
            "val_files": val_files,
            "processes": world,
            "threads": torch.get_num_threads(),
        }
        save_checkpoint(state_path, state)

    def publish(scores: dict[str, float] | None, select: bool = True) -> None:
        """Write ``out`` when the validated weights are the best so far (or no validation);
        with ``select`` False, write them without making them the best to beat."""
        final = ema if ema is not None else model
        best = summary["best"]
        # States saved before the selection key existed resume with their WSADE.
        if scores is None or best is None or scores[SELECTION_KEY] < selection_score(best):
            if scores is not None and select:
                summary["best"], summary["best_step"] = scores, step
            cls(
                model_config,
                copy.deepcopy(final),
                config.test_rotations or None,
                train_files=train_files,
            ).save(
                out,
                train_config=dataclasses.asdict(config),
                processes=world,
                step=step,
                scores=scores,
            )

    def validate_and_publish(windows: WindowSet, select: bool = True) -> None:
        final = ema if ema is not None else model
        scores = validation_scores(cls(model_config, final, config.val_rotations), windows)
        if select:
            summary["history"].append(
                {"step": step, **{k: scores[k] for k in ("WSADE", "WSFDE", SELECTION_KEY)}}
            )
        publish(scores, select)
        logger.info(
            "step %d loss %.4f val WSADE %.4f WSFDE %.4f %s %.4f%s",
            step,
            loss_value,
            scores["WSADE"],
            scores["WSFDE"],
            SELECTION_KEY,
            scores[SELECTION_KEY],
            "" if select else " (published outside the selection)",
        )
        if writer is not None and select:
            for key in ("WSADE", "WSFDE", "ADEv", "ADEp", "ADEb", SELECTION_KEY):
                writer.add_scalar(f"val/{key}", scores[key], step)

    loss_value, signalled = float("nan"), False
    interrupted = Interrupts()
    try:
        while step < config.steps:
            epoch, position = divmod(step, per_epoch)
            if epoch_cache[0] != epoch:
                epoch_cache = (
                    epoch,
                    data.batches(config.batch_size, seeded_generator(config.seed, epoch, 0)),
                )
            index = epoch_cache[1][position * world + rank]
            generator = seeded_generator(config.seed, step, rank + 1)
            torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            batch = augmented(data.batch(index), generator, config)
            batch = {k: v.to(device) for k, v in batch.items()}
            rate = noam_rate(step, config, d_model)
            loss = optimizer_step(trained, optimizer, batch, config, weights, rate)
            if ema is not None:
                update_average(ema, model, step, config)
            step += 1
            # Checked after a step, so that every call trains at least one and never publishes
            # weights it did not train; under DDP every rank stops at the same step.
            late = minutes is not None and time.monotonic() - started > 60 * minutes
            late, signalled, loss_value = across_ranks(
                late, interrupted.received, float(loss.detach()), distributed, device
            )
            if writer is not None:
                writer.add_scalar("train/loss", loss_value, step)
                writer.add_scalar("train/lr", noam_rate(step - 1, config, d_model), step)
            if rank == 0:
                if validation is not None and (
                    step % config.val_every == 0 or step == config.steps
                ):
                    validate_and_publish(validation)
                elif validation is None and step % config.checkpoint_every == 0:
                    publish(None)
                if step % config.checkpoint_every == 0 or step == config.steps:
                    save_state()
                bar.update(1)
                best = summary["best"]
                bar.set_postfix(
                    loss=f"{loss_value:.3f}",
                    val_WSADE=f"{selection_score(best):.3f}" if best else "-",
                    refresh=False,  # redraws follow the bar's mininterval, not every step
                )
            if late or signalled:
                break
    finally:
        interrupted.restore()
    stopped = step < config.steps
    if rank == 0:
        if stopped and signalled:
            logger.warning("interrupted at step %d; resume with --resume", step)
        elif stopped:
            logger.info("stopping after %.1f minutes at step %d", minutes, step)
        if validation is None:
            publish(None)
        elif stopped and summary["best"] is None and not signalled:
            # Stopped by the clock before the first validation: the weights so far, outside
            # the selection, so that resuming picks the same best as an unbroken run.
            validate_and_publish(validation, select=False)
        save_state()
        bar.close()
        if writer is not None:
            writer.close()
    if distributed:
        dist.barrier()
    if stopped and signalled:
        raise KeyboardInterrupt(f"interrupted at step {step}; its state is in {state_path}")
    seconds = time.monotonic() - started
    summary.update(
        step=step,
        loss=loss_value,
        seconds=seconds,
        train_seconds=earlier_seconds + seconds,
        model=model,
    )
    return summary
