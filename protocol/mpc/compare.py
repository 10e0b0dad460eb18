"""Comparisons, ReLU, select, max and argmax on arithmetic shares.

All comparisons reduce to the MSB of a difference (`protocol.mpc.boolean.msb`:
8 rounds, ~25 bytes per element per party), valid while the difference of the
two ring values stays below 2^63 in magnitude.  Selects are bit injections
(2 rounds).  max and argmax run a k-ary tournament over the last axis: each
level compares every pair of a group of k in one batched MSB, ANDs each
member's k - 1 outcomes into a one-hot winner and selects the group maximum,
so a level costs 8 + ceil(log2(k - 1)) + 2 rounds instead of 10 per halving;
the fan-ins are chosen per call by a cost model (rounds against comparisons).  argmax ANDs each
entry's winner bits over the levels into a secret one-hot vector.  Ties go to
the lowest index, as torch.argmax.
"""

from __future__ import annotations

import functools

import torch

from protocol.mpc.boolean import and_, b2a, bit_mul, bits_to_plane, msb, plane_to_bits
from protocol.mpc.ring import RING_DTYPE
from protocol.mpc.shares import AShare, BShare, cat, public_share, stack

PAD_RING_VALUE = -(1 << 61)
"""Public filler for a tournament level's last, short group: below every value with
|x| < 2^61 (ring), so it never wins and differences stay below 2^62."""


def ltz(x: AShare) -> BShare:
    """[x < 0] as shared 0/1 bits."""
    return msb(x)


def lt(x: AShare, y: AShare | float) -> BShare:
    return msb(x - y)


def gt(x: AShare, y: AShare | float) -> BShare:
    if isinstance(y, AShare):
        return msb(y - x)
    return msb((-x) + y)


def ge(x: AShare, y: AShare | float) -> BShare:
    return lt(x, y).not_bits()


def relu(x: AShare) -> AShare:
    """max(x, 0): MSB + one bit injection (10 rounds)."""
    with x.party.label("relu"):
        return bit_mul(msb(x).not_bits(), x)


def select(bits: BShare, if_one: AShare, if_zero: AShare) -> AShare:
    """bits ? if_one : if_zero, element-wise (2 rounds)."""
    return if_zero + bit_mul(bits, if_one - if_zero)


COMPARISONS_PER_ROUND = 2000
"""Cost model of the tournament's shape: one more round costs about as much wall time as 2000
more comparisons.  Measured on this 2-core CPU: an MSB costs ~1 us per element (100k elements
take ~0.1 s longer than 100), while a round costs ~0.5 ms of Zenoh latency plus ~1-1.5 ms of
per-op compute at decode sizes."""

MSB_ROUNDS = 8  # protocol.mpc.boolean.msb
SELECT_ROUNDS = 2  # protocol.mpc.boolean.bit_mul


def _ceil_log2(n: int) -> int:
    return max(0, (n - 1).bit_length())


def _plan(n: int, levels: int) -> list[int]:
    """Fan-ins of a tournament of `levels` levels over n entries (smallest uniform fan-in)."""
    k = 2
    while k**levels < n:
        k += 1
    plan, m = [], n
    while m > 1:
        fan = min(k, m)
        plan.append(fan)
        m = -(-m // fan)
    return plan


def tournament_cost(plan: list[int], n: int, rows: int, argmax: bool) -> tuple[int, int]:
    """(rounds, comparisons) of a tournament with these fan-ins over n entries in `rows` rows."""
    rounds, pairs, m = 0, 0, n
    for depth, k in enumerate(plan):
        last = depth == len(plan) - 1
        groups = -(-m // k)
        pairs += rows * groups * k * (k - 1) // 2
        rounds += MSB_ROUNDS + _ceil_log2(k - 1) + (0 if argmax and last else SELECT_ROUNDS)
        m = groups
    if argmax:
        rounds += _ceil_log2(len(plan)) + SELECT_ROUNDS  # AND over the levels, then B2A
    return rounds, pairs


def fan_ins(n: int, rows: int = 1, argmax: bool = False) -> list[int]:
    """Fan-in of each tournament level over n entries: the number of levels that minimises
    rounds + comparisons / COMPARISONS_PER_ROUND."""
    if n <= 1:
        return []
    best: tuple[float, list[int]] | None = None
    for levels in range(1, _ceil_log2(n) + 1):
        plan = _plan(n, levels)
        rounds, pairs = tournament_cost(plan, n, rows, argmax)
        cost = rounds + pairs / COMPARISONS_PER_ROUND
        if best is None or cost < best[0]:
            best = (cost, plan)
    assert best is not None
    return best[1]


def _pad_to(x: AShare, width: int) -> AShare:
    missing = width - x.shape[-1]
    if missing == 0:
        return x
    zeros = torch.zeros((*x.shape[:-1], missing), dtype=RING_DTYPE)
    pad = AShare(x.party, zeros, zeros.clone(), x.frac).add_public_ring(PAD_RING_VALUE)
    return cat([x, pad], dim=-1)


def _and_reduce(bits: BShare) -> BShare:
    """AND over the first axis of 0/1 bits (t, *shape): ceil(log2 t) rounds on packed planes."""
    t, shape = bits.shape[0], tuple(bits.shape[1:])
    n = int(torch.Size(shape).numel())
    party = bits.party
    acc = BShare(party, bits_to_plane(bits.a.reshape(t, n)), bits_to_plane(bits.b.reshape(t, n)))
    while acc.shape[0] > 1:
        half = acc.shape[0] // 2
        prod = and_(acc[:half], acc[half : 2 * half])
        acc = _cat_rows([prod, acc[2 * half :]]) if acc.shape[0] % 2 else prod
    return BShare(party, plane_to_bits(acc.a[0], n).reshape(shape), plane_to_bits(acc.b[0], n).reshape(shape))


def _cat_rows(parts: list[BShare]) -> BShare:
    return BShare(parts[0].party, torch.cat([q.a for q in parts]), torch.cat([q.b for q in parts]))


@functools.lru_cache(maxsize=256)
def _winner_terms(k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs (i < j) of a group of k, and for each member i the pair index and negation of each of
    its k - 1 conditions: [x_j < x_i] for j < i (strictly: a tie goes to the lower index), and
    not [x_i < x_j] for j > i."""
    first, second = torch.triu_indices(k, k, 1)
    index = torch.full((k, k), -1, dtype=torch.long)
    index[first, second] = torch.arange(first.numel())
    pair = torch.empty((k, k - 1), dtype=torch.long)
    negate = torch.empty((k, k - 1), dtype=torch.uint8)
    for i in range(k):
        others = [j for j in range(k) if j != i]
        pair[i] = torch.tensor([index[min(i, j), max(i, j)] for j in others])
        negate[i] = torch.tensor([1 if j > i else 0 for j in others], dtype=torch.uint8)
    return first, second, pair, negate


def _level(x: AShare, k: int, need_max: bool) -> tuple[AShare | None, BShare]:
    """One tournament level over the last axis: groups of k (the last one padded with a public
    filler that never wins); returns the group maxima (..., g) and one-hot winner bits (..., g, k).

    All k(k-1)/2 comparisons of every group go into one MSB (8 rounds), each member's k - 1
    conditions are ANDed (ceil(log2(k - 1)) rounds) and the maxima are selected with one bit
    injection (2 rounds)."""
    groups = -(-x.shape[-1] // k)
    xg = _pad_to(x, groups * k).reshape(*x.shape[:-1], groups, k)
    first, second, pair, negate = _winner_terms(k)
    lt = msb(xg[..., first] - xg[..., second])  # [x_i < x_j] per pair, (..., g, P)
    terms = lt[..., pair.reshape(-1)].reshape(*lt.shape[:-1], k, k - 1).xor_public(negate)
    wins = _and_reduce(terms.permute(-1, *range(terms.dim() - 1)))  # (..., g, k)
    if not need_max:
        return None, wins
    return bit_mul(wins, xg).sum(-1), wins


def _tournament(x: AShare, need_max: bool) -> tuple[AShare | None, list[BShare]]:
    """Max over the last axis (keepdim; None unless need_max) and each level's winner bits."""
    rows = int(torch.Size(x.shape[:-1]).numel())
    plan = fan_ins(x.shape[-1], rows, argmax=not need_max)
    levels: list[BShare] = []
    for depth, k in enumerate(plan):
        last = depth == len(plan) - 1
        m, wins = _level(x, k, need_max or not last)
        levels.append(wins)
        if m is not None:
            x = m
    return (x if need_max else None), levels


def _to_last(x: AShare, dim: int) -> AShare:
    return x if dim in (-1, x.dim() - 1) else x.transpose(dim, -1)


def maximum(x: AShare, dim: int = -1, keepdim: bool = False) -> AShare:
    """Max along `dim`: per level of fan-in k (fan_ins) 8 + ceil(log2(k - 1)) + 2 rounds
    (tournament_cost)."""
    with x.party.label("max"):
        xl = _to_last(x, dim)
        if xl.shape[-1] == 1:
            m = xl
        else:
            m, _ = _tournament(xl, need_max=True)
        m = _to_last(m, dim)
        return m if keepdim else m.squeeze(dim)


def argmax(x: AShare, dim: int = -1) -> AShare:
    """Secret one-hot (frac 0) of the first maximum along `dim` (ties go to the lowest index).

    The tournament's levels (fan_ins) keep their winner bits; entry l is the argmax iff it won
    its group at every level, an AND over the L levels (ceil(log2 L) rounds), then one B2A
    (2 rounds).  The last level needs no maximum, so it skips its selection."""
    party = x.party
    with party.label("argmax"):
        xl = _to_last(x, dim)
        n = xl.shape[-1]
        if n == 1:
            return _to_last(public_share(party, torch.ones(xl.shape, dtype=RING_DTYPE), frac=0), dim)
        _, levels = _tournament(xl, need_max=False)
        lead = tuple(xl.shape[:-1])
        conditions, span = [], 1
        for wins in levels:
            flat = wins.reshape(*lead, -1)
            conditions.append(flat[..., torch.arange(n) // span])
            span *= wins.shape[-1]
        return _to_last(b2a(_and_reduce(stack(conditions))), dim)
