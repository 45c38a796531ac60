"""The run's journal: every recorded message appended as it arrives, so that a killed orchestrator loses at most
the last flush interval of its recording, and ``report RUN_DIR`` can rebuild the rest.

``journal.msgpack`` is a stream of msgpack objects, which an append-only file survives: a SIGKILL leaves at most
one torn object at its end, and the reader stops cleanly there.

- First the header ``{"journal": FORMAT, "info": RunInfo.to_dict(), "t": wall time}``.
- Then each message the recorder kept, as its wire payload (a msgpack bin of the very bytes it decoded).
- And marks ``{"mark": "first_step" | "flush", "t": wall time}``: when the first state came and when the file was
  last flushed, for the timing of a rebuilt recording.

The writer flushes to the kernel at least every :data:`FLUSH_INTERVAL_S` (the buffer also writes itself out
whenever it holds 8 KiB): that survives the death of the process, not of the machine (no fsync, which would
put the disk on the recorder's path). It holds an exclusive ``flock`` on the file while it writes; the kernel
drops it when the process ends however it ends, so a journal nobody holds belongs to an orchestrator that is
gone.
"""

from __future__ import annotations

import fcntl
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from common.config import ConfigError
from network import wire
from orchestrator.processes.harness import record_timing
from orchestrator.results.record import Recording, RunInfo

log = logging.getLogger(__name__)

JOURNAL = "journal.msgpack"
FORMAT = "edmpc-journal/1"
FLUSH_INTERVAL_S = 0.5


class Journal:
    """The writer: opened at the start of a run, appended to by the recorder, closed at the end."""

    def __init__(self, path: Path, info: RunInfo, flush_interval_s: float = FLUSH_INTERVAL_S) -> None:
        """Start ``path`` afresh with the header; raises ConfigError if another run writes it."""
        self.path = Path(path)
        # not "wb": that would truncate another live run's journal before the lock; a large buffer, because
        # flush() decides when the kernel gets the records, not every 8 kB of a busy run
        self._fh = self.path.open("ab", buffering=1 << 20)
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.close()
            raise ConfigError("--out", f"{self.path} is being written by another run") from None
        self._fh.truncate(0)
        self._interval = flush_interval_s
        self._fh.write(msgpack.packb({"journal": FORMAT, "info": info.to_dict(), "t": time.time()}))
        self.flush()

    def append(self, payload: bytes) -> None:
        """Append one recorded message's wire payload."""
        self._fh.write(msgpack.packb(payload, use_bin_type=True))
        self.flush_if_due()

    def mark(self, name: str) -> None:
        """Append a timestamped mark."""
        self._fh.write(msgpack.packb({"mark": name, "t": time.time()}))

    def flush_if_due(self) -> None:
        """Flush when the last flush is :data:`FLUSH_INTERVAL_S` old (the run loop calls it between messages)."""
        if time.monotonic() - self._flushed >= self._interval:
            self.flush()

    def flush(self) -> None:
        """Hand everything appended so far to the kernel, behind a ``flush`` mark."""
        self.mark("flush")
        self._fh.flush()
        self._flushed = time.monotonic()

    def close(self) -> None:
        """Flush and close (which releases the lock)."""
        if not self._fh.closed:
            self.flush()
            self._fh.close()


def journal_in_use(path: Path) -> bool:
    """Whether a live process holds the journal's lock (its orchestrator still records)."""
    with Path(path).open("rb") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        return False


@dataclass(frozen=True)
class JournalContent:
    """What a journal holds, up to its last whole record.

    Attributes:
        info: the run's description (the header).
        started_at: wall time the journal was opened (s since the epoch).
        messages: the recorded messages in arrival order.
        marks: the last wall time of each mark (``first_step``, ``flush``).
        whole_bytes: bytes of whole records. torn_bytes: the bytes after them (a write cut by a kill).
        skipped: records that were neither a message nor a mark (counted, dropped).
    """

    info: RunInfo
    started_at: float
    messages: tuple[wire.Message, ...]
    marks: dict[str, float]
    whole_bytes: int
    torn_bytes: int
    skipped: int

    @property
    def ended_at(self) -> float:
        """The last wall time the journal vouches for: its last mark (or its start)."""
        return max(self.marks.values(), default=self.started_at)


def _records(path: Path) -> tuple[list[Any], int]:
    """The whole msgpack objects of the file and the bytes they take; a torn or garbled tail ends them."""
    records: list[Any] = []
    whole = 0
    with path.open("rb") as fh:
        unpacker = msgpack.Unpacker(fh, raw=False, max_bin_len=wire.MAX_MESSAGE_BYTES)
        try:
            for obj in unpacker:  # ends without an error at a torn last object
                records.append(obj)
                whole = unpacker.tell()
        except Exception as exc:  # msgpack raises several unrelated types on junk: what follows is lost
            log.warning("%s: unreadable after byte %d: %s", path, whole, exc)
    return records, whole


def _header(path: Path, records: list[Any]) -> tuple[RunInfo, float]:
    header = records[0] if records else None
    if not (isinstance(header, dict) and header.get("journal") == FORMAT):
        raise ConfigError(str(path), f"not an {FORMAT} journal (no header)")
    try:
        return RunInfo.from_dict(header["info"]), float(header["t"])
    except (KeyError, TypeError, ValueError) as exc:  # ConfigError is a ValueError
        raise ConfigError(str(path), f"bad header: {exc}") from None


def _mark(record: Any) -> tuple[str, float] | None:
    if isinstance(record, dict) and isinstance(record.get("mark"), str) and isinstance(record.get("t"), float):
        return record["mark"], record["t"]
    return None


def _message(record: Any) -> wire.Message | None:
    if not isinstance(record, bytes):
        return None
    try:
        return wire.decode(record)
    except wire.WireError:
        return None


def read_journal(path: Path) -> JournalContent:
    """Read a journal up to its last whole record; raises ConfigError if it has no valid header."""
    path = Path(path)
    records, whole = _records(path)
    info, started_at = _header(path, records)
    messages: list[wire.Message] = []
    marks: dict[str, float] = {}
    skipped = 0
    for record in records[1:]:
        if (mark := _mark(record)) is not None:
            marks[mark[0]] = mark[1]
        elif (msg := _message(record)) is not None:
            messages.append(msg)
        else:
            skipped += 1
    if skipped:
        log.warning("%s: %d records skipped", path, skipped)
    return JournalContent(info, started_at, tuple(messages), marks, whole, path.stat().st_size - whole, skipped)


def replay(content: JournalContent) -> Recording:
    """The recording the journal's messages make, with the timing its marks give."""
    rec = Recording(content.info)
    for msg in content.messages:
        rec.add(msg)
    first = content.marks.get("first_step")
    if first is not None:
        record_timing(rec, content.ended_at - first, first - content.started_at)
    return rec
