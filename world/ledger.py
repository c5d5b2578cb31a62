"""What is in force for a swarm, kept by the world and served to robots that start or restart:
the parameter updates (``params/state``) and the e-stop (``estop/state``).

The world hears every update (``params`` and ``robot/<id>/params``) and answers queries with the
updates in force, oldest first; a robot that starts or restarts mid-run asks before it moves and
applies those addressed to it exactly as if it had heard them live. Who may put an update is the
router's to check (the world is the router: with mutual TLS only the operator's certificate may
put on these keys); what each key may carry is the ledger's: an update on ``robot/<id>/params``
addresses robot ``<id>`` and no other (one that names other robots is dropped), and one that every
robot it addresses refused is dropped too, so a late joiner is never served what the swarm
refused (a robot's answer speaks for itself only: it cannot remove what the others run). The
ledger is bounded: an update addressed to robots outside the swarm is dropped; a later update
that addresses at least the same robots and sets at least the same fields supersedes an earlier
one once a robot accepted it (so a tune's thousand P-only updates leave one); at most
``MAX_UPDATES`` remain (the oldest go, logged).

The e-stop latches: once engaged it stays engaged until an explicit release, and a robot that
starts while it is engaged starts stopped.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading

from lcv import wire
from lcv.keys import Keys
from lcv.transport import Bus, WarnOnce, decode_or_warn, trust

log = logging.getLogger("lcv.world")
MAX_UPDATES = 64


def supersedes(new: wire.ParamsUpdate, old: wire.ParamsUpdate) -> bool:
    """Whether ``new`` leaves nothing of ``old`` in force: it addresses every robot ``old`` did
    and sets every field ``old`` set (an update is applied over the controller in force)."""
    if not set(old.controller) <= set(new.controller):
        return False
    if new.robots is None and new.group is None:
        return True
    if new.robots is not None:
        return old.robots is not None and set(old.robots) <= set(new.robots)
    return old.robots is None and old.group == new.group


class ParamsLedger:
    def __init__(
        self,
        bus: Bus,
        swarm: str,
        ids: tuple[str, ...] | None = None,
        groups: tuple[int, ...] | None = None,
        keep_estop: bool = False,
    ):
        """ids: the swarm's robots (None: any); groups: each one's group, in the order of ids.
        keep_estop: the e-stop is kept in the swarm's state folder on this machine (a launcher
        holds the name for several launches): a launch starts with the e-stop an earlier launch of
        the same holder left engaged, or that ``lcv estop engage`` latched between two launches."""
        self.bus, self.keys = bus, Keys(swarm)
        self._keeps_estop = keep_estop
        self.ids = None if ids is None else frozenset(ids)
        self.group_of = {} if ids is None or groups is None else dict(zip(ids, groups))
        self._updates: list[wire.ParamsUpdate] = []  # oldest first
        #: version -> (robots that accepted it, robots that refused it), from their acks
        self._answers: dict[int, tuple[set[str], set[str]]] = {}
        self.estop = wire.Estop(engaged=False, reason="never engaged")
        latched = trust.latched_estop(swarm) if keep_estop else None
        if latched is not None:
            self.estop = wire.Estop(engaged=True, reason=latched)
        self._lock = threading.Lock()
        self._warn_once = WarnOnce(log)
        self.queries: queue.Queue = queue.Queue()
        bus.subscribe(self.keys.params, self._on_update)
        for rid in ids if ids is not None else ("*",):  # the swarm's robots only: others never reach us
            bus.subscribe(
                self.keys.robot_params(rid) if rid != "*" else f"{self.keys.prefix}/robot/*/params", self._on_update
            )
        bus.subscribe(self.keys.estop, self._on_estop)
        bus.subscribe(self.keys.all_acks(), self._on_ack)
        bus.serve(self.keys.params_state, self.queries)
        bus.serve(self.keys.estop_state, self.queries)
        self._thread = threading.Thread(target=self._serve, name="ledger", daemon=True)
        self._thread.start()

    @property
    def updates(self) -> list[wire.ParamsUpdate]:
        """The updates in force, oldest first."""
        with self._lock:
            return list(self._updates)

    def _on_update(self, key: str, payload: bytes) -> None:
        u = decode_or_warn(payload, key, wire.ParamsUpdate, self._warn_once)
        if u is None:
            return
        rid = self.keys.speaker(key)  # robot/<id>/params: this robot's alone
        if rid is not None:
            if (u.robots is not None and u.robots != (rid,)) or u.group is not None:
                self._warn_once(
                    f"{key}:others", f"{key}: dropped update v{u.version}, which addresses robots other than {rid}"
                )
                return
            u = dataclasses.replace(u, robots=(rid,))
        if self.ids is not None and u.robots is not None and not set(u.robots) <= self.ids:
            self._warn_once(
                f"{key}:unknown",
                f"{key}: dropped update v{u.version} for robots outside the swarm "
                f"({', '.join(sorted(set(u.robots) - self.ids))})",
            )
            return
        with self._lock:
            if any(old.version == u.version for old in self._updates):
                return
            # kept beside what it would supersede until a robot accepts it (see _on_ack)
            self._keep(sorted([*self._updates, u], key=lambda x: x.version))

    def _keep(self, kept: list[wire.ParamsUpdate]) -> None:
        """Hold ``kept`` (oldest first), at most MAX_UPDATES of it; the lock is held."""
        if len(kept) > MAX_UPDATES:
            self._warn_once(
                "ledger-full",
                f"parameter ledger holds more than {MAX_UPDATES} updates that supersede none of each other: "
                "dropping the oldest",
            )
            kept = kept[-MAX_UPDATES:]
        self._updates = kept
        versions = {u.version for u in kept}
        self._answers = {v: a for v, a in self._answers.items() if v in versions}

    def _on_ack(self, key: str, payload: bytes) -> None:
        """Record each robot's answer to an update: the first acceptance puts it in force; an update
        every robot it addresses refused is dropped."""
        ack = decode_or_warn(payload, key, wire.Ack, self._warn_once)
        if ack is None or not self.keys.speaks_for(key, ack.id):
            return
        with self._lock:
            if not any(u.version == ack.version for u in self._updates):
                return
            accepted, refused = self._answers.setdefault(ack.version, (set(), set()))
            (u,) = [u for u in self._updates if u.version == ack.version]
            first = not accepted and ack.state != "rejected"
            (refused if ack.state == "rejected" else accepted).add(ack.id)
            targets = self._targets(u)
            if not accepted and targets and targets <= refused:  # no robot of it runs it: a robot
                # can refuse for itself only, so it never removes what the others run
                self._updates = [x for x in self._updates if x.version != u.version]
                log.warning(
                    "parameter update v%d dropped from the ledger: refused by %s", u.version, ", ".join(sorted(refused))
                )
            elif first:  # in force now: what it leaves nothing of goes
                self._keep([old for old in self._updates if old.version >= u.version or not supersedes(u, old)])

    def _targets(self, u: wire.ParamsUpdate) -> set[str]:
        """The robots of the swarm an update addresses (empty: not known here)."""
        if u.robots is not None:
            return set(u.robots)
        if self.ids is None or (u.group is not None and not self.group_of):
            return set()
        return {r for r in self.ids if u.group is None or self.group_of.get(r) == u.group}

    def _on_estop(self, key: str, payload: bytes) -> None:
        e = decode_or_warn(payload, key, wire.Estop, self._warn_once)
        if e is not None:
            with self._lock:
                changed, self.estop = e.engaged != self.estop.engaged, e
            if changed and self._keeps_estop:
                trust.keep_estop(self.keys.swarm, e.engaged, e.reason)

    def _serve(self) -> None:
        """Answer state queries on a thread of our own (not a zenoh callback)."""
        while True:
            q = self.queries.get()
            if q is None:
                return
            try:
                if str(q.selector).startswith(self.keys.estop_state):
                    with self._lock:
                        e = self.estop
                    q.reply(self.keys.estop_state, wire.encode(e))
                else:
                    q.reply(self.keys.params_state, wire.encode(wire.ParamsState(updates=tuple(self.updates))))
            finally:
                q.drop()

    def close(self) -> None:
        self.queries.put(None)
        self._thread.join(timeout=2.0)

    def latest_version(self) -> int:
        with self._lock:
            return max((u.version for u in self._updates), default=0)
