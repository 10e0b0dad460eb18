"""The caption mechanisms' epsilon accounting, checked on small vocabularies against their bounds.

Exact distributions are checked against the exponential mechanism's bound, and sampled outputs against both the
exact distributions and the bound, so a sampler that does not follow its distribution fails too.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from command_model.baselines import dp_text as dp

EPSILONS = (0.5, 1.0, 2.0, 4.0, 8.0)


def _groups(n: int = 24, size: int = 6, seed: int = 0) -> dp.WordGroups:
    rng = np.random.default_rng(seed)
    vectors = rng.normal(size=(n, 8))
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return dp.WordGroups.build([f"w{chr(97 + i // 26)}{chr(97 + i % 26)}" for i in range(n)], vectors, size)


def test_groups_are_a_partition_with_no_small_group():
    g = _groups(n=27, size=6)
    flat = np.concatenate(g.members)
    assert sorted(flat.tolist()) == list(range(27))
    assert all(len(m) >= 6 for m in g.members)
    for k, m in enumerate(g.members):
        assert (g.group_of[m] == k).all()


def test_a_group_holds_its_seed_word_nearest_neighbours():
    g = _groups(n=24, size=6)
    first = g.members[int(g.group_of[0])]
    d = np.linalg.norm(g.vectors - g.vectors[0], axis=1)
    assert set(first.tolist()) == set(np.argsort(d)[:6].tolist())


@pytest.mark.parametrize("eps", EPSILONS)
def test_word_mechanism_log_ratio_is_within_eps(eps):
    g = _groups()
    worst = 0.0
    for m in g.members:
        dists = {int(x): dict(zip(*dp.word_distribution(g, int(x), eps), strict=True)) for x in m}
        for x in m:
            for x2 in m:
                for y in m:
                    worst = max(worst, abs(math.log(dists[int(x)][int(y)] / dists[int(x2)][int(y)])))
    assert worst <= eps + 1e-9
    assert worst >= eps / 4  # the mechanism uses its budget: a uniform (useless) one would give 0


def test_word_mechanism_prefers_the_word_itself_more_as_eps_grows():
    g = _groups()
    keep = []
    for eps in EPSILONS:
        cand, p = dp.word_distribution(g, 0, eps)
        keep.append(float(p[list(cand).index(0)]))
    assert keep == sorted(keep) and keep[-1] > keep[0]
    assert keep[0] < 0.5 and all(k > 1 / len(g.members[int(g.group_of[0])]) for k in keep)


def test_sampled_words_follow_the_distribution_and_the_bound():
    g = _groups()
    priv = dp.CaptionPrivatizer(g)
    eps, n = 2.0, 20000
    rng = np.random.default_rng(1)
    group = g.members[int(g.group_of[0])]
    x, x2 = int(group[0]), int(group[1])
    freq = {}
    for word in (x, x2):
        counts = {}
        for _ in range(n):
            out, _ = priv.privatize(g.words[word], eps, None, rng)
            counts[out] = counts.get(out, 0) + 1
        freq[word] = counts
        cand, p = dp.word_distribution(g, word, eps)
        for c, pc in zip(cand, p, strict=True):
            got = counts.get(g.words[int(c)], 0) / n
            assert abs(got - pc) <= 5 * math.sqrt(pc * (1 - pc) / n) + 1e-4
        assert set(counts) <= {g.words[int(c)] for c in cand}
    for y, c in freq[x].items():
        c2 = freq[x2].get(y, 0)
        if c > 500 and c2 > 500:
            assert abs(math.log(c / c2)) <= eps + 4 * math.sqrt(1 / c + 1 / c2)


@pytest.mark.parametrize("eps", (0.5, 1.0, 4.0))
def test_laplace_numbers_within_their_metric_bound(eps):
    rng = np.random.default_rng(2)
    n = 100000
    a = np.array([dp.laplace_number(10.0, 0, eps, rng) for _ in range(n)])
    b = np.array([dp.laplace_number(11.0, 0, eps, rng) for _ in range(n)])
    bound = dp.laplace_log_ratio_bound(10.0, 11.0, eps)
    assert bound == pytest.approx(eps)
    worst = 0.0
    for v in np.unique(np.concatenate([a, b])):
        ca, cb = int((a == v).sum()), int((b == v).sum())
        if ca > 2000 and cb > 2000:
            assert abs(math.log(ca / cb)) <= bound + 4 * math.sqrt(1 / ca + 1 / cb)
            worst = max(worst, abs(math.log(ca / cb)))
    assert worst >= bound / 2  # tight: one unit apart really costs about eps
    assert np.all(a >= 0) and np.all(a == np.round(a))


def test_caption_account_composes_over_words_and_numbers():
    g = dp.WordGroups.build(["Battery", "is", "at", "Climb", "to", "m"],
                            np.eye(6), size=3)
    priv = dp.CaptionPrivatizer(g)
    caption = "Battery is at 54%. Climb to 20.5 m"
    rng = np.random.default_rng(3)
    out, acc = priv.privatize(caption, 2.0, 0.5, rng)
    assert (acc.words, acc.numbers) == (6, 2)
    assert acc.eps_caption == pytest.approx(6 * 2.0 + 2 * 0.5)
    assert [t for t in dp.TOKEN_RE.split(out)] == [t for t in dp.TOKEN_RE.split(caption)]  # layout kept
    assert len(out.split()) == len(caption.split())
    clear, acc2 = priv.privatize(caption, 2.0, None, rng)
    assert "54%" in clear and "20.5" in clear and math.isinf(acc2.eps_caption)


def test_unknown_words_need_an_embedder_and_join_the_nearest_group():
    g = dp.WordGroups.build(["a", "b", "c", "d"], np.eye(4), size=2)
    with pytest.raises(KeyError):
        dp.CaptionPrivatizer(g).privatize("zz", 1.0, None, np.random.default_rng(0))
    priv = dp.CaptionPrivatizer(g, embed=lambda words: np.array([[0.0, 0.0, 0.9, 0.1]]))
    outs = {priv.privatize("zz", 1.0, None, np.random.default_rng(s))[0] for s in range(50)}
    assert outs <= {g.words[int(i)] for i in g.members[int(g.group_of[2])]}
