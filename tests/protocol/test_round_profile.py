"""The per-round breakdown benchmarks attach to a party: it counts what the meter counts and changes no result."""

import time

import torch

from protocol.mpc import arith, compare, io
from protocol.mpc.ring import decode
from protocol.mpc.round_profile import PHASES, RoundProfile
from protocol.mpc.runner import run_local


def _program(party, profile: bool):
    x = io.share_from_party(party, 0, torch.tensor([1.5, -2.0, 3.25]), (3,))
    y = io.share_from_party(party, 1, torch.tensor([0.5, 4.0, -1.0]), (3,))
    prof = RoundProfile() if profile else None
    party.profile = prof
    rounds0 = party.meter.total.rounds
    started = time.perf_counter()
    if prof is not None:
        prof.start()
    z = arith.mul(x, y)
    m = compare.argmax(z, dim=-1)
    if prof is not None:
        prof.stop()
    wall = time.perf_counter() - started
    rounds = party.meter.total.rounds - rounds0
    party.profile = None
    return {"z": decode(io.reveal(z), z.frac).tolist(), "m": io.reveal(m).tolist(), "rounds": rounds, "wall": wall,
            "prof": prof}


def test_a_profiled_run_counts_every_round_and_gives_the_same_results():
    plain = run_local(_program, False)
    profiled = run_local(_program, True)
    for a, b in zip(plain, profiled, strict=True):
        assert a["z"] == b["z"] and a["m"] == b["m"]
        assert a["rounds"] == b["rounds"]
    for r in profiled:
        prof = r["prof"]
        assert prof.rounds == r["rounds"] > 0
        assert all(prof.seconds[k] >= 0 for k in PHASES)
        assert sum(prof.seconds.values()) <= r["wall"] + 1e-3  # the phases split the window, never more
        assert prof.seconds["wait"] > 0 and prof.seconds["compute"] > 0
        assert prof.torch_calls > prof.rounds  # every round makes torch calls, counted by the mode
        per = prof.per_round_us()
        assert per["rounds"] == prof.rounds and per["torch_calls_per_round"] == prof.torch_calls / prof.rounds


def test_an_inactive_profile_records_nothing():
    def program(party):
        party.profile = RoundProfile()  # attached, never started
        x = io.share_from_party(party, 0, torch.tensor([2.0]), (1,))
        arith.mul(x, x)
        return party.profile

    for prof in run_local(program):
        assert prof.rounds == 0 and prof.torch_calls == 0 and sum(prof.seconds.values()) == 0
