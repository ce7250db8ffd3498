"""The daemon among hostile peers and under load (issue 13): session tokens, plan deadlines and
cancellation, fair scheduling, control procedures that never wait behind compute, payload and
memory budgets, SIGTERM during a plan. Real daemons over real Zenoh on loopback.

No test here asserts a wall-clock time: "health does not wait behind a plan" is checked as an order
of events (health answers while the plan is still running); bench/health_under_load.py measures
the latencies.
"""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from magician.client import Cancelled, PermissionDenied, PlannerClient, PlannerUnavailable, ResourceExhausted
from magician.schemas import ENCODING, PROTOCOL_VERSION, PlanParams, pack, procedure_key, session_key, unpack

LONG = dict(horizon=200, beam_width=256, execute_steps=1)
"""Plan parameters whose search runs far longer than any deadline the tests set."""


def long_spec(small_spec):
    return small_spec(strategy="magician", params=PlanParams(horizon=10, deadline_s=60.0))


class Background:
    """A call run on its own thread; ``result`` or ``error`` once it is done."""

    def __init__(self, fn, *args, **kwargs):
        self.result = self.error = None
        self.done_at: float | None = None
        self._thread = threading.Thread(target=self._run, args=(fn, args, kwargs), daemon=True)
        self._thread.start()

    def _run(self, fn, args, kwargs):
        try:
            self.result = fn(*args, **kwargs)
        except Exception as exc:  # kept for the test to assert on
            self.error = exc
        self.done_at = time.monotonic()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float = 60.0):
        self._thread.join(timeout)
        assert not self._thread.is_alive(), "the call did not return"
        return self


def wait_until(condition, timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} not reached within {timeout} s"
        time.sleep(0.02)


def wait_running(client: PlannerClient, n: int = 1) -> None:
    wait_until(lambda: client.metrics().running >= n, what=f"{n} request(s) running")


def raw(client: PlannerClient, key: str, body: dict | bytes | None, timeout: float = 10.0) -> tuple[bool, dict]:
    payload = body if isinstance(body, (bytes, type(None))) else msgpack.packb(body, use_bin_type=True)
    for reply in client.zenoh_session.get(key, payload=payload, encoding=ENCODING, timeout=timeout):
        if reply.ok is not None:
            return True, unpack(reply.ok.payload.to_bytes())
        return False, unpack(reply.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


# ---------------------------------------------------------------- tokens


def test_without_its_token_a_session_can_be_neither_read_fed_reset_nor_closed(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        assert len(session.token) >= 32 and set(session.token) <= set("0123456789abcdef")  # >= 128 bits; never "-x..."
        session.observe(*frame(spec))
        depth, pose = frame(spec)
        for procedure, body in [("state", {}), ("observe", {"seq": 5, "depth": depth, "pose": pose}),
                                ("plan", {}), ("reset", {}), ("close", {}), ("cancel", {})]:
            for token in (None, "not-the-token", session.token[:-1]):
                fields = {"protocol_version": PROTOCOL_VERSION, **body}
                if token is not None:
                    fields["token"] = token
                ok, reply = raw(client, session_key(client.planner, session.id, procedure), pack(fields))
                assert not ok and reply["code"] == "permission_denied", (procedure, token, reply)
                assert "token" in reply["message"]
        state = session.state()
        assert state.n_frames == 1 and state.n_plans == 0  # nothing reached the session


def test_list_sessions_shows_only_the_callers_sessions(daemon, client, small_spec):
    with PlannerClient(daemon.endpoint, planner=daemon.planner) as other:
        other.wait_until_ready(10.0)
        with client.create_session(small_spec(), session_id="mine-1") as mine, \
                other.create_session(small_spec(), session_id="theirs-1") as theirs:
            assert {s.session_id for s in client.list_sessions()} >= {mine.id}
            assert theirs.id not in {s.session_id for s in client.list_sessions()}
            assert {s.session_id for s in other.list_sessions()} == {theirs.id}
            with pytest.raises(PermissionDenied):
                other.session(mine.id, token=theirs.token)
            assert other.session(mine.id, token=mine.token).id == mine.id  # the token is the capability


# ---------------------------------------------------------------- deadlines, cancel, fairness


def test_plan_past_its_deadline_returns_its_best_so_far(client, small_spec, frame):
    spec = long_spec(small_spec)
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        plan = session.plan(timeout=60.0, deadline_s=1.0, **LONG)
        assert plan.status.value == "deadline", plan.reason
        assert "deadline_s 1 s passed" in plan.reason and len(plan.actions) < LONG["horizon"]
        assert plan.poses.shape == (len(plan.actions), 4, 4)


def test_cancel_stops_the_running_plan_and_drops_the_queued_requests(client, small_spec, frame):
    spec = long_spec(small_spec)
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        running = Background(session.plan, timeout=60.0, **LONG)
        wait_running(client)
        queued = Background(session.plan, timeout=60.0, **LONG)
        wait_until(lambda: client.metrics().queued_requests >= 1, what="a queued plan")
        assert session.cancel() == 2
        running.join()
        queued.join()
        assert running.error is None and running.result.status.value == "cancelled"
        assert isinstance(queued.error, Cancelled) and "cancelled before it ran" in str(queued.error)
        assert session.state().n_plans == 1  # the cancelled plan counts, the dropped one never ran


def test_health_and_metrics_answer_while_a_long_plan_runs(client, small_spec, frame):
    spec = long_spec(small_spec)
    with client.create_session(spec) as session:
        session.observe(*frame(spec))
        plan = Background(session.plan, timeout=60.0, deadline_s=8.0, **LONG)
        wait_running(client)
        for _ in range(5):
            assert client.health().status == "ok"
            assert client.metrics().running == 1
            assert plan.running  # answered while the plan was still computing, not after it
        session.cancel()
        plan.join()


def test_another_sessions_observe_does_not_wait_behind_a_queue_of_plans(client, small_spec, frame):
    """Round robin: B's observe, sent after A queued two long plans, completes before A's second."""
    spec = long_spec(small_spec)
    with client.create_session(spec) as a, client.create_session(spec) as b:
        a.observe(*frame(spec))
        first = Background(a.plan, timeout=60.0, deadline_s=2.0, **LONG)
        wait_running(client)
        second = Background(a.plan, timeout=60.0, deadline_s=2.0, **LONG)
        wait_until(lambda: client.metrics().queued_requests >= 1, what="A's second plan queued")
        observed = Background(b.observe, *frame(spec))
        for call in (first, second, observed):
            call.join()
        assert observed.error is None and observed.result.integrated
        assert first.done_at <= observed.done_at < second.done_at


# ---------------------------------------------------------------- budgets


def test_payload_flood_is_refused_as_it_arrives_and_the_daemon_stays_within_budget(spawn_daemon, small_spec):
    own = spawn_daemon("flood", "--max-memory", "2G", "--max-request-bytes", "8M")
    with PlannerClient(own.endpoint, planner=own.planner, timeout=30.0) as c:
        c.wait_until_ready(10.0)
        blob = b"\0" * (40 * 2**20)
        codes = []
        for _ in range(12):  # 480 MB in all, each far over the 8 MB limit
            ok, body = raw(c, procedure_key(own.planner, "health"), blob, timeout=30.0)
            codes.append(None if ok else body["code"])
        assert codes == ["resource_exhausted"] * 12
        metrics = c.metrics()
        assert metrics.rss_bytes < metrics.memory_budget_bytes
        assert metrics.refused.get("resource_exhausted", 0) >= 12
        assert c.health().status == "ok"
    assert own.process.poll() is None


def test_sessions_over_the_memory_budget_are_refused_with_the_figures(spawn_daemon, small_spec):
    own = spawn_daemon("budget", "--max-memory", "3G")
    with PlannerClient(own.endpoint, planner=own.planner, timeout=60.0) as c:
        c.wait_until_ready(10.0)
        heavy = small_spec(planner={"proxy_density": 16.0})
        opened = []
        with pytest.raises(ResourceExhausted) as refused:
            for _ in range(8):
                opened.append(c.create_session(heavy))
        assert 1 <= len(opened) < 8  # some fit, then the budget said no
        assert refused.value.details["estimate_bytes"] > 0 and refused.value.details["budget_bytes"] == 3 * 2**30
        assert "memory budget" in refused.value.message and "MiB" in refused.value.message
        metrics = c.metrics()
        assert metrics.memory_reserved_bytes <= 3 * 2**30 and metrics.n_sessions == len(opened)
        opened[0].close()
        opened.append(c.create_session(heavy))  # closing one frees its reservation
        assert c.health().status == "ok"


def test_huge_planning_camera_is_refused_at_creation(client, small_spec):
    from magician.client import InvalidArgument
    from magician.schemas import Intrinsics

    spec = small_spec(planning_intrinsics=Intrinsics.from_vertical_fov(16384, 16384))
    with pytest.raises((ResourceExhausted, InvalidArgument)):
        client.create_session(spec)
    assert client.health().status == "ok"


# ---------------------------------------------------------------- shutdown


def test_sigterm_during_a_plan_replies_before_exit(spawn_daemon, small_spec, frame):
    own = spawn_daemon("term")
    spec = long_spec(small_spec)
    with PlannerClient(own.endpoint, planner=own.planner, timeout=60.0, retry_s=0.0) as c:
        c.wait_until_ready(10.0)
        session = c.create_session(spec)
        session.observe(*frame(spec))
        plan = Background(session.plan, timeout=60.0, **LONG)
        wait_running(c)
        queued = Background(session.observe, *frame(spec, 6.0))
        wait_until(lambda: c.metrics().queued_requests >= 1, what="a queued observe")
        assert own.stop() == 0
        plan.join()
        queued.join()
        assert plan.error is None and plan.result.status.value == "cancelled"
        assert isinstance(queued.error, PlannerUnavailable)
        assert "shutting down" in str(queued.error)


def test_past_the_queue_bound_requests_are_refused_at_once(spawn_daemon, small_spec, frame):
    own = spawn_daemon("queue", "--max-queued-requests", "2")
    spec = long_spec(small_spec)
    with PlannerClient(own.endpoint, planner=own.planner, timeout=60.0, retry_s=0) as c:
        c.wait_until_ready(10.0)
        session = c.create_session(spec)
        session.observe(*frame(spec))
        calls = [Background(session.plan, timeout=60.0, deadline_s=3.0, **LONG)]
        wait_running(c)
        calls += [Background(session.plan, timeout=60.0, deadline_s=0.5, **LONG) for _ in range(4)]
        for call in calls:
            call.join()
        refused = [call.error for call in calls if call.error is not None]
        assert len(refused) == 2 and all(isinstance(e, ResourceExhausted) for e in refused)
        assert "requests are already queued" in str(refused[0])
        assert all(call.result.status.value == "deadline" for call in calls if call.error is None)


def test_schema_procedure_serves_every_procedures_json_schema(client):
    from magician.schemas import PROCEDURES

    schemas = client.schema()
    assert list(schemas) == list(PROCEDURES)
    plan = schemas["plan"]["request"]
    assert {"type": "number", "exclusiveMinimum": 0.0, "maximum": 3600.0} in plan["properties"]["deadline_s"]["anyOf"]
    assert "token" in plan["properties"]


def test_last_seq_is_the_highest_integrated_seq(client, small_spec, frame):
    spec = small_spec()
    with client.create_session(spec) as session:
        session.observe(*frame(spec), seq=7)
        session.observe(*frame(spec, 6.0), seq=3)  # late, out of order: integrated, but 7 stays the highest
        state = session.state()
        assert state.n_frames == 2 and state.last_seq == 7
        assert client.session(session.id, session.token).next_seq == 8
