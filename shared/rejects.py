"""Counting and logging rejected messages (ARCHITECTURE.md: "a malformed message is
rejected with a logged, counted reason and never stops a loop").

Every process keeps one `RejectCounter`. A rejection has a *category* (the part of
the reason before the first ':' — "bad_json", "wrong_schema", "non_finite",
"invalid", "bad_bytes" from shared.messages.decode; "identity_swap", "jump",
"occluded", ... from the bridge) and a free-text detail. Each category is counted;
the log is rate-limited per category: the first `first_n` rejections are logged,
then every `every_k`-th, so a flood of bad frames cannot drown the log.
"""

from __future__ import annotations

import logging
import threading
from typing import TypeVar

from shared.messages import Message, Rejected, decode

M = TypeVar("M", bound=Message)

_log = logging.getLogger("shared.rejects")


def category_of(reason: str) -> str:
    """'bad_json: Expecting value' -> 'bad_json'; a reason without ':' is its own category."""
    head = str(reason).split(":", 1)[0].strip()
    return head or "unknown"


class RejectCounter:
    """Thread-safe counts of rejections by category, with rate-limited logging.

    `count(category, detail, key)` records one rejection; `reject(reason, key)` takes a
    full reason string ("category: detail", e.g. a shared.messages.Rejected).
    """

    def __init__(
        self,
        name: str = "",
        *,
        logger: logging.Logger | None = None,
        first_n: int = 5,
        every_k: int = 100,
        level: int = logging.WARNING,
    ) -> None:
        if first_n < 0 or every_k < 1:
            raise ValueError("first_n must be >= 0 and every_k >= 1")
        self.name = name
        self.log = logger or _log
        self.first_n = first_n
        self.every_k = every_k
        self.level = level
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- record
    def count(self, category: str, detail: str = "", key: str = "") -> int:
        """Count one rejection of `category`; returns that category's new count."""
        category = category or "unknown"
        with self._lock:
            n = self._counts.get(category, 0) + 1
            self._counts[category] = n
        if self._should_log(n):
            self._emit(category, detail, key, n)
        return n

    def reject(self, reason: str, key: str = "") -> str:
        """Count a full reason ("category: detail"); returns the category."""
        reason = str(reason)
        category = category_of(reason)
        detail = reason.split(":", 1)[1].strip() if ":" in reason else ""
        self.count(category, detail, key)
        return category

    def _should_log(self, n: int) -> bool:
        return n <= self.first_n or n % self.every_k == 0

    def _emit(self, category: str, detail: str, key: str, n: int) -> None:
        who = f"{self.name}: " if self.name else ""
        where = f" on {key}" if key else ""
        tail = ""
        if n == self.first_n and self.first_n > 0:
            tail = f" (further '{category}' rejections logged every {self.every_k})"
        elif n > self.first_n:
            tail = f" ({n} so far)"
        self.log.log(self.level, "%srejected%s: %s%s%s [#%d]", who, where, category,
                     f": {detail}" if detail else "", tail, n)

    # ---------------------------------------------------------------- read
    def snapshot(self) -> dict[str, int]:
        """A copy of the counts, by category (sorted)."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def __getitem__(self, category: str) -> int:
        with self._lock:
            return self._counts.get(category, 0)

    def get(self, category: str, default: int = 0) -> int:
        with self._lock:
            return self._counts.get(category, default)

    def reset(self) -> None:
        with self._lock:
            self._counts.clear()

    def __repr__(self) -> str:
        return f"RejectCounter({self.name!r}, {self.snapshot()})"


def decode_or_count(model: type[M], payload: bytes | bytearray | memoryview, counter: RejectCounter,
                    key: str = "") -> M | None:
    """shared.messages.decode, counting (and logging) a rejection: the message, or None."""
    msg = decode(model, payload)
    if isinstance(msg, Rejected):
        counter.reject(msg, key)
        return None
    return msg
