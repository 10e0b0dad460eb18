"""Differential privacy at inference: the UAV privatises its caption before a server sees it.

Words: a CusText-style exponential mechanism (Chen et al., "A Customized Text Sanitization Mechanism with
Differential Privacy", Findings of ACL 2023; SanText, Yue et al. 2021, is the same mechanism over the whole
vocabulary). The caption vocabulary is split into disjoint groups of `GROUP_SIZE` words that are close in a public
embedding (all-MiniLM-L6-v2, the metrics' model); a word is replaced by a word y of its own group with probability
proportional to exp(eps * u(x, y) / 2), u(x, y) = -|e_x - e_y| / D_g, D_g the group's largest pairwise distance.
Since |u(x, y) - u(x', y)| <= |e_x - e_x'| / D_g <= 1 for x, x' of one group (triangle inequality), the
exponential mechanism (McSherry and Talwar 2007) gives, for every output y:

    P(y | x) <= exp(eps) * P(y | x')     for any two words x, x' of the same group.

What this does not hide: which group a word is in (the groups are public), the caption's layout (spaces and
punctuation are kept), its length in words and numbers.

Numbers: the Laplace mechanism with scale `NUMBER_UNIT / eps` on each number's magnitude, rounded back to the
number's printed decimals and clamped at 0 (post-processing, no privacy cost). Its density ratio is at most
exp(eps * |x - x'| / NUMBER_UNIT): metric DP (geo-indistinguishability, Andres et al., CCS 2013), so two values
within one unit are eps-indistinguishable and values far apart are not.

Per caption, basic sequential composition: a caption with k words and m numbers is released at
eps_caption = k * eps_word + m * eps_number against any caption of the same layout whose words lie in the same
groups and whose numbers differ by at most one unit each (`CaptionAccount`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

GROUP_SIZE = 20
"""Words per output set: CusText's default top-K (K = 20, Chen et al. 2023)."""

NUMBER_UNIT = 1.0
"""The distance (in the number's own unit: metres, percent, m/s, degrees) within which two values are
eps-indistinguishable: one unit, the precision most caption numbers are written to."""

TOKEN_RE = re.compile(r"\d+(?:\.\d+)?|[A-Za-z]+(?:'[A-Za-z]+)?")
"""A caption's private tokens: numbers (unsigned; a minus sign is kept as layout) and words. Everything between
them (spaces, punctuation, symbols) is public layout and kept as written."""


def caption_words(caption: str) -> list[str]:
    """The words of a caption (numbers excluded), in order."""
    return [t for t in TOKEN_RE.findall(caption) if not t[0].isdigit()]


@dataclass
class WordGroups:
    """The public vocabulary split into disjoint output sets (each word's group is the set it is replaced from)."""

    words: list[str]
    vectors: np.ndarray  # (n, dim) float64, one embedding per word
    group_of: np.ndarray  # (n,) int: the group of each word
    members: list[np.ndarray]  # per group, the word indices
    index: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def build(cls, words: Sequence[str], vectors: np.ndarray, size: int = GROUP_SIZE) -> WordGroups:
        """Greedy disjoint clustering (CusText's mapping): the first unassigned word in `words`' order takes its
        `size - 1` nearest unassigned words; a remainder smaller than `size` joins the last group, so no word is
        left alone in a group (a group of one would be released as is)."""
        words = list(words)
        vectors = np.asarray(vectors, dtype=np.float64)
        if len(words) != len(vectors) or len(set(words)) != len(words):
            raise ValueError("words must be distinct and have one vector each")
        if size < 2 or len(words) < size:
            raise ValueError(f"need at least {size} words and a group size of at least 2")
        free = np.ones(len(words), dtype=bool)
        group_of = np.full(len(words), -1)
        members: list[np.ndarray] = []
        for i in range(len(words)):
            if not free[i]:
                continue
            if free.sum() < size:
                break
            cand = np.flatnonzero(free)
            d = np.linalg.norm(vectors[cand] - vectors[i], axis=1)
            chosen = cand[np.argsort(d, kind="stable")[:size]]
            free[chosen] = False
            members.append(np.sort(chosen))
        rest = np.flatnonzero(free)
        if rest.size:
            members[-1] = np.sort(np.concatenate([members[-1], rest]))
        for g, m in enumerate(members):
            group_of[m] = g
        return cls(words, vectors, group_of, members)

    def nearest(self, vector: np.ndarray) -> int:
        """The vocabulary word closest to `vector` (how an out-of-vocabulary word, a typo, enters a group)."""
        return int(np.argmin(np.linalg.norm(self.vectors - np.asarray(vector, dtype=np.float64), axis=1)))


def word_distribution(groups: WordGroups, word: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """The mechanism's output distribution for one vocabulary word: (candidate word indices, probabilities)."""
    if eps <= 0:
        raise ValueError("eps must be positive")
    cand = groups.members[int(groups.group_of[word])]
    vecs = groups.vectors[cand]
    d = np.linalg.norm(vecs - groups.vectors[word], axis=1)
    diameter = float(np.max(np.linalg.norm(vecs[:, None, :] - vecs[None, :, :], axis=2)))
    utility = -d / diameter if diameter > 0 else np.zeros_like(d)
    logits = eps * utility / 2.0
    p = np.exp(logits - logits.max())
    return cand, p / p.sum()


def laplace_number(value: float, decimals: int, eps: float, rng: np.random.Generator,
                   unit: float = NUMBER_UNIT) -> float:
    """value + Laplace(unit / eps), rounded to `decimals` and clamped at 0 (magnitudes are unsigned)."""
    if eps <= 0:
        raise ValueError("eps must be positive")
    noisy = float(value) + float(rng.laplace(0.0, unit / eps))
    return max(0.0, round(noisy, decimals))


def laplace_log_ratio_bound(x: float, x_other: float, eps: float, unit: float = NUMBER_UNIT) -> float:
    """The largest log density ratio of the Laplace mechanism's outputs for inputs x and x_other."""
    return eps * abs(x - x_other) / unit


@dataclass(frozen=True)
class CaptionAccount:
    """The privacy spent on one caption (basic composition over its private tokens)."""

    words: int
    numbers: int
    eps_word: float
    eps_number: float | None  # None: numbers sent in the clear

    @property
    def eps_caption(self) -> float:
        """k * eps_word + m * eps_number; infinite when numbers are sent in the clear (they are not private)."""
        if self.numbers and self.eps_number is None:
            return math.inf
        return self.words * self.eps_word + self.numbers * (self.eps_number or 0.0)


class CaptionPrivatizer:
    """The UAV-side mechanism: a caption in, a privatised caption and its account out."""

    def __init__(self, groups: WordGroups, embed=None) -> None:
        """`embed(list[str]) -> (n, dim) array` embeds out-of-vocabulary words (the same model as the groups')."""
        self.groups = groups
        self.embed = embed
        self._oov: dict[str, int] = {}
        self._dist: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}

    def distribution(self, word: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """`word_distribution`, computed once per (word, eps)."""
        key = (word, eps)
        if key not in self._dist:
            self._dist[key] = word_distribution(self.groups, word, eps)
        return self._dist[key]

    def _word_index(self, word: str) -> int:
        i = self.groups.index.get(word)
        if i is not None:
            return i
        if word not in self._oov:
            if self.embed is None:
                raise KeyError(f"{word!r} is not in the vocabulary and no embedder was given")
            self._oov[word] = self.groups.nearest(np.asarray(self.embed([word]), dtype=np.float64)[0])
        return self._oov[word]

    def privatize(self, caption: str, eps_word: float, eps_number: float | None,
                  rng: np.random.Generator) -> tuple[str, CaptionAccount]:
        """Each word through the group mechanism at eps_word; each number through Laplace at eps_number (None:
        numbers unchanged). Layout between tokens is kept."""
        out: list[str] = []
        pos = words = numbers = 0
        for m in TOKEN_RE.finditer(caption):
            out.append(caption[pos:m.start()])
            tok = m.group()
            if tok[0].isdigit():
                numbers += 1
                if eps_number is None:
                    out.append(tok)
                else:
                    decimals = len(tok.split(".")[1]) if "." in tok else 0
                    v = laplace_number(float(tok), decimals, eps_number, rng)
                    out.append(f"{v:.{decimals}f}")
            else:
                words += 1
                cand, p = self.distribution(self._word_index(tok), eps_word)
                out.append(self.groups.words[int(rng.choice(cand, p=p))])
            pos = m.end()
        out.append(caption[pos:])
        return "".join(out), CaptionAccount(words, numbers, eps_word, eps_number)


def vocabulary(captions: Sequence[str]) -> list[str]:
    """The public word list: every word of the given (training) captions, most frequent first (ties by text),
    so the greedy grouping starts from the words that matter most."""
    from collections import Counter

    counts = Counter(w for c in captions for w in caption_words(c))
    return [w for w, _ in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))]


def build_privatizer(train_captions: Sequence[str], embedder=None, size: int = GROUP_SIZE) -> CaptionPrivatizer:
    """Groups over the training captions' vocabulary, embedded with all-MiniLM-L6-v2 (offline)."""
    from command_model import text_metrics as tm

    embedder = embedder if embedder is not None else tm.default_embedder()

    def embed(texts: list[str]) -> np.ndarray:
        return embedder.embed(texts).double().numpy()

    words = vocabulary(train_captions)
    return CaptionPrivatizer(WordGroups.build(words, embed(words), size), embed)
