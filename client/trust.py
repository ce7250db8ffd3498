"""Which replies come from the planner this client discovered (issue 13 §2).

Zenoh says who answered a query (``reply.replier_id``: the Zenoh id of the replying node and the
entity id of its queryable) but not who declared a liveliness token: in zenoh 1.10 a liveliness
sample has ``source_info is None``, a liveliness ``get`` reply has ``replier_id is None``, and two
nodes declaring the same key are seen as one token (one PUT, and no DELETE while either remains).
So the daemon names itself in a second token, :func:`owned_alive_key` (``.../alive/<zid>``), next to
the plain ``.../alive``; the SDK subscribes to :func:`alive_selector`, which matches both, keeps the
owners it sees (:func:`owner_of`, :class:`PlannerOwners`) and takes only the replies whose replier
is one of them (:func:`is_from`).

This is a consistency check, NOT authentication. A Zenoh id is chosen by the node itself (config
key ``id``) and a token's key is whatever its declarer writes, so a hostile node can claim the
planner's zid. What it does catch: a stray or careless queryable on the planner's keys (it has no
token), and two daemons started under the same planner name (two owners: warned about). To keep
hostile nodes out, use TLS, authentication and access control: docs/zenoh/SECURITY.md.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Iterable

import zenoh

from magician.schemas import alive_key
from magician.schemas.keys import ZENOH_ID as _ZID
from magician.schemas.keys import alive_selector, owned_alive_key  # noqa: F401 (re-exported)

log = logging.getLogger("magician.client")

def owner_of(sample: Any) -> str | None:
    """The Zenoh id named by a liveliness sample of :func:`alive_selector`, as a string; ``None`` for
    the plain ``.../alive`` token (a daemon that does not name itself) or any other key.

    ``sample``: a ``zenoh.Sample`` (only its ``key_expr`` is read).
    """
    key = str(sample.key_expr)
    head, sep, tail = key.rpartition("/")
    if not sep or not head.endswith("/alive") or not _ZID.match(tail):
        return None
    try:
        if owned_alive_key(head.split("/")[1], tail) != key:
            return None
    except ValueError:  # a planner chunk that is not a planner name
        return None
    return tail


def replier_of(reply: Any) -> str | None:
    """The Zenoh id of the node that sent ``reply`` (a ``zenoh.Reply``), as a string; ``None`` for a
    reply made locally by Zenoh (the ``b"Timeout"`` error has no replier)."""
    replier = reply.replier_id
    return None if replier is None else str(replier.zid)


def is_from(reply: Any, owners: Iterable[str]) -> bool:
    """Whether ``reply`` was sent by one of ``owners`` (Zenoh ids as strings, see :func:`owner_of`)."""
    replier = replier_of(reply)
    return replier is not None and replier in set(owners)


class PlannerOwners:
    """The owners of one planner name's liveliness tokens, as a client sees them.

    Fed by the liveliness thread (:meth:`update` with every sample of :func:`alive_selector`),
    read by the calling threads (:meth:`accepts`); thread-safe. Logs a warning when the name is
    claimed by more than one node, and once per foreign replier.
    """

    def __init__(self, planner: str):
        self.planner = planner
        self._lock = threading.Lock()
        self._owners: set[str] = set()
        self._plain = False  # the plain ``.../alive`` token is seen
        self._warned: set[str] = set()

    def update(self, sample: Any) -> None:
        """Apply one liveliness sample (PUT adds its owner, DELETE removes it)."""
        owner = owner_of(sample)
        put = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if owner is None:
                if str(sample.key_expr) == alive_key(self.planner):
                    self._plain = put
                return
            if put:
                self._owners.add(owner)
            else:
                self._owners.discard(owner)
            owners = sorted(self._owners)
        if put and len(owners) > 1:
            log.warning("planner %r is announced by %d Zenoh nodes (%s): two daemons under one --planner name?",
                        self.planner, len(owners), ", ".join(owners))

    @property
    def owners(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._owners)

    @property
    def ready(self) -> bool:
        """Whether any token of the planner is seen (owned or plain)."""
        with self._lock:
            return bool(self._owners) or self._plain

    def accepts(self, reply: Any) -> bool:
        """Whether to take ``reply``: it comes from an owner, or no owner is known yet (a daemon that
        does not name itself, or before its token arrived: then nothing can be checked).

        A reply Zenoh made locally (``replier_id is None``: the ``b"Timeout"`` error) is accepted;
        handle it before or after, by its payload. A refused reply is logged once per replier.
        """
        replier = replier_of(reply)
        if replier is None:
            return True
        with self._lock:
            if not self._owners or replier in self._owners:
                return True
            first = replier not in self._warned
            self._warned.add(replier)
            owners = sorted(self._owners)
        if first:
            log.warning("ignoring replies for planner %r from Zenoh node %s: the planner is %s",
                        self.planner, replier, ", ".join(owners))
        return False
