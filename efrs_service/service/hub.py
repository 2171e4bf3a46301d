"""From the loop thread to every client: one hand-over per message, conflation per client.

The loop thread calls `publish()`, which schedules one callback on the event loop. That
callback stores the message as the latest and wakes long-polls. To each WebSocket client it
writes the message's frame, rendered and framed once for all of them, straight to the socket
when the client is keeping up. A client that is not (its socket's buffer is full, or its own
sender still holds an earlier message) gets the message in its one-message slot instead, which
its sender task sends when it can; a newer message overwrites the slot (counted as conflated),
so nobody builds a backlog and a stuck client slows no one.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from efrs_service.service.message import EstimateMessage

log = logging.getLogger(__name__)


WriteFrame = Callable[[bytes], bool]  # writes a framed message now, or says it cannot


class Client:
    """One WebSocket subscriber: the newest message it has not been sent yet, and replies owed.
    With `write_frame`, messages go straight to its socket while it keeps up."""

    def __init__(self, name: str, write_frame: WriteFrame | None = None, max_hz: float | None = None) -> None:
        self.name = name
        self.write_frame = write_frame
        self.conflated = 0
        self.rate_skipped = 0  # left out under the client's own max_hz
        self.sent = 0
        self._interval_ns = 0 if max_hz is None else int(1e9 / max_hz)
        self._next_due_ns = 0
        self._last_key: tuple[object, ...] | None = None
        self.sending = False  # its sender task holds a message: a direct write now would overtake it
        self._slot: EstimateMessage | None = None
        self._replies: list[str] = []
        self._ready = asyncio.Event()

    def wants(self, message: EstimateMessage) -> bool:
        """Under the client's max_hz, a message goes out when it is due, or at once when `valid` or
        `reason` changes: a rate cap never delays bad news (nor the end of it). A change of mode
        waits for its turn, as the client asked."""
        if self._interval_ns == 0:
            return True
        key = (message.valid, message.reason)
        if key == self._last_key and message.publish_host_ns < self._next_due_ns:
            self.rate_skipped += 1
            return False
        self._last_key, self._next_due_ns = key, message.publish_host_ns + self._interval_ns
        return True

    @property
    def keeps_up(self) -> bool:
        return self.write_frame is not None and self._slot is None and not self.sending

    def offer(self, message: EstimateMessage) -> None:
        if self._slot is not None:
            self.conflated += 1
        self._slot = message
        self._ready.set()

    def reply(self, text: str) -> None:
        """A control reply (a pong), sent by the client's sender task. Its writes and the hub's
        direct ones are each one whole frame in one transport write, so they never interleave."""
        self._replies.append(text)
        self._ready.set()

    async def next(self) -> tuple[list[str], EstimateMessage | None]:
        await self._ready.wait()
        self._ready.clear()
        replies, self._replies = self._replies, []
        message, self._slot = self._slot, None
        self.sending = message is not None
        return replies, message


class Hub:
    def __init__(self) -> None:
        self.latest: EstimateMessage | None = None
        self.direct_total = 0  # messages written straight to a socket by the fan-out
        self.clients: set[Client] = set()
        self.conflated_closed = 0  # conflation counts of clients already gone
        self.rate_skipped_closed = 0
        self.connected_total = 0
        self.rejected_total = 0  # clients closed for sending garbage or stalling
        self._loop: asyncio.AbstractEventLoop | None = None
        self._frame_of: Callable[[EstimateMessage], bytes] | None = None
        self._new = asyncio.Event()

    def bind(self, loop: asyncio.AbstractEventLoop, frame_of: Callable[[EstimateMessage], bytes] | None = None) -> None:
        """`frame_of`: a message as sent now, as a complete WebSocket frame (for direct writes)."""
        self._loop = loop
        self._frame_of = frame_of

    # -- the loop thread ----------------------------------------------------------------

    def publish(self, message: EstimateMessage) -> None:
        """Thread-safe: hands `message` to the event loop once, whatever the number of clients."""
        loop = self._loop
        if loop is None or loop.is_closed():
            self.latest = message
            return
        try:
            loop.call_soon_threadsafe(self._deliver, message)
        except RuntimeError:  # the event loop closed between the check and the call: shutting down
            self.latest = message

    # -- the event loop ---------------------------------------------------------------------

    def _deliver(self, message: EstimateMessage) -> None:
        self.latest = message
        woken, self._new = self._new, asyncio.Event()
        woken.set()
        frame: bytes | None = None
        for client in self.clients:
            if not client.wants(message):
                continue
            if client.keeps_up and self._frame_of is not None:
                if frame is None:
                    frame = self._frame_of(message)
                if client.write_frame(frame):  # type: ignore[misc]  # keeps_up: it has one
                    client.sent += 1
                    self.direct_total += 1
                    continue
            client.offer(message)

    async def wait_after(self, seq: int, timeout_s: float) -> EstimateMessage | None:
        """The first message with a sequence above `seq`; None if none comes within `timeout_s`."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self.latest is None or self.latest.seq <= seq:
            remaining = deadline - loop.time()
            if remaining <= 0:
                return None
            try:
                await asyncio.wait_for(self._new.wait(), remaining)
            except TimeoutError:
                return None
        return self.latest

    def add(self, client: Client) -> None:
        self.clients.add(client)
        self.connected_total += 1
        if self.latest is not None and client.wants(self.latest):
            client.offer(self.latest)

    def remove(self, client: Client) -> None:
        if client in self.clients:
            self.clients.discard(client)
            self.conflated_closed += client.conflated
            self.rate_skipped_closed += client.rate_skipped

    @property
    def conflated_total(self) -> int:
        return self.conflated_closed + sum(c.conflated for c in self.clients)

    @property
    def rate_skipped_total(self) -> int:
        return self.rate_skipped_closed + sum(c.rate_skipped for c in self.clients)
