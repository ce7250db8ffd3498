"""A crash-safe journal of each session, with snapshots, so a restarted daemon finds its sessions
as they were (issue 13 §4).

A session is deterministic given what it was sent (DESIGN §5): ``integrate`` is a function of the
observe request, and a plan changes the session only through the :class:`PlanUpdate` it returns.
The journal therefore records the observe requests as received and the updates of the plans as
applied (never re-planning on replay), plus resets; every ``snapshot_every`` records a snapshot of
the whole :class:`SessionState` replaces the records before it.

Layout, all private to the daemon's user (directories 0700, files 0600: the header holds the
session's secret token)::

    state_dir/sessions/<session_id>/header.msgpack      one framed record: the session's creation
                                    journal-<k>.log     framed records after snapshot k
                                    snapshot-<k>.pt     torch.save of the state before journal-<k>
    state_dir/sessions/.broken-<id>-<n>/                sessions recovery could not read (kept)

A record is framed as ``[length u32 LE][crc32 u32 LE][msgpack body]`` (the crc covers the length
too; :mod:`magician.service.journal_records`), so a torn or corrupt record is detected; recovery keeps the records before the first bad one
and drops the rest with a warning naming the file and the byte offset: nothing after a bad record
can be trusted to follow it. Records are appended with ``os.write`` on an ``O_APPEND`` descriptor;
``fsync`` decides when they reach the disk (:data:`FSYNC_POLICIES`). Snapshots and headers are
always written to a temporary file, fsynced, renamed over the final name and the directory fsynced.

Not thread-safe: like the dispatcher, one worker thread owns a store and its journals.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import shutil
import time
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable

import msgpack
import torch

from magician.schemas import ObserveRequest, unpack
from magician.schemas.keys import check_name

from .errors import ServiceError
from .journal_records import frame, read_frames, pack_record, unpack_record, encode_update, decode_update, decode_value
from .session_state import SessionState
from .session_view import PlanUpdate

log = logging.getLogger("magician.service.journal")

FSYNC_POLICIES = ("always", "interval", "never")
"""``always``: every record is on disk before its call returns (the default); ``interval``: at most
one fsync every ``fsync_interval_s`` (the records of the last interval may be lost in a power cut,
never a process crash); ``never``: the OS writes back when it likes."""

SNAPSHOT_FORMAT = 1
HEADER_NAME = "header.msgpack"
_SEGMENT = re.compile(r"^journal-(\d{8})\.log$")
_SNAPSHOT = re.compile(r"^snapshot-(\d{8})\.pt$")


# ---------------------------------------------------------------------------------- files


def _private_dir(path: Path) -> None:
    """Create ``path`` (and missing parents) 0700; chmod it 0700 if it exists."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Write via a 0600 temporary file, fsync, rename over ``path``, fsync the directory: a crash
    leaves the old file or the new one, never a torn one."""
    temporary = path.with_name(path.name + ".tmp")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # whatever the umask
    with os.fdopen(fd, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
    _fsync_dir(path.parent)


def _numbered(directory: Path, pattern: re.Pattern) -> list[int]:
    return sorted(int(m.group(1)) for p in directory.iterdir() if (m := pattern.match(p.name)))


def _segment_path(directory: Path, k: int) -> Path:
    return directory / f"journal-{k:08d}.log"


def _snapshot_path(directory: Path, k: int) -> Path:
    return directory / f"snapshot-{k:08d}.pt"


def _check_session_id(session_id: str) -> str:
    check_name(session_id, "session id")
    if session_id.startswith("."):  # '.', '..' and the store's own .broken-* / .closed-* folders
        raise ValueError(f"session id {session_id!r} must not start with '.' to be journaled")
    return session_id


# ---------------------------------------------------------------------------------- the journal


@dataclass(frozen=True)
class _Policy:
    fsync: str
    snapshot_every: int
    fsync_interval_s: float


class SessionJournal:
    """The open journal of one session: append records, write snapshots, close or detach.

    Each record method returns once the record is written (and, under ``fsync="always"``, on disk);
    a write that fails raises ``OSError`` and leaves the journal as it was (a partial record is cut
    off again), so the caller can refuse the request it journals."""

    def __init__(self, directory: Path, session_id: str, policy: _Policy, segment: int,
                 records_since_snapshot: int = 0, last_plan: tuple[str | None, bytes] | None = None):
        self.directory = directory
        self.session_id = session_id
        self._policy = policy
        self._fd: int | None = None
        self._size = 0
        self._dirty = False
        self._synced_at = time.monotonic()
        self.records_since_snapshot = records_since_snapshot
        self._last_plan = last_plan  # in each snapshot: the records that held it are gone after it
        self._open_segment(segment)

    # -- records

    def observe(self, payload: bytes) -> None:
        """Record an observe request body, as received (msgpack bytes)."""
        self._append({"kind": "observe", "payload": bytes(payload)})

    def plan(self, update: PlanUpdate, request_id: str | None, reply: bytes) -> None:
        """Record an applied plan update, with the packed reply sent for it (retries get it again)."""
        self._append({"kind": "plan", "update": encode_update(update), "request_id": request_id,
                      "reply": bytes(reply)})
        self._last_plan = (request_id, bytes(reply))

    def reset(self) -> None:
        self._append({"kind": "reset"})
        self._last_plan = None

    # -- snapshots

    def maybe_snapshot(self, session: SessionState) -> bool:
        """Snapshot ``session`` once ``snapshot_every`` records have been written since the last
        one; returns whether it did. Call it after the session applied what was journaled."""
        if self.records_since_snapshot < self._policy.snapshot_every:
            return False
        self.snapshot(session)
        return True

    def snapshot(self, session: SessionState) -> None:
        """Write a snapshot of ``session`` now and continue in a fresh segment; the segments and
        snapshots it replaces are deleted once it is on disk."""
        self._check_open()
        k = self._segment + 1
        _write_snapshot(self.directory, k, self.session_id, session, self._last_plan)
        self._open_segment(k)
        self.records_since_snapshot = 0

    # -- ending

    def sync(self) -> None:
        """Force the records written so far onto the disk (``interval`` calls it when due)."""
        if self._fd is not None and self._dirty:
            os.fdatasync(self._fd)
            self._dirty = False
            self._synced_at = time.monotonic()

    def detach(self) -> None:
        """Close the journal, keeping it on disk (daemon shutdown): the session recovers next start."""
        if self._fd is None:
            return
        if self._policy.fsync != "never":
            self.sync()
        os.close(self._fd)
        self._fd = None

    def close(self) -> None:
        """The session was closed: delete its directory. It is first renamed out of the sessions'
        namespace (atomic), so a crash while deleting never brings back half a session."""
        self._append({"kind": "close"})
        os.close(self._fd)
        self._fd = None
        sessions = self.directory.parent
        grave = sessions / f".closed-{self.session_id}-{uuid.uuid4().hex[:8]}"
        os.rename(self.directory, grave)
        _fsync_dir(sessions)
        shutil.rmtree(grave, ignore_errors=True)  # what is left is removed by the next recover()

    # -- internals

    def _append(self, record: dict) -> None:
        self._check_open()
        record["t"] = time.time()
        parts = frame(pack_record(record))
        total = sum(len(p) for p in parts)
        try:
            written = os.writev(self._fd, parts)
            if written != total:  # regular files write all or fail; finish a short write anyway
                os.write(self._fd, b"".join(parts)[written:])
            self._after_write()
        except BaseException:
            self._cut_back()
            raise
        self._size += total
        self.records_since_snapshot += 1

    def _cut_back(self) -> None:
        """Remove a partly written record: a torn record in the middle would hide every later one."""
        try:
            os.ftruncate(self._fd, self._size)
        except OSError:
            log.exception("journal %s: cannot cut a failed record off; recovery will drop it and what follows",
                          _segment_path(self.directory, self._segment))

    def _after_write(self) -> None:
        self._dirty = True
        policy = self._policy
        if policy.fsync == "always" or (
                policy.fsync == "interval" and time.monotonic() - self._synced_at >= policy.fsync_interval_s):
            self.sync()

    def _open_segment(self, k: int) -> None:
        """Append to segment ``k`` from now on (created if missing) and delete what it supersedes."""
        path = _segment_path(self.directory, k)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.fchmod(fd, 0o600)
        if self._policy.fsync != "never":
            _fsync_dir(self.directory)
        if self._fd is not None:
            os.close(self._fd)
        self._fd, self._segment, self._size = fd, k, os.fstat(fd).st_size
        self._dirty = False
        if _snapshot_path(self.directory, k).exists():
            _remove_superseded(self.directory, k)

    def _check_open(self) -> None:
        if self._fd is None:
            raise RuntimeError(f"the journal of session {self.session_id!r} is closed or detached")


def _write_snapshot(directory: Path, k: int, session_id: str, session: SessionState,
                    last_plan: tuple[str | None, bytes] | None) -> None:
    """Snapshot ``k``: the state before segment ``k``, and the last plan's reply (its record goes)."""
    state = {"format": SNAPSHOT_FORMAT, "session_id": session_id, "saved_at": time.time(),
             "session": session.state_dict(),
             "last_plan": None if last_plan is None else {"request_id": last_plan[0], "reply": last_plan[1]}}
    _write_atomically(_snapshot_path(directory, k), lambda f: torch.save(state, f))


def _remove_superseded(directory: Path, k: int) -> None:
    """Delete the segments and snapshots before snapshot ``k``, and leftover temporary files."""
    for path in directory.iterdir():
        match = _SEGMENT.match(path.name) or _SNAPSHOT.match(path.name)
        if (match and int(match.group(1)) < k) or path.name.endswith(".tmp"):
            path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------- recovery


@dataclass
class RecoveredSession:
    """A session as found on disk: its header, its latest readable snapshot (``None``: none yet)
    and the records after it, in order."""

    session_id: str
    header: dict = field(repr=False)  # holds the session's secret token: never in a log line
    snapshot: dict | None = field(repr=False)
    records: list[dict] = field(repr=False)
    segment: int = 0
    """The segment the records after ``snapshot`` are appended to."""
    damaged: bool = False
    """A bad record was dropped or a snapshot was unreadable: reopening writes a fresh snapshot."""


class _Broken(Exception):
    """A session directory recovery cannot use (it is moved aside)."""


class JournalStore:
    """The journals of one planner's sessions under ``state_dir/sessions``.

    Args:
        state_dir: the daemon's state folder (created 0700 if missing).
        fsync: one of :data:`FSYNC_POLICIES`.
        snapshot_every: records between snapshots (:meth:`SessionJournal.maybe_snapshot`).
        fsync_interval_s: seconds between fsyncs under ``fsync="interval"``.
    """

    def __init__(self, state_dir: Path | str, fsync: str = "always", snapshot_every: int = 25,
                 fsync_interval_s: float = 1.0):
        if fsync not in FSYNC_POLICIES:
            raise ValueError(f"fsync policy {fsync!r} is not one of {', '.join(FSYNC_POLICIES)}")
        if snapshot_every < 1:
            raise ValueError(f"snapshot_every must be >= 1 record, got {snapshot_every}")
        if not fsync_interval_s > 0:
            raise ValueError(f"fsync_interval_s must be > 0 seconds, got {fsync_interval_s}")
        self.policy = _Policy(fsync, int(snapshot_every), float(fsync_interval_s))
        self.state_dir = Path(state_dir)
        self.sessions_dir = self.state_dir / "sessions"
        if not Path(state_dir).exists():
            _private_dir(Path(state_dir))
        _private_dir(self.sessions_dir)

    def create(self, session_id: str, header: dict) -> SessionJournal:
        """Start the journal of a new session; ``FileExistsError`` if its directory exists."""
        _check_session_id(session_id)
        if header.get("session_id", session_id) != session_id:
            raise ValueError(f"header names session {header['session_id']!r}, not {session_id!r}")
        directory = self.sessions_dir / session_id
        try:
            os.mkdir(directory, 0o700)
        except FileExistsError:
            raise FileExistsError(f"a journal of session {session_id!r} already exists in {self.sessions_dir}") from None
        try:
            os.chmod(directory, 0o700)
            body = pack_record({"session_id": session_id, **header})
            _write_atomically(directory / HEADER_NAME, lambda f: f.write(b"".join(frame(body))))
            journal = SessionJournal(directory, session_id, self.policy, segment=0)
            _fsync_dir(self.sessions_dir)
        except BaseException:  # nothing was acknowledged: leave no half-created session behind
            shutil.rmtree(directory, ignore_errors=True)
            raise
        return journal

    def recover(self) -> list[RecoveredSession]:
        """Every session on disk with a readable header, sorted by id. A session that cannot be
        read is logged and moved aside (``.broken-<id>-<n>``), never deleted; one that was being
        closed is deleted."""
        found = []
        for directory in sorted(self.sessions_dir.iterdir()):
            if directory.name.startswith(".closed-"):
                shutil.rmtree(directory, ignore_errors=True)
            if directory.name.startswith(".") or not directory.is_dir():
                continue
            try:
                recovered = _recover_session(directory)
            except _Broken as exc:
                self.set_aside(directory.name, str(exc))
                continue
            except Exception as exc:  # unreadable in a way nobody foresaw: keep the files, keep going
                self.set_aside(directory.name, f"{type(exc).__name__}: {exc}")
                continue
            if recovered is None:  # closed; the crash came before its directory was deleted
                shutil.rmtree(directory, ignore_errors=True)
                continue
            found.append(recovered)
        return sorted(found, key=lambda r: r.session_id)

    def reopen(self, recovered: RecoveredSession, session: SessionState) -> SessionJournal:
        """Continue the journal of a recovered session, ``session`` being its :func:`restore`.
        A damaged journal is first replaced by a snapshot of ``session``, so that new records never
        follow a bad one."""
        directory = self.sessions_dir / recovered.session_id
        last_plan = _last_plan(recovered)
        if not recovered.damaged:
            return SessionJournal(directory, recovered.session_id, self.policy, recovered.segment,
                                  records_since_snapshot=len(recovered.records), last_plan=last_plan)
        k = _next_number(directory)
        _write_snapshot(directory, k, recovered.session_id, session, last_plan)
        return SessionJournal(directory, recovered.session_id, self.policy, k, last_plan=last_plan)

    def set_aside(self, session_id: str, reason: str) -> Path | None:
        """Move a session's directory to ``.broken-<id>-<n>`` (kept for inspection, never deleted),
        e.g. one whose :func:`restore` failed; returns where it went (``None``: it could not move)."""
        n = 1
        while (target := self.sessions_dir / f".broken-{session_id}-{n}").exists():
            n += 1
        try:
            os.rename(self.sessions_dir / session_id, target)
        except OSError as exc:
            log.error("session %s cannot be recovered (%s) nor moved aside: %s", session_id, reason, exc)
            return None
        log.warning("session %s cannot be recovered (%s); moved aside to %s", session_id, reason, target)
        return target


def _next_number(directory: Path) -> int:
    """A segment number above every segment and snapshot (they will not be read again)."""
    return max([*_numbered(directory, _SEGMENT), *_numbered(directory, _SNAPSHOT), 0]) + 1


def _recover_session(directory: Path) -> RecoveredSession | None:
    """The session of ``directory``; ``None`` if it was closed; raises :class:`_Broken`."""
    header = _read_header(directory)
    snapshots, segments = _numbered(directory, _SNAPSHOT), _numbered(directory, _SEGMENT)
    last_segment = max(segments, default=0)
    damaged = False
    for base in [*reversed(snapshots), 0]:
        if not all(k in segments for k in range(base, last_segment + 1)):
            continue  # segments after this snapshot were deleted: a newer snapshot superseded it
        snapshot = _load_snapshot(directory, base, header["session_id"]) if base else None
        if base and snapshot is None:
            damaged = True
            continue
        records, bad = _read_records(directory, range(base, last_segment + 1))
        if any(r["kind"] == "close" for r in records):
            return None
        return RecoveredSession(header["session_id"], header, snapshot, records, segment=max(base, last_segment),
                                damaged=damaged or bad)
    raise _Broken("no readable snapshot and no complete journal from the session's creation")


def _read_header(directory: Path) -> dict:
    path = directory / HEADER_NAME
    if not path.is_file():
        raise _Broken(f"no {HEADER_NAME}")
    bodies, bad = read_frames(path)
    if bad is not None or len(bodies) != 1:
        raise _Broken(f"{HEADER_NAME} is not one intact record")
    try:
        header = decode_value(msgpack.unpackb(bodies[0], raw=False, strict_map_key=True))
    except (ValueError, msgpack.UnpackException) as exc:
        raise _Broken(f"{HEADER_NAME} is not msgpack: {exc}") from None
    if not isinstance(header, dict) or header.get("session_id") != directory.name:
        raise _Broken(f"{HEADER_NAME} does not name session {directory.name!r}")
    return header


def _load_snapshot(directory: Path, k: int, session_id: str) -> dict | None:
    path = _snapshot_path(directory, k)
    try:
        snapshot = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        log.warning("snapshot %s is unreadable (%s); trying an older one", path, exc)
        return None
    if not isinstance(snapshot, dict) or snapshot.get("format") != SNAPSHOT_FORMAT or \
            snapshot.get("session_id") != session_id:
        log.warning("snapshot %s is not a format-%d snapshot of session %s; trying an older one", path,
                    SNAPSHOT_FORMAT, session_id)
        return None
    return snapshot


def _read_records(directory: Path, numbers: range) -> tuple[list[dict], bool]:
    """The records of the segments ``numbers`` up to the first bad one; whether there was one."""
    records = []
    for k in numbers:
        path = _segment_path(directory, k)
        if not path.exists():  # the crash came between a snapshot and its segment
            continue
        bodies, bad = read_frames(path)
        for i, body in enumerate(bodies):
            try:
                records.append(unpack_record(body))
            except (ValueError, msgpack.UnpackException) as exc:
                log.warning("journal %s: record %d passes its crc32 but cannot be read (%s); dropping it and "
                            "everything after it", path, i, exc)
                return records, True
        if bad is not None:
            if k != numbers[-1]:
                log.warning("journal %s is damaged: the later segments of session %s are dropped too", path,
                            directory.name)
            return records, True
    return records, False


def _last_plan(recovered: RecoveredSession) -> tuple[str | None, bytes] | None:
    """The (request id, reply) of the last plan not followed by a reset (reset forgets everything)."""
    saved = (recovered.snapshot or {}).get("last_plan")
    last = None if saved is None else (saved["request_id"], saved["reply"])
    for record in recovered.records:
        if record["kind"] == "plan":
            last = (record["request_id"], record["reply"])
        elif record["kind"] == "reset":
            last = None
    return last


# ---------------------------------------------------------------------------------- replay


def _replay_observe(session: SessionState, record: dict) -> None:
    try:
        session.integrate(ObserveRequest.model_validate(unpack(record["payload"])))
    except ServiceError as exc:  # it failed live too, leaving the session as it was
        log.debug("session %s: a journaled frame is refused again on replay: %s", session.session_id, exc.message)


def _replay_plan(session: SessionState, record: dict) -> None:
    session.apply(decode_update(record["update"]))


def _replay_reset(session: SessionState, record: dict) -> None:
    session.reset()


REPLAY: dict[str, Callable[[SessionState, dict], None]] = {
    "observe": _replay_observe,
    "plan": _replay_plan,
    "reset": _replay_reset,
}
"""Record kind -> how it changes a session on replay ("close" never reaches a replay)."""


def restore(recovered: RecoveredSession,
            build: Callable[[dict], SessionState]) -> tuple[SessionState, tuple[str | None, bytes] | None]:
    """The session as it was: ``build(header)`` makes a fresh one (spec, device, strategy,
    occupancy), the snapshot is loaded into it and the later records replayed, without planning.
    Returns it with the last plan's ``(request_id, reply)``, ``None`` if there was none since
    the session's creation or its last reset."""
    session = build(recovered.header)
    if "created_at" in recovered.header:  # the session's creation, not this restore's
        session.created_at = float(recovered.header["created_at"])
    if recovered.snapshot is not None:
        session.load_state_dict(recovered.snapshot["session"])
    for record in recovered.records:
        REPLAY[record["kind"]](session, record)
    return session, _last_plan(recovered)
