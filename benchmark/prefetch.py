"""Batches gathered ahead of the model: a background thread and a bounded queue.

`Prefetcher(batches, convert, device)` iterates `batches` (numpy `Batch`es) in one daemon thread,
applies `convert` there (e.g. `TensorBatch.from_batch`, CPU tensors), pins the tensors' memory
when `device` is CUDA, and hands them over through a queue of at most `depth` items; the caller's
thread moves each to `device` (non-blocking from pinned memory) as it takes it. The order of the
items is the order of `batches`, so training is unchanged; only the waiting moves.

numpy's gathering releases the GIL in its copies, so on a multi-core CPU the gather runs beside
the torch step. `waited` counts the seconds the caller spent blocked on the queue (the data stall).
An exception in the thread is raised in the caller at the item where it happened.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator

_DONE = object()


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


def pin(value):
    """`value` with every torch tensor in it (dataclass fields, dicts, lists) in pinned memory."""
    import torch

    if isinstance(value, torch.Tensor):
        return value.pin_memory()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: pin(getattr(value, f.name)) for f in dataclasses.fields(value)
                                             if f.init})
    if isinstance(value, dict):
        return {k: pin(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(pin(v) for v in value)
    return value


class Prefetcher:
    """An iterable over `convert(batch)` for each batch of `batches`, produced ahead in a thread.

    device: None or "cpu" = items are returned as converted; a CUDA device = pinned in the thread,
    then `.to(device, non_blocking=True)` in the caller. depth: items produced ahead (>= 1).
    Iterate it once; leaving the loop early stops the thread.
    """

    def __init__(self, batches: Iterable, convert: Callable | None = None, device=None, depth: int = 2):
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self.batches, self.convert, self.depth = batches, convert, depth
        self.device = None if device is None else _device(device)
        self.waited = 0.0          # seconds the caller spent blocked on the queue
        self.items = 0

    def __iter__(self) -> Iterator:
        cuda = self.device is not None and self.device.type == "cuda"
        slots: queue.Queue = queue.Queue(maxsize=self.depth)
        stop = threading.Event()

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    slots.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def work():
            try:
                for batch in self.batches:
                    item = self.convert(batch) if self.convert is not None else batch
                    if cuda:
                        item = pin(item)
                    if not put(item):
                        return
            except BaseException as exc:  # noqa: BLE001 - handed to the caller, raised there
                put(_Failure(exc))
                return
            put(_DONE)

        thread = threading.Thread(target=work, name="batch-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                started = time.perf_counter()
                item = slots.get()
                self.waited += time.perf_counter() - started
                if item is _DONE:
                    return
                if isinstance(item, _Failure):
                    raise item.exc
                self.items += 1
                if cuda:
                    item = item.to(self.device, non_blocking=True)
                elif self.device is not None and self.device.type != "cpu":
                    item = item.to(self.device)
                yield item
        finally:
            stop.set()
            thread.join()


def prefetch(batches: Iterable, convert: Callable | None = None, device=None, depth: int = 2) -> Prefetcher:
    """`Prefetcher(batches, convert, device, depth)` (see the class)."""
    return Prefetcher(batches, convert, device, depth)


def _device(device):
    import torch

    return device if isinstance(device, torch.device) else torch.device(device)
