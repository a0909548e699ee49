"""A run's process: its lock on ``out``, signals, ranks, logs and progress bar."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import torch
import torch.distributed as dist

try:
    import fcntl
except ImportError:  # Windows: runs are not locked there
    fcntl = None  # type: ignore[assignment]

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def run_lock(out: Path, enabled: bool) -> Iterator[None]:
    """Hold ``.<out>.lock`` for the run: a second run on the same ``out`` is refused rather
    than writing over this one's files. The lock file goes when the run ends, and so do the
    folders made for ``out`` if the run wrote nothing into them (a run refused by its checks)."""
    if not enabled or fcntl is None:
        yield
        return
    made = [folder for folder in (out.parent, *out.parent.parents) if not folder.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_name(f".{out.name}.lock")
    try:
        handle = _locked(path, out)
        try:
            # Half-written checkpoints of a run killed mid-write: no one else writes them now.
            # ``replace_atomically`` names them .<name>.<random>.tmp; other files' are left.
            written = re.compile(rf"\.{re.escape(out.name)}(\.state\.pt)?\.[^.]+\.tmp")
            left = [p for p in out.parent.glob(f".{out.name}.*.tmp") if written.fullmatch(p.name)]
            for temporary in left:
                temporary.unlink(missing_ok=True)
            if left:
                logger.info(
                    "removed %d temporary file(s) a killed run left beside %s", len(left), out
                )
            yield
        finally:
            # Removed while still held, so a run that opened it meanwhile sees it gone.
            path.unlink(missing_ok=True)
            handle.close()
    finally:
        for folder in made:  # the deepest first; one that holds anything stays, and its parents
            try:
                folder.rmdir()
            except OSError:
                break


def _locked(path: Path, out: Path) -> IO[str]:
    """``path`` opened and locked, the file that is at ``path`` now (not one a finished run
    removed after this run opened it)."""
    while True:
        # Again each time: a refused run that made the folder removes it as it lets go.
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(path, "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise ValueError(
                f"{out}: another run is training into it now; wait for it to end or choose "
                "another --out"
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            current = False
        if current:
            return handle
        handle.close()


def across_ranks(
    late: bool, signalled: bool, loss: float, distributed: bool, device: torch.device
) -> tuple[bool, bool, float]:
    """Whether time is up and whether a signal came, on this rank or (under DDP) any; and the
    step's loss, averaged over the ranks."""
    if not distributed:
        return late, signalled, loss
    world = dist.get_world_size()
    # On the training device: nccl reduces GPU tensors only.
    totals = torch.tensor([float(late), float(signalled), loss], dtype=torch.float64, device=device)
    dist.all_reduce(totals)
    return bool(totals[0]), bool(totals[1]), float(totals[2]) / world


class Interrupts:
    """Ctrl-C and SIGTERM during training: the first is noted, so that the step in progress
    ends and its state is saved; another, a second or more later, stops at once."""

    RELAYED_SECONDS = 1.0
    """torchrun relays a terminal's Ctrl-C to its workers, which the terminal sent them too:
    one key press arrives twice within this time."""

    def __init__(self) -> None:
        self.received = False
        self._first = 0.0
        self._before: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                before = signal.getsignal(signum)
                # A signal the process ignores stays ignored; one handled outside Python
                # (None) is left alone, as it could not be put back.
                if before not in (signal.SIG_IGN, None):
                    self._before[signum] = signal.signal(signum, self._note)

    def _note(self, signum: int, frame: Any) -> None:
        if not self.received:
            self.received, self._first = True, time.monotonic()
            logger.warning("%s: stopping after this step", signal.Signals(signum).name)
        elif time.monotonic() - self._first > self.RELAYED_SECONDS:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for signum, handler in self._before.items():
            signal.signal(signum, handler)
        self._before.clear()


def tensorboard_writer(log_dir: str | os.PathLike[str], step: int) -> Any:
    """A TensorBoard writer whose log drops what a killed call logged after ``step``."""
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir), purge_step=step + 1 if step else None)


def progress_bar(start: int, total: int, enabled: bool) -> Any:
    """The run's tqdm bar over its steps, from ``start``."""
    from tqdm import tqdm

    return tqdm(total=total, initial=start, disable=not enabled, mininterval=5.0, desc="train")
