"""Decoding ahead on a background thread: an iterator's items handed over a bounded queue."""

from __future__ import annotations

import queue
import threading
from typing import Iterator


class Prefetcher:
    """Runs an iterator in a daemon thread and hands its items over a bounded queue.

    Decoding (FFmpeg and the YUV->RGB conversion release the GIL) then overlaps the
    consumer's work (encoding, writing); the queue bounds memory to `depth` frames.
    """

    def __init__(self, items: Iterator, depth: int) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(items,), daemon=True, name="d4d-decode")
        self._thread.start()

    def _run(self, items: Iterator) -> None:
        try:
            for item in items:
                if not self._put(("item", item)):
                    return
            self._put(("end", None))
        except BaseException as e:  # handed to the consumer, raised there
            self._put(("error", e))
        finally:
            close = getattr(items, "close", None)
            if close:
                close()

    def _put(self, entry: tuple) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self):
        """The next item; None at the end; re-raises an error of the producer."""
        kind, value = self._queue.get()
        if kind == "error":
            raise value
        return value if kind == "item" else None

    def close(self) -> None:
        """Stop the thread (it closes the iterator) and wait for it."""
        self._stop.set()
        self._thread.join()


class Inline:
    """The :class:`Prefetcher` interface without a thread (prefetch=0: decode on the consumer's thread)."""

    def __init__(self, items: Iterator) -> None:
        self._items = items

    def get(self):
        """The next item; None at the end."""
        return next(self._items, None)

    def close(self) -> None:
        """Close the iterator."""
        self._items.close()


def prefetched(items: Iterator, depth: int) -> Prefetcher | Inline:
    """Items decoded `depth` ahead on a background thread, or on the caller's thread when depth is 0."""
    return Prefetcher(items, depth) if depth > 0 else Inline(items)
