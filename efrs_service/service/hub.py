"""From the loop thread to every client: one hand-over per message, conflation per client.

The loop thread calls `publish()`, which schedules one callback on the event loop. That
callback stores the message as the latest, wakes long-polls and puts it in each WebSocket
client's one-message slot. A client that is still sending the previous message finds its slot
overwritten (counted as conflated), so nobody builds a backlog and a stuck client slows no one.
"""

from __future__ import annotations

import asyncio
import logging

from efrs_service.service.message import EstimateMessage

log = logging.getLogger(__name__)


class Client:
    """One WebSocket subscriber: the newest message it has not been sent yet, and replies owed."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.conflated = 0
        self.sent = 0
        self._slot: EstimateMessage | None = None
        self._replies: list[str] = []
        self._ready = asyncio.Event()

    def offer(self, message: EstimateMessage) -> None:
        if self._slot is not None:
            self.conflated += 1
        self._slot = message
        self._ready.set()

    def reply(self, text: str) -> None:
        """A control reply (a pong), sent by the same task as the messages: one writer per socket."""
        self._replies.append(text)
        self._ready.set()

    async def next(self) -> tuple[list[str], EstimateMessage | None]:
        await self._ready.wait()
        self._ready.clear()
        replies, self._replies = self._replies, []
        message, self._slot = self._slot, None
        return replies, message


class Hub:
    def __init__(self) -> None:
        self.latest: EstimateMessage | None = None
        self.clients: set[Client] = set()
        self.conflated_closed = 0  # conflation counts of clients already gone
        self.connected_total = 0
        self.rejected_total = 0  # clients closed for sending garbage or stalling
        self._loop: asyncio.AbstractEventLoop | None = None
        self._new = asyncio.Event()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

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
        for client in self.clients:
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
        if self.latest is not None:
            client.offer(self.latest)

    def remove(self, client: Client) -> None:
        if client in self.clients:
            self.clients.discard(client)
            self.conflated_closed += client.conflated

    @property
    def conflated_total(self) -> int:
        return self.conflated_closed + sum(c.conflated for c in self.clients)
