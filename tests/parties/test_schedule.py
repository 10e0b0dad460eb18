"""The leader's schedule from public metadata."""

from parties.schedule import Scheduler


def test_request_ready_only_when_all_three_agree():
    s = Scheduler(max_batch=4)
    s.note(0, "r1", "d")
    s.note(1, "r1", "d")
    assert s.next_batch() == []
    s.note(2, "r1", "d")
    assert s.next_batch() == ["r1"]
    assert s.next_batch() == []


def test_order_batching_and_no_rerun():
    s = Scheduler(max_batch=2)
    for rid in ("a", "b", "c"):
        for p in (2, 1, 0):
            s.note(p, rid, "x")
    assert s.next_batch() == ["a", "b"]
    s.note(0, "a", "x")  # a late duplicate notice never reschedules
    assert s.next_batch() == ["c"]
    assert s.next_batch() == []


def test_mismatched_digests_rejected():
    s = Scheduler()
    s.note(0, "r", "d1")
    s.note(1, "r", "d1")
    s.note(2, "r", "d2")
    assert s.next_batch() == []
    (rejected,) = s.take_rejections()
    assert rejected[0] == "r" and "different public metadata" in rejected[1]


def test_missing_party_expires():
    s = Scheduler(arrival_deadline_s=5.0)
    s.note(0, "r", "d", now=0.0)
    s.note(2, "r", "d", now=1.0)
    s.expire(now=4.0)
    assert s.take_rejections() == []
    s.expire(now=6.0)
    (rejected,) = s.take_rejections()
    assert "parties [1]" in rejected[1]
    s.note(1, "r", "d", now=7.0)  # too late: stays rejected
    assert s.next_batch() == []


def test_batch_window_holds_a_lone_request_until_others_join_or_time_passes():
    s = Scheduler(max_batch=3, batch_window_s=1.0)
    for p in range(3):
        s.note(p, "a", "d", now=0.0)
    assert s.next_batch(now=0.5) == []
    for p in range(3):
        s.note(p, "b", "d", now=0.6)
    assert s.next_batch(now=1.1) == ["a", "b"]
    for rid in ("c", "d", "e"):
        for p in range(3):
            s.note(p, rid, "d", now=2.0)
    assert s.next_batch(now=2.0) == ["c", "d", "e"]  # a full batch does not wait


def test_a_request_ready_during_a_session_waits_for_that_sessions_clients():
    s = Scheduler(max_batch=4, batch_window_s=0.5)
    for p in range(3):
        s.note(p, "d", "x", now=10.0)  # ready while a session of a, b, c ran (10.0 .. 30.0)
    s.batch_finished(now=30.0)
    assert s.next_batch(now=30.1) == []  # waited 20 s already, but the session's clients are about to ask
    for rid in ("a2", "b2", "c2"):
        for p in range(3):
            s.note(p, rid, "x", now=30.2)
    assert s.next_batch(now=30.2) == ["d", "a2", "b2", "c2"]  # full: no wait
    for p in range(3):
        s.note(p, "e", "x", now=31.0)
    s.batch_finished(now=50.0)
    assert s.next_batch(now=50.2) == []
    assert s.next_batch(now=50.6) == ["e"]  # nobody else came within the window


def test_reports_queued_behind_a_long_session_do_not_expire_the_request():
    s = Scheduler(arrival_deadline_s=10.0)
    s.note(0, "r", "d", now=0.0)  # the leader and party 2 reported; the leader then ran a 27 s session
    s.batch_finished(now=27.0)
    s.note(2, "r", "d", now=27.0)
    s.expire(now=27.0)  # party 1's report is queued right behind party 2's
    assert s.take_rejections() == []
    s.note(1, "r", "d", now=27.0)
    assert s.next_batch(now=27.0) == ["r"]
    s.note(0, "q", "d", now=30.0)  # a party that never reports still expires, a deadline after the session
    s.batch_finished(now=35.0)
    s.expire(now=44.0)
    assert s.take_rejections() == []
    s.expire(now=45.5)
    (rejected,) = s.take_rejections()
    assert rejected[0] == "q" and "parties [1, 2]" in rejected[1]


def test_a_late_part_of_a_request_already_rejected_or_run_is_rejected_again():
    """So that the party holding the late part drops it: it would otherwise stay pending there for ever, counted
    against its client's requests in flight (parties.daemon's max_pending_per_client)."""
    s = Scheduler(arrival_deadline_s=1.0)
    s.note(1, "r", "d", now=0.0)
    s.expire(now=2.0)
    assert [rid for rid, _ in s.take_rejections()] == ["r"]
    s.note(2, "r", "d", now=3.0)  # party 2's part arrives after the rejection
    assert [(rid, "already run or rejected" in why) for rid, why in s.take_rejections()] == [("r", True)]
    for p in range(3):
        s.note(p, "ran", "d")
    assert s.next_batch() == ["ran"]
    s.note(1, "ran", "d")
    assert [rid for rid, _ in s.take_rejections()] == ["ran"] and s.next_batch() == []


def test_a_withdrawn_request_is_rejected_and_never_scheduled():
    s = Scheduler(max_batch=4)
    for p in range(3):
        s.note(p, "a", "d", now=0.0)
        s.note(p, "b", "d", now=0.0)
    s.note(0, "c", "d", now=0.0)  # not ready yet: only the leader's part
    s.withdraw(["a", "c"], "the leader relinked")
    assert sorted(rid for rid, _ in s.take_rejections()) == ["a", "c"]
    assert s.next_batch(now=10.0) == ["b"]
    s.withdraw(["b"], "too late")  # already run: nothing to reject
    assert s.take_rejections() == []


def _ready(s: Scheduler, rid: str, client: str, now: float) -> None:
    for p in (1, 2, 0):  # the leader's own part (party 0) names the client
        s.note(p, rid, "x", now=now, client=client if p == 0 else None)


def test_a_swarm_asking_every_cycle_starts_when_its_last_member_asks_not_a_window_later():
    """Four UAVs ask at fixed offsets (0, 30, 60, 90 ms) after each batch ends; a batch takes 2 s."""
    window, offsets, session_s = 0.5, (0.0, 0.03, 0.06, 0.09), 2.0
    s = Scheduler(max_batch=8, batch_window_s=window)
    clients = [f"uav-{k}" for k in range(4)]
    t, starts, waits = 0.0, [], []
    for cycle in range(4):
        arrivals = {f"{c}-{cycle}": t + off for c, off in zip(clients, offsets, strict=True)}
        clock = t
        batch: list[str] = []
        for rid, at in sorted(arrivals.items(), key=lambda kv: kv[1]):  # the leader polls as each part comes
            clock = at
            _ready(s, rid, rid.rsplit("-", 1)[0], at)
            batch = s.next_batch(now=clock)
            if batch:
                break
        if not batch:
            clock = max(arrivals.values()) + window
            batch = s.next_batch(now=clock)
        assert sorted(batch) == sorted(arrivals), f"cycle {cycle}: the swarm split: {batch}"
        starts.append(clock)
        waits.append(clock - max(arrivals.values()))
        s.batch_finished(now=clock + session_s)
        t = clock + session_s
    assert waits[0] == window  # the first cycle has no cohort yet: the window lets the swarm gather
    assert waits[1:] == [0.0, 0.0, 0.0]  # then each batch starts the moment its last member's request is ready


def test_a_cohort_member_that_stops_asking_delays_the_rest_by_at_most_the_window():
    s = Scheduler(max_batch=8, batch_window_s=0.5)
    _ready(s, "a1", "a", 0.0)
    _ready(s, "b1", "b", 0.0)
    assert s.next_batch(now=0.5) == ["a1", "b1"]
    s.batch_finished(now=1.0)
    _ready(s, "a2", "a", 1.0)  # b has landed and will not ask again
    assert s.next_batch(now=1.4) == []
    assert s.next_batch(now=1.5) == ["a2"]
    s.batch_finished(now=2.0)
    _ready(s, "a3", "a", 2.0)
    assert s.next_batch(now=2.0) == ["a3"]  # the cohort is now {a}: no wait at all


def test_a_client_with_many_queued_requests_does_not_hold_back_another():
    s = Scheduler(max_batch=3)
    for k in range(9):
        _ready(s, f"flood-{k}", "uav-0", float(k))
    _ready(s, "other", "uav-1", 10.0)
    first = s.next_batch(now=10.0)
    assert "other" in first and len(first) == 3  # one of the flood's, the other client's, then the flood's oldest
    assert first == ["flood-0", "other", "flood-1"]
    assert s.next_batch(now=10.0) == ["flood-2", "flood-3", "flood-4"]  # alone, a client fills batches in order


def test_with_batches_of_one_the_clients_take_turns():
    s = Scheduler(max_batch=1)
    for k in range(3):
        _ready(s, f"flood-{k}", "uav-0", float(k))
    _ready(s, "other", "uav-1", 5.0)
    order = [s.next_batch(now=5.0) for _ in range(4)]
    assert order == [["flood-0"], ["other"], ["flood-1"], ["flood-2"]]


def test_just_after_a_session_the_leader_waits_briefly_for_a_request_it_holds_from_another_client():
    from parties.schedule import FAIR_GRACE_S

    s = Scheduler(max_batch=1)
    _ready(s, "flood-0", "uav-0", 0.0)
    assert s.next_batch(now=0.0) == ["flood-0"]  # a session of uav-0's runs from 0 to 2 s
    _ready(s, "flood-1", "uav-0", 0.0)
    s.note(0, "other", "x", now=1.0, client="uav-1")  # the leader's part; parties 1 and 2 report it later
    s.batch_finished(now=2.0)
    assert s.next_batch(now=2.0 + FAIR_GRACE_S / 2) == []  # its reports are on their way
    s.note(1, "other", "x", now=2.01)
    s.note(2, "other", "x", now=2.01)
    assert s.next_batch(now=2.01) == ["other"]
    assert s.next_batch(now=2.02) == ["flood-1"]
    s.note(0, "late", "x", now=2.03, client="uav-1")  # never completed by the others: not waited for past the grace
    s.batch_finished(now=3.0)
    _ready(s, "flood-2", "uav-0", 3.0)
    assert s.next_batch(now=3.0 + 1.01 * FAIR_GRACE_S) == ["flood-2"]
