"""Nothing a process is sent can kill it unseen: oversized payloads are dropped before decoding,
and a handler's exception is logged with the key, counted, and survived (``guard``). Shared by
the Zenoh bus and the memory bus, so unit tests see the same behaviour."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("lcv.transport")

#: A subscription payload larger than this is dropped before decoding [bytes]. The largest
#: message a subscriber expects is a lockstep Tick of 10^4 robots (about 0.3 MB); episode replies
#: travel as query replies, which this does not limit.
MAX_MESSAGE_BYTES = 1 << 20


class Faults:
    """What a process's handlers refused or survived: oversized payloads and handler errors, by
    key (logged the first time for each key), so that nothing it is sent can kill it unseen."""

    def __init__(self) -> None:
        self.oversized: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self._lock = threading.Lock()

    def fits(self, key: str, payload: bytes | int) -> bool:
        """Whether a payload (or its size in bytes) is small enough to decode; logs the first drop."""
        size = payload if isinstance(payload, int) else len(payload)
        if size <= MAX_MESSAGE_BYTES:
            return True
        with self._lock:
            first = key not in self.oversized
            self.oversized[key] = self.oversized.get(key, 0) + 1
        if first:
            log.warning("%s: dropped a message of %d bytes (limit %d) before decoding", key, size, MAX_MESSAGE_BYTES)
        return False

    def error(self, key: str, e: BaseException) -> None:
        with self._lock:
            first = key not in self.errors
            self.errors[key] = self.errors.get(key, 0) + 1
        if first:
            log.error(
                "%s: a handler failed (%s: %s); the message is dropped, the process goes on",
                key,
                type(e).__name__,
                e,
                exc_info=e,
            )


def guard(callback: Callable[[str, bytes], None], faults: Faults) -> Callable[[str, bytes], None]:
    """callback(key, payload) that drops oversized payloads and survives its own exceptions."""

    def guarded(key: str, payload: bytes) -> None:
        if not faults.fits(key, payload):
            return
        try:
            callback(key, payload)
        except Exception as e:  # a handler bug must not kill the process or a zenoh thread
            faults.error(key, e)

    return guarded
