"""Stopping a long training at a step boundary, with its checkpoint, on SIGINT or SIGTERM.

`graceful_stop()` is a context manager: inside it, the first SIGINT (Ctrl-C) or SIGTERM does not
stop the process but sets the yielded request; the training loops (`benchmark.converge`, the
epoch trainer in `benchmark.training`) look at it after every step, write their checkpoint and
raise `Interrupted`, so rerunning the same command resumes from that very step. A second SIGINT
after a first one stops at once (KeyboardInterrupt: at most the steps since the last checkpoint
are lost); any other repeat only repeats the request.

Sweep workers take their stop requests from the sweep instead of from signals: `ignore_signals`
(their pool initializer) makes a worker deaf to SIGINT and SIGTERM (a Ctrl-C reaches every process
of the terminal; a worker dying of it would break the pool and lose the other cells' steps) and
watches the sweep's shared event; a request then also reads as set when that event is, or when the
sweep process itself has died (killed with SIGKILL or by the kernel's OOM killer): a worker then
saves its checkpoint and stops instead of training on for hours with no one to report to.

Handlers can only be installed in a process's main thread; elsewhere the context installs none.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import threading
from contextlib import contextmanager

from benchmark.errors import BenchError

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
TRAINING_STOP = "stopping after this training step and saving a checkpoint"
_watched: list = []          # events (anything with is_set()) that request a stop in this process


class Interrupted(BenchError):
    """A run stopped on request after saving what it had done; exit code 128 + the signal number."""

    def __init__(self, message: str, signum: int | None = None):
        super().__init__(message)
        self.signum = int(signal.SIGINT if signum is None else signum)      # None: not a signal of ours
        self.exit_code = 128 + self.signum


class StopRequest:
    """What `graceful_stop` yields. `requested`: None, or what asked for the stop.

    The signal received is kept for the process (`_pending`), not for the context: a request
    that arrives as a training ends (its last epoch, its final evaluation) is still pending when
    the runner looks again (`raise_if_stop_requested`), until `stopped` turns it into the
    Interrupted that ends the run."""

    def __init__(self, message: str = TRAINING_STOP):
        self.message = message

    @property
    def signum(self) -> int | None:
        return _pending["signum"]

    @property
    def requested(self) -> str | None:
        if _pending["signum"] is not None:
            return signal.Signals(_pending["signum"]).name
        return next((getattr(event, "reason", "the sweep's stop request") for event in _watched if event.is_set()),
                    None)

    def handle(self, signum, frame) -> None:
        _pending["interrupts"] += signum == signal.SIGINT
        if _pending["interrupts"] > 1:
            raise KeyboardInterrupt
        if _pending["signum"] is None:
            _pending["signum"] = signum
            print(f"bench: {signal.Signals(signum).name} received: {self.message} (Ctrl-C again stops at once)",
                  file=sys.stderr, flush=True)

    def stopped(self, message: str) -> Interrupted:
        """The Interrupted that answers this request (`message` says what was saved); the request
        is consumed, so the process may train again."""
        exc = Interrupted(message.format(by=self.requested), _pending["signum"])
        _pending.update(signum=None, interrupts=0)
        return exc


_pending = {"signum": None, "interrupts": 0}      # the stop signal received in this process, if any


def raise_if_signalled(message: str) -> None:
    """Interrupted (see StopRequest.stopped) if a stop signal is pending in this process; `message`
    may hold "{by}". A sweep's request is not looked at: a sweep cell that is past its training
    finishes, as its worker promises."""
    if _pending["signum"] is not None:
        raise StopRequest().stopped(message)


@contextmanager
def graceful_stop(message: str = TRAINING_STOP):
    """A StopRequest set by SIGINT / SIGTERM while the context is open (main thread only);
    `message` is printed, with the signal's name, when the first one arrives."""
    request = StopRequest(message)
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {s: signal.signal(s, request.handle) for s in STOP_SIGNALS}
    try:
        yield request
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class ParentGone:
    """An event that reads as set once the process that started this one is no longer alive."""

    reason = "the end of the sweep process"

    def __init__(self):
        self._parent = multiprocessing.parent_process()

    def is_set(self) -> bool:
        return self._parent is not None and not self._parent.is_alive()


def ignore_signals(event) -> None:
    """Pool initializer of a sweep worker: ignore SIGINT and SIGTERM, stop when `event` is set or
    the sweep process has died."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    _watched.extend([event, ParentGone()])


def stop_was_requested() -> bool:
    """Whether a watched event (a sweep's stop request) is set in this process."""
    return any(event.is_set() for event in _watched)
