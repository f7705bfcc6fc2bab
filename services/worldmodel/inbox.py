"""The worker's inbox, bounded per kind and robot (issue 23).

Zenoh callbacks put, the worker takes, in arrival order. Unbounded, a flood of big messages held
them all: 300 observations of 2.4 MB in 4 s grew the world model by 700 MB, and folding them in
(0.12 s each) kept an EFE query behind them for a minute. Now each (kind, robot) holds at most
``Cap.items`` messages and ``Cap.nbytes`` payload bytes; one past that evicts the oldest of its
kind and robot, counted and logged. The oldest goes, not the newest: the newest observation is
the one a decision waits for (``EfeRequest.min_belief_step``), and the belief takes the gap as it
takes any lost sample; of goals only the latest counts. Kinds without a cap (EFE queries) are
bounded by the worker, which counts them before they are put.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter, deque
from dataclasses import dataclass

log = logging.getLogger("aifnav.worker")


@dataclass(frozen=True)
class Cap:
    items: int
    nbytes: int  # payload bytes; the newest message is kept whatever its size


class Inbox:
    """A FIFO of ``(what, robot, item)`` with a :class:`Cap` per ``what`` and robot."""

    def __init__(self, caps: dict[str, Cap]) -> None:
        self.caps = caps
        self._items: deque[tuple[str, str, object, int]] = deque()
        self._held: Counter = Counter()  # (what, robot) → items held; (what, robot, "b") bytes
        self.dropped: Counter = Counter()  # (what, robot) → evicted
        self._cond = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        return len(self._items)

    def put(self, what: str, robot: str, item, nbytes: int = 0) -> None:
        with self._cond:
            cap = self.caps.get(what)
            if cap is not None:
                key = (what, robot)
                while self._held[key] and (self._held[key] >= cap.items
                                           or self._held[(*key, "b")] + nbytes > cap.nbytes):
                    self._evict(what, robot)
                self._held[key] += 1
                self._held[(*key, "b")] += nbytes
            self._items.append((what, robot, item, nbytes))
            self._cond.notify()

    def get(self, timeout: float = 0.0):
        """The oldest ``(what, robot, item)``, waiting up to ``timeout`` s; None once closed.
        Raises ``queue.Empty`` when nothing came."""
        with self._cond:
            if timeout > 0:
                self._cond.wait_for(lambda: self._items or self._closed, timeout)
            if self._closed:
                return None
            if not self._items:
                raise queue.Empty
            what, robot, item, nbytes = self._items.popleft()
            self._release(what, robot, nbytes)
            return what, robot, item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _release(self, what: str, robot: str, nbytes: int) -> None:
        if what in self.caps:
            self._held[what, robot] -= 1
            self._held[what, robot, "b"] -= nbytes

    def _evict(self, what: str, robot: str) -> None:
        for i, (w, r, _, nbytes) in enumerate(self._items):
            if w == what and r == robot:
                del self._items[i]
                self._release(w, r, nbytes)
                break
        self.dropped[what, robot] += 1
        n = self.dropped[what, robot]
        if n == 1 or n % 100 == 0:  # a flood logs a line per hundred, not per message
            log.warning("inbox full: dropped the oldest %s of %s (%d dropped so far; cap %s)",
                        what, robot, n, self.caps[what])
