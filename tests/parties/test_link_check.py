"""parties.link_check: echo probes over a party's links, on a fake control channel (no zenoh)."""

from __future__ import annotations

import threading
import time

from parties.link_check import Echo, LinkChecker


class Wire:
    """Two checkers whose control channels reach each other, unless a direction is cut."""

    def __init__(self, timeout_s: float = 0.5) -> None:
        self.cut: set[tuple[int, int]] = set()  # (from, to) directions that drop everything
        self.matched = threading.Event()
        self.matched.set()
        self.seen: list[tuple[int, int, bytes]] = []
        self.nodes = {i: LinkChecker(lambda peer, payload, i=i: self._send(i, peer, payload),
                                     lambda peer: self.matched.is_set(), timeout_s=timeout_s) for i in (0, 2)}
        for node in self.nodes.values():
            node.start()

    def _send(self, frm: int, to: int, payload: bytes) -> None:
        self.seen.append((frm, to, payload))
        if (frm, to) not in self.cut:
            assert self.nodes[to].intercept(frm, payload)

    def close(self) -> None:
        for node in self.nodes.values():
            node.close()


def _wait_failed(checker: LinkChecker, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        failed = checker.failed()
        if failed:
            return failed
        time.sleep(0.01)
    return []


def test_a_working_link_echoes():
    wire = Wire()
    try:
        wire.nodes[2].watch(0)
        deadline = time.monotonic() + 2
        while wire.nodes[2].pending() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert wire.nodes[2].pending() == set()
        assert _wait_failed(wire.nodes[2], 0.8) == []
        kinds = [(frm, to, Echo.model_validate_json(p).type) for frm, to, p in wire.seen]
        assert kinds == [(2, 0, "ping"), (0, 2, "pong")]
    finally:
        wire.close()


def test_a_link_dead_in_either_direction_fails_once():
    for cut in [(0, 2), (2, 0)]:
        wire = Wire()
        wire.cut.add(cut)
        try:
            wire.nodes[2].watch(0)
            assert _wait_failed(wire.nodes[2], 3) == [0]
            assert wire.nodes[2].pending() == set()
            assert _wait_failed(wire.nodes[2], 0.8) == []  # reported once
        finally:
            wire.close()


def test_a_publisher_that_never_matches_fails_and_nothing_is_sent():
    wire = Wire()
    wire.matched.clear()
    try:
        wire.nodes[2].watch(0)
        assert _wait_failed(wire.nodes[2], 3) == [0]
        assert wire.seen == []
    finally:
        wire.close()


def test_a_stale_or_foreign_pong_does_not_complete_a_probe_and_other_messages_pass():
    wire = Wire()
    wire.cut.add((2, 0))
    try:
        checker = wire.nodes[2]
        checker.watch(0)
        assert checker.intercept(0, Echo(type="pong", nonce="0" * 32).model_dump_json().encode())
        assert checker.pending() == {0}
        assert not checker.intercept(0, b'{"type":"run","request_ids":[]}')
        assert not checker.intercept(0, b'{"type":"pong","nonce":"not hex"}')  # left to the caller to reject
        assert _wait_failed(checker, 3) == [0]
    finally:
        wire.close()


def test_send_failures_while_the_session_reopens_are_survived():
    def broken(peer: int, payload: bytes) -> None:
        raise KeyError(peer)

    checker = LinkChecker(broken, lambda peer: True, timeout_s=0.3)
    checker.start()
    try:
        checker.watch(0)
        checker.intercept(0, Echo(type="ping", nonce="1" * 32).model_dump_json().encode())  # the pong fails
        assert _wait_failed(checker, 3) == [0]
        checker.watch(1)
        checker.reset()
        assert checker.pending() == set() and _wait_failed(checker, 0.6) == []
    finally:
        checker.close()


def test_a_daemon_relink_reopens_its_session_and_retries_a_failed_open(monkeypatch):
    """PartyDaemon._relink (what a failed check triggers): a new zenoh session with everything declared again;
    an open that fails (the listen port not free yet) is retried; a second relink soon after is deferred."""
    from parties import daemon as daemon_mod
    from protocol.bench.processes import free_addresses

    d = daemon_mod.PartyDaemon(daemon_mod.DaemonConfig(party=2, deployment="relink-test", insecure=True,
                                                       addresses=free_addresses(3), op_timeout_s=2))
    d.start()
    try:
        old_zid = str(d.session.info.zid())
        real_open, calls = d._open_network, []

        def flaky_open() -> None:
            calls.append(1)
            if len(calls) == 1:
                raise OSError("address in use")
            real_open()

        monkeypatch.setattr(d, "_open_network", flaky_open)
        monkeypatch.setattr(daemon_mod.time, "sleep", lambda s: None)
        d._relink([0])
        assert len(calls) == 2
        assert str(d.session.info.zid()) != old_zid
        assert len(d._entities) == 2 and sorted(d._ctl_pubs) == [0, 1]
        assert d.presence.is_alive("compute-server")  # its own token again
        new_zid = str(d.session.info.zid())
        d._relink([0])  # too soon: deferred, the link is checked again instead
        assert str(d.session.info.zid()) == new_zid and d._links.pending() == {0}
    finally:
        d.close()
    assert d.session is None
