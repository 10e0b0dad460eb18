"""A session's abort carries the original cause to every party (and so to the client), never a secret.

Three parties over real zenoh (the mesh of tests/protocol/test_zenoh_transport.py), zenoh_transport.run_party:
a party whose program fails aborts with `abort_reason` (an engine error's text with its index, or only an
error's type), and a party that aborts because a peer aborted passes that reason on.  Before, the survivors
said only "party 1 aborted the session", and a UAV whose first error report came from such a survivor never
learnt that party 2 had left the network.
"""

from __future__ import annotations

import pytest
import torch

from protocol.mpc.errors import PeerAborted, PeerTimeout
from protocol.mpc.party import new_session_id
from protocol.net.zenoh_transport import ABORT_TAG, MAX_ABORT_REASON, ZenohTransport, abort_reason, run_party
from tests.protocol.test_zenoh_transport import DEPLOYMENT, mesh, run_threads

SECRET = 7340032123
"""A value that must never reach an abort's reason (an error message that quotes data)."""


def _run(fail: BaseException, waits_for: dict[int, int]) -> list:
    """Party 1 raises `fail`; party i (0 or 2) then waits for a frame from waits_for[i]."""
    sid = new_session_id()

    def program(party):
        if party.index == 1:
            raise fail
        src = waits_for[party.index]
        return party.exchange({}, {src: ((4,), torch.int64)})

    with mesh() as m:
        _, errors = run_threads(
            lambda i: run_party(m.sessions[i], DEPLOYMENT, sid, i, program, presence=m.presence[i], timeout_s=30))
    return errors


def test_an_engine_error_reaches_the_peers_with_the_party_it_happened_at():
    cause = PeerTimeout(2, "gpt2.generate/decode", 10.0)
    errors = _run(cause, {0: 1, 2: 1})
    assert errors[1] is cause
    for i in (0, 2):
        assert isinstance(errors[i], PeerAborted), errors
        assert errors[i].cause == f"at party 1: {cause}"
        assert str(errors[i]).startswith("party 1 aborted the session (op ")
        assert str(errors[i]).endswith(": at party 1: timed out after 10.0 s waiting for party 2 "
                                       "(op 'gpt2.generate/decode')"), str(errors[i])


def test_a_party_aborted_by_a_peer_passes_the_original_cause_on():
    # party 2 waits only for party 0, which waits for party 1: party 2 hears of the failure from party 0
    cause = PeerTimeout(2, "gpt2.generate/prefill", 10.0)
    errors = _run(cause, {0: 1, 2: 0})
    assert isinstance(errors[2], PeerAborted), errors
    assert str(errors[2]).startswith("party 0 aborted the session"), str(errors[2])
    assert errors[2].cause == f"at party 1: {cause}", errors[2].cause


def test_other_errors_reach_the_peers_by_type_only():
    errors = _run(RuntimeError(f"the share was {SECRET}"), {0: 1, 2: 1})
    for i in (0, 2):
        assert isinstance(errors[i], PeerAborted), errors
        assert errors[i].cause == "at party 1: internal error (RuntimeError)"
        assert str(SECRET) not in str(errors[i])


def test_abort_reasons_are_short_printable_and_never_a_valid_frame():
    long = PeerTimeout(2, "x" * 1000 + "\n\x1b[31m", 1.0)
    reason = abort_reason(1, long)
    assert len(reason) == MAX_ABORT_REASON and reason.isprintable() and reason.isascii()
    assert abort_reason(0, PeerAborted("party 1 aborted", "at party 1: why")) == "at party 1: why"
    assert abort_reason(0, KeyboardInterrupt()) == "at party 0: internal error (KeyboardInterrupt)"
    with mesh(parties=(0, 1)) as m:
        t = ZenohTransport(m.sessions[0], DEPLOYMENT, new_session_id().hex(), 0, peers=[1])
        try:
            with pytest.raises(Exception, match="reserved for abort"):
                t.send(1, ABORT_TAG + b"forged")
        finally:
            t.close()
