"""Statistical privacy check: what one party receives does not depend on the secret.

For a program that shares a secret from party 0, multiplies (fused truncation),
truncates, takes the MSB, does a bit injection and reveals only to party 0, we
record everything party 1 (and, separately, party 2) receives, plus the party's
own share components.  Running the program with secret s1 and with secret s2 (a
tensor of N copies of one value, so every element is an independent sample),
each message position and each own component gives two samples that must have
the same distribution: two-sample KS on ring elements mapped to [0, 1), chi-square
on byte histograms of bit-packed payloads.  To catch leaks that show only in a
combination (a message masked with a key the receiver holds), sums and
differences of every pair of int64 items, and XORs of own bit components with
every byte item, are compared as well.  Bonferroni over all comparisons.

The same distinguisher is then run on deliberately leaky variants written here,
and must reject them (p < 1e-6): the test is able to fail.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy import stats

from protocol.mpc import arith, boolean, framing, io, ring
from protocol.mpc.ring import to_unsigned_float
from protocol.mpc.runner import run_local
from protocol.mpc.transport import InMemoryHub
from tests.protocol.conftest import open_arith

N = 20_000
S1, S2 = 1.5, -1234.25
FAMILY_ALPHA = 1e-4
LEAK_P = 1e-6
_NP = {1: np.dtype("<i8"), 2: np.dtype("u1")}


# -- recording views ----------------------------------------------------------------
def record(program, secret: float) -> tuple[dict[int, list[tuple[int, bytes]]], list]:
    """Run `program(party, secret_tensor)`; return frames received by each party (in
    per-link order, with sender) and the programs' results."""
    hub = InMemoryHub()
    frames: list[tuple[int, int, bytes]] = []
    hub.taps.append(lambda frm, to, frame: frames.append((frm, to, bytes(frame))))
    results = run_local(program, torch.full((N,), secret, dtype=torch.float64), hub=hub)
    received: dict[int, list[tuple[int, bytes]]] = {0: [], 1: [], 2: []}
    for frm, to, frame in frames:  # list order is per-link order (a party's sends are sequential)
        received[to].append((frm, frame))
    return received, results


def view_items(received: list[tuple[int, bytes]], own: dict[str, torch.Tensor]):
    """Split a party's view into named int64 rows of length N and named byte rows."""
    ints: dict[str, np.ndarray] = {}
    byts: dict[str, np.ndarray] = {}
    count: dict[int, int] = {}
    for frm, frame in received:
        k = count[frm] = count.get(frm, -1) + 1
        header = framing.HEADER.unpack_from(frame, 0)
        label = header[9].rstrip(b"\0").decode()
        if label == "setup":  # X25519 public keys: independent of any input
            continue
        dcode, ndim = header[2], header[3]
        shape = tuple(header[10 : 10 + ndim])
        payload = np.frombuffer(frame, dtype=_NP[dcode], offset=framing.HEADER_BYTES).reshape(shape).copy()
        name = f"from{frm}#{k}:{label}"
        if dcode == 1:
            assert payload.size % N == 0, (name, shape)
            for r, row in enumerate(payload.reshape(-1, N)):
                ints[f"{name}[{r}]"] = row
        else:
            rows = payload.reshape(-1, shape[-1]) if ndim >= 2 else payload.reshape(1, -1)
            for r, row in enumerate(rows):
                byts[f"{name}[{r}]"] = row
    own_bits: dict[str, np.ndarray] = {}
    for key, t in own.items():
        if t.dtype == torch.int64:
            ints[f"own:{key}"] = t.reshape(-1).numpy()
        else:  # 0/1 bit components: compare packed, like bits on the wire
            own_bits[f"own:{key}"] = boolean.bits_to_plane(t.reshape(-1)).numpy()
    byts.update(own_bits)
    return ints, byts, list(own_bits)


def _ks(a: np.ndarray, b: np.ndarray) -> float:
    ua = to_unsigned_float(torch.from_numpy(np.ascontiguousarray(a)))
    ub = to_unsigned_float(torch.from_numpy(np.ascontiguousarray(b)))
    if np.array_equal(np.unique(ua), np.unique(ub)) and len(np.unique(ua)) == 1:
        return 1.0  # same constant in both samples
    return float(stats.ks_2samp(ua, ub, method="asymp").pvalue)


def _chi2_bytes(a: np.ndarray, b: np.ndarray) -> float:
    table = np.stack([np.bincount(a, minlength=256), np.bincount(b, minlength=256)])
    table = table[:, table.sum(axis=0) > 0]
    if table.shape[1] < 2:
        return 1.0  # both samples the same single byte value
    return float(stats.chi2_contingency(table, correction=False).pvalue)


def compare_views(v1, v2) -> tuple[float, int, str]:
    """All comparisons between the two views; returns (min p, number of tests, worst item)."""
    ints1, bytes1, own_bits = v1
    ints2, bytes2, _ = v2
    # the transcript's structure (which messages, which shapes) must not depend on the secret
    assert sorted(ints1) == sorted(ints2) and sorted(bytes1) == sorted(bytes2)
    assert all(ints1[k].shape == ints2[k].shape for k in ints1)
    assert all(bytes1[k].shape == bytes2[k].shape for k in bytes1)
    pvals: list[tuple[float, str]] = []
    for k in ints1:
        pvals.append((_ks(ints1[k], ints2[k]), k))
    for k1, k2 in itertools.combinations(list(ints1), 2):
        a1, b1 = torch.from_numpy(ints1[k1]), torch.from_numpy(ints1[k2])
        a2, b2 = torch.from_numpy(ints2[k1]), torch.from_numpy(ints2[k2])
        pvals.append((_ks((a1 + b1).numpy(), (a2 + b2).numpy()), f"{k1} + {k2}"))
        pvals.append((_ks((a1 - b1).numpy(), (a2 - b2).numpy()), f"{k1} - {k2}"))
    for k in bytes1:
        pvals.append((_chi2_bytes(bytes1[k], bytes2[k]), k))
    for o in own_bits:
        for k in bytes1:
            if k != o and bytes1[k].shape == bytes1[o].shape:
                pvals.append((_chi2_bytes(bytes1[k] ^ bytes1[o], bytes2[k] ^ bytes2[o]), f"{k} ^ {o}"))
    p, name = min(pvals)
    return p, len(pvals), name


def views_for(program, observer: int):
    out = []
    for secret in (S1, S2):
        received, results = record(program, secret)
        out.append(view_items(received[observer], results[observer]))
    return out


# -- the programs ----------------------------------------------------------------------
def secure_program(party, secret):
    x = io.share_from_party(party, 0, secret if party.index == 0 else None, (N,))
    y = x * x  # fused multiplication + truncation
    t = arith.truncate(y, 4)  # standalone truncation
    m = boolean.msb(x - 0.5)
    w = boolean.bit_mul(m, x)
    m_int = boolean.b2a(m)
    z = arith.mul(w, m_int)  # frac 18 x frac 0: multiplication without truncation
    out = io.reveal_to(t + z, 0)
    own = {"x.a": x.a, "x.b": x.b, "y.a": y.a, "y.b": y.b, "t.a": t.a, "w.a": w.a, "w.b": w.b,
           "m_int.a": m_int.a, "z.b": z.b, "m.a": m.a, "m.b": m.b}
    if party.index == 0:
        return {"out": out}
    return {k: v.clone() for k, v in own.items()}


def leaky_open_program(party, secret):
    """'Opens' x + r to party 1 with r drawn from only 8 random bits."""
    x = io.share_from_party(party, 0, secret if party.index == 0 else None, (N,))
    with party.label("leak"):
        if party.index == 0:
            r = party.prg_private.random((N,), torch.uint8).to(torch.int64)
            party.exchange({1: ring.encode(secret) + r}, {})
        elif party.index == 1:
            party.exchange({}, {0: ((N,), torch.int64)})
        else:
            party.exchange({}, {})
    return {"x.a": x.a.clone(), "x.b": x.b.clone()}


def leaky_share_program(party, secret):
    """Input sharing that forgets the K(2, 0) mask (component 0 = 0 at parties 0 and 2).

    Still a valid replicated sharing of x, and the one message (component 2 = x - c1)
    is uniform on its own; but party 1 holds c1 and c2 = x - c1."""
    with party.label("input"):
        zero = torch.zeros(N, dtype=torch.int64)
        if party.index == 0:
            c1 = party.prg_next.random((N,))
            c2 = ring.encode(secret) - c1  # bug: should also subtract c0 = PRG(K(2, 0))
            party.exchange({1: c2, 2: c2}, {})
            a, b = zero, c1
        elif party.index == 1:
            a = party.prg_prev.random((N,))
            b = party.exchange({}, {0: ((N,), torch.int64)})[0]
        else:
            a, b = party.exchange({}, {0: ((N,), torch.int64)})[0], zero
    return {"a": a.clone(), "b": b.clone()}


def leaky_bit_program(party, secret):
    """After a correct MSB, party 2 'helps' party 1 with comp2 ^ comp0 of the bit share."""
    x = io.share_from_party(party, 0, secret if party.index == 0 else None, (N,))
    m = boolean.msb(x)
    nbytes = (N + 7) // 8
    with party.label("leak"):
        if party.index == 2:
            party.exchange({1: boolean.bits_to_plane(m.a ^ m.b)}, {})
        elif party.index == 1:
            party.exchange({}, {2: ((nbytes,), torch.uint8)})
        else:
            party.exchange({}, {})
    return {"m.a": m.a.clone(), "m.b": m.b.clone()}


# -- tests --------------------------------------------------------------------------------
@pytest.mark.parametrize("observer", [1, 2])
def test_view_of_one_party_is_independent_of_the_secret(observer):
    v1, v2 = views_for(secure_program, observer)
    n_msgs = len(v1[0]) + len(v1[1])
    assert n_msgs > 100  # the view really covers mul, truncation, MSB planes, bit injection
    p, m, worst = compare_views(v1, v2)
    assert p > FAMILY_ALPHA / m, f"party {observer}'s view distinguishes the secrets: p={p:.3g} at {worst} ({m} tests)"


def test_secure_program_is_correct():
    # the privacy check is only meaningful on a program that computes the right thing
    for secret in (S1, S2):
        _, results = record(secure_program, secret)
        got = ring.decode(results[0]["out"]).numpy()
        bit = 1.0 if secret - 0.5 < 0 else 0.0
        ref = secret * secret + bit * secret * bit  # truncate(y, 4) keeps the value, drops 4 bits
        assert np.abs(got - ref).max() < 1e-3


@pytest.mark.parametrize("program,observer", [(leaky_open_program, 1), (leaky_share_program, 1),
                                              (leaky_bit_program, 1)])
def test_distinguisher_catches_leaky_variants(program, observer):
    v1, v2 = views_for(program, observer)
    p, m, worst = compare_views(v1, v2)
    assert p < LEAK_P, f"leak not detected: min p={p:.3g} over {m} tests"
    assert p < FAMILY_ALPHA / m


def test_leaky_share_program_still_reconstructs():
    # the leaky sharing is a valid sharing (so only the privacy check can tell it apart)
    _, results = record(leaky_share_program, S1)
    parts = [(r["a"], r["b"]) for r in results]
    assert torch.equal(open_arith(parts), ring.encode(torch.full((N,), S1)))


def test_leaky_share_program_passes_marginal_tests_only():
    # each message alone looks uniform; it is the pairwise comparison that finds it
    v1, v2 = views_for(leaky_share_program, 1)
    marginal = [_ks(v1[0][k], v2[0][k]) for k in v1[0]]
    assert min(marginal) > FAMILY_ALPHA / len(marginal)
