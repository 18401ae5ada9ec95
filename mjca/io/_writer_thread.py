"""An mcap ``Writer`` driven by a thread of its own, so that the chunks' compression overlaps
the caller's work.

mcap's writer is pure Python and compresses each chunk (about 1 MB) with zstd as the chunk
fills, inside ``add_message``: for a simulation that records 30 depth images a second, that is
a good part of the loop. ``BackgroundWriter`` takes the messages in batches and adds them in a
thread, in the order given; zstandard (and zlib's CRC) release the GIL while they work, so the
compression runs on another core. The file is byte for byte what the plain writer makes of
the same calls.

A message's data may be *deferred*: a callable, called in the writer's thread when the
message's turn comes, that returns the bytes, or None to leave the message out (a frame whose
rendering failed). The simulator hands its depth images over this way before they are made,
so that the messages keep the order of the plain loop.

Every other call (``register_schema``, ``register_channel``, ``add_metadata``, ``finish``, ...)
first waits for the messages handed over so far, then runs in the caller's thread: the writer
is never used by two threads at once. An error in the thread is raised by the caller's next
call; the thread ends with ``stop()`` (``SessionWriter`` stops it when it closes or discards).
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Callable

__all__ = ["BackgroundWriter"]

_STOP = object()


class BackgroundWriter:
    """``writer``'s methods, its ``add_message`` run by a thread (see the module).

    Args:
        writer: an ``mcap.writer.Writer`` (started or not).
        batch_bytes: messages are handed over in batches of about this many bytes of data.
        max_batches: batches waiting at most; beyond, the caller waits for the thread.
    """

    def __init__(self, writer, *, batch_bytes: int = 256 * 1024, max_batches: int = 64):
        self._writer = writer
        self._batch_bytes = int(batch_bytes)
        self._batch: list[tuple] = []
        self._size = 0
        self._queue: queue.Queue = queue.Queue(maxsize=int(max_batches))
        self._error: BaseException | None = None
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="mjca-mcap-writer", daemon=True)
        self._thread.start()

    # -- the caller's side ------------------------------------------------------------------

    def add_message(self, channel_id: int, log_time: int, data: bytes | Callable[[], bytes | None],
                    publish_time: int, sequence: int = 0) -> None:
        """``Writer.add_message``, handed to the thread; ``data`` may be deferred (see the module)."""
        self._batch.append((channel_id, log_time, data, publish_time, sequence))
        if not callable(data):
            self._size += len(data)
            if self._size >= self._batch_bytes:
                self._hand_over()

    def drain(self) -> None:
        """Wait until every message handed over is in the writer; raise the thread's error."""
        self._hand_over()
        self._queue.join()
        self._raise()

    def stop(self) -> None:
        """End the thread (the messages not yet added are dropped); safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        self._batch = []
        while True:  # make room for the stop mark: what waits is dropped
            try:
                self._queue.put_nowait(_STOP)
                break
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self._queue.task_done()
                except queue.Empty:
                    pass
        self._thread.join(timeout=10.0)

    def __getattr__(self, name: str) -> Any:
        # any other method of the writer: after the messages handed over, in this thread
        attribute = getattr(self._writer, name)
        if not callable(attribute):
            return attribute

        def call(*args, **kwargs):
            self.drain()
            return attribute(*args, **kwargs)

        return call

    def _hand_over(self) -> None:
        self._raise()
        if self._stopped:
            raise RuntimeError("the MCAP writer's thread is stopped")
        if self._batch:
            batch, self._batch, self._size = self._batch, [], 0
            self._queue.put(batch)

    def _raise(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"writing the MCAP file failed: {self._error!r}") from self._error

    # -- the thread -------------------------------------------------------------------------

    def _run(self) -> None:
        add = self._writer.add_message
        while True:
            batch = self._queue.get()
            try:
                if batch is _STOP:
                    return
                if self._error is not None:
                    continue  # failed: the rest is dropped, the caller raises
                for channel_id, log_time, data, publish_time, sequence in batch:
                    if callable(data):
                        data = data()
                        if data is None:
                            continue
                    add(channel_id, log_time, data, publish_time, sequence)
            except BaseException as exc:  # noqa: BLE001 -- handed to the caller
                self._error = exc
            finally:
                self._queue.task_done()
