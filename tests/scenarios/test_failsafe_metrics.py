"""The demo's metrics count every failsafe a node took: the cycle's and the failsafe timer's own records."""

from scenarios.demo.metrics import failsafe_counts


def test_the_timers_failsafes_are_counted_beside_the_cycles():
    records = [
        {"type": "start"},
        {"type": "cycle", "decision": "approved"},
        {"type": "cycle", "decision": "source_error", "failsafe": "lost_link_return"},
        {"type": "failsafe", "failsafe": "mpc_lost_hold", "trigger": "mpc_lost_hold"},
        {"type": "failsafe", "failsafe": "low_battery_return", "trigger": "low_battery_return"},
        {"type": "cycle", "decision": "refused", "failsafe": "low_battery_return"},
        {"type": "end", "failsafe": "not a record of a decision"},
    ]
    assert failsafe_counts(records) == {"lost_link_return": 1, "mpc_lost_hold": 1, "low_battery_return": 2}
