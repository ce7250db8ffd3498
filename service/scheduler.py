"""Fair, bounded queueing of compute requests: one FIFO lane per session, lanes served round robin.

A lane runs one request at a time, so a session's requests keep their order whatever the number of
workers; between lanes the worker takes the next lane in turn, so one session's stream of plans
cannot starve another session's observes (it waits for at most the plan in progress). The bounds
on queued requests and queued bytes are checked when a request arrives: past them it is refused at
once, so a flood of large payloads never piles up in memory.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

PLANNER_LANE = "@planner"
"""The lane of planner-wide compute (create_session): a session id can never take this name."""


class QueueFull(Exception):
    """The request would exceed a queue bound; the message gives the figures."""

    def __init__(self, message: str, details: dict[str, Any]):
        super().__init__(message)
        self.details = details


@dataclass
class Job:
    """One accepted request waiting for (or running on) a worker."""

    lane: str
    size: int
    """payload bytes, counted against the queued-bytes bound while the job waits"""
    item: Any
    """what the worker needs (the query, the admitted request)"""
    enqueued_at: float = 0.0


@dataclass
class _Lane:
    jobs: deque = field(default_factory=deque)
    busy: bool = False


class FairQueue:
    """Lanes of jobs served round robin, one job per lane at a time; thread-safe."""

    def __init__(self, max_requests: int, max_bytes: int):
        self.max_requests = max_requests
        self.max_bytes = max_bytes
        self._lanes: dict[str, _Lane] = {}
        self._ready: deque[str] = deque()  # lanes with a job waiting and none running, in turn order
        self._queued = 0
        self._queued_bytes = 0
        self._running = 0
        self._closed = False
        self._cond = threading.Condition()

    # ------------------------------------------------------------------ producers

    def put(self, job: Job) -> None:
        """Queue ``job`` on its lane; raise :class:`QueueFull` past a bound (nothing is queued then)."""
        with self._cond:
            if self._closed:
                raise QueueFull("the planner is shutting down", {})
            if self._queued + 1 > self.max_requests:
                raise QueueFull(
                    f"{self._queued} requests are already queued (the maximum is {self.max_requests}); retry later",
                    {"queued_requests": self._queued, "max_queued_requests": self.max_requests},
                )
            if self._queued_bytes + job.size > self.max_bytes:
                raise QueueFull(
                    f"queueing {job.size} more payload bytes would exceed the bound of {self.max_bytes} "
                    f"({self._queued_bytes} queued); retry later",
                    {"queued_bytes": self._queued_bytes, "max_queued_bytes": self.max_bytes, "size": job.size},
                )
            lane = self._lanes.setdefault(job.lane, _Lane())
            lane.jobs.append(job)
            self._queued += 1
            self._queued_bytes += job.size
            if not lane.busy and len(lane.jobs) == 1:
                self._ready.append(job.lane)
                self._cond.notify()

    def drain(self, lane: str | None = None) -> list[Job]:
        """Remove and return the waiting jobs of ``lane`` (of every lane when ``None``); running
        jobs are not touched."""
        with self._cond:
            names = list(self._lanes) if lane is None else [lane]
            out: list[Job] = []
            for name in names:
                state = self._lanes.get(name)
                if state is None:
                    continue
                out.extend(state.jobs)
                state.jobs.clear()
                if name in self._ready:
                    self._ready.remove(name)
                if not state.busy:
                    del self._lanes[name]
            self._queued -= len(out)
            self._queued_bytes -= sum(job.size for job in out)
            return out

    def close(self) -> None:
        """Refuse new jobs and wake every waiting worker (``get`` then returns ``None`` once empty)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ------------------------------------------------------------------ workers

    def get(self, timeout: float | None = None) -> Job | None:
        """The next job in turn, or ``None`` on timeout or once closed and empty. The caller must
        call :meth:`done` with it."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._ready or self._closed, timeout):
                return None
            if not self._ready:
                return None
            name = self._ready.popleft()
            lane = self._lanes[name]
            job = lane.jobs.popleft()
            lane.busy = True
            self._queued -= 1
            self._queued_bytes -= job.size
            self._running += 1
            return job

    def done(self, job: Job) -> None:
        with self._cond:
            self._running -= 1
            lane = self._lanes[job.lane]
            lane.busy = False
            if lane.jobs:
                self._ready.append(job.lane)  # to the back: the other lanes go first
                self._cond.notify()
            else:
                del self._lanes[job.lane]

    # ------------------------------------------------------------------ figures

    def stats(self) -> dict[str, int]:
        with self._cond:
            return {"queued_requests": self._queued, "queued_bytes": self._queued_bytes, "running": self._running}
