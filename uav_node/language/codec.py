"""A short token encoding of the swarm command language, for constant-length secure generation.

Why: under MPC every generated token costs a secure forward pass and a secure argmax over the LM head (hundreds of
communication rounds), and the number of decode steps must be one public constant T for every request, because a
decode that stopped at the end token would tell the parties the command's length, and the length names the command.
In GPT-2 BPE a command is up to 26 tokens plus the end token. In this encoding the longest command is
``MAX_COMMAND_TOKENS`` = 10 tokens, end token included, over a vocabulary of ``VOCAB_SIZE`` = 173 entries. The model
will write these tokens, always T = ``MAX_COMMAND_TOKENS`` of them, and the UAV will render the canonical sentence with
``decode_text``. ``commands.py`` stays the single source of truth: the field bounds are read from its models,
``decode`` builds its typed commands, and ``render(decode(encode(c))) == render(c)`` for every command.

Vocabulary, in id order (``vocabulary()`` gives the names):

- ``<pad>`` (``PAD_ID`` = 0) and ``<end>`` (``END_ID`` = 1);
- one token per command kind, named by its ``kind``: ``takeoff move move_keep formation hold orbit inspect climb
  detour reroute slow rth land``. MoveTo's ``keep_formation`` is part of the kind (``move_keep``) because it is a
  different sentence, and a flag token would make the longest command one token longer;
- the formation shapes ``line V wedge grid circle`` and the sides ``left right``;
- the 100 digit pairs ``00`` .. ``99``;
- the negative high parts ``-00`` .. ``-50``. There are as many as the most negative bound needs, -500.0.

Numbers take exactly two tokens each. A number's canonical value in integer tenths is written as four decimal digits,
``hhll``, and the sign goes on the high pair: 40 -> ``04 00``, 359.9 -> ``35 99``, -25 -> ``-02 50``, -0.5 ->
``-00 05``, 600 -> ``60 00``. Every bound is below 1000, so four digits are always enough. The model copies the digits
of the number it was given in pairs, so it does no arithmetic. Zero is ``00 00``. ``-00 00`` is refused as
non-canonical, so every command has exactly one encoding. A zone ``NFZ-k`` is the single digit pair ``k``
(``01`` .. ``99``).

A command is its kind token, then its fields in the order of its sentence, then ``<end>``. The numbers take two tokens,
and a shape, side or zone takes one. The kinds have fixed lengths (``TOKENS_PER_KIND``). Orbit and MoveTo are the
longest at 10: the kind, four numbers and the end token.

Why not shorter. With one or two tokens per number, Orbit carries four numbers. Each has at least 981 values on the
0.1 grid, and no vocabulary under about 1000 entries fits one of them into one token. So any such scheme needs
1 + 4 * 2 + 1 = 10 tokens. Eight tokens would mean packing all of a command's numbers into one mixed-radix number of
about 225-ary digits, for example Orbit's 10001 * 10001 * 981 * 1200 values in six value tokens. Each token would then
be an arithmetic function of several numbers, not a copy of digits the caption gives.
"""

from __future__ import annotations

import operator
import re
from collections.abc import Iterable
from dataclasses import dataclass
from decimal import Decimal
from enum import Enum
from typing import NoReturn

from uav_node.language import commands as c
from uav_node.language.commands import CommandParseError

__all__ = [
    "END_ID", "MAX_COMMAND_TOKENS", "MAX_COMMAND_TOKENS_REQUIRED", "PAD_ID", "TOKENS_PER_KIND", "VOCAB_SIZE",
    "CommandParseError", "decode", "decode_text", "encode", "number_token_ids", "number_tokens", "vocabulary",
    "zone_token",
]

_SCALE = 10 ** c.DECIMALS  # numbers are integers of this many parts of a unit (tenths)
_PAIR = 100  # one value token holds two decimal digits
_ZONE_PATTERN = r"^NFZ-[1-9][0-9]?$"  # commands.Reroute.zone; checked below
_ZONES = range(1, 100)  # the k of NFZ-k that pattern allows


def _fail(message: str) -> NoReturn:
    raise RuntimeError(f"codec out of step with commands.py: {message}")


def _tenths(bound: float) -> int:
    """A bound of commands.py in integer tenths. It must lie on the grid."""
    d = Decimal(repr(float(bound))).scaleb(c.DECIMALS)
    if d != d.to_integral_value():
        _fail(f"bound {bound} is not on the {c.DECIMALS}-decimal grid")
    return int(d)


# --- the vocabulary ---------------------------------------------------------------------------------------------------

class _Vocab:
    def __init__(self) -> None:
        self.names: list[str] = []

    def add(self, name: str) -> int:
        if name in self.names:
            _fail(f"token name {name!r} twice")
        self.names.append(name)
        return len(self.names) - 1

    def add_range(self, names: Iterable[str]) -> range:
        ids = [self.add(n) for n in names]
        return range(ids[0], ids[-1] + 1)


_V = _Vocab()
PAD_ID = _V.add("<pad>")
END_ID = _V.add("<end>")


@dataclass(frozen=True)
class _Number:
    """A number on the grid within [lo, hi] tenths, as a high and a low digit-pair token."""

    name: str
    lo: int
    hi: int
    width = 2

    def encode(self, value: float, owner: str) -> list[int]:
        t = _grid_tenths(value, f"{owner}.{self.name}")
        if not self.lo <= t <= self.hi:
            raise ValueError(f"{owner}.{self.name} = {c.fmt(value)} is out of {self.bounds()}")
        high, low = divmod(abs(t), _PAIR)
        return [(_NEG_HIGH if t < 0 else _PAIRS)[high], _PAIRS[low]]

    def decode(self, toks: list[int], pos: int, owner: str) -> float:
        high, low = toks
        if high in _PAIRS:
            sign, h = 1, high - _PAIRS.start
        elif high in _NEG_HIGH:
            sign, h = -1, high - _NEG_HIGH.start
        else:
            raise CommandParseError(f"position {pos}: expected the high part of {owner}.{self.name}, got {_show(high)}")
        if low not in _PAIRS:
            raise CommandParseError(f"position {pos + 1}: expected the low part of {owner}.{self.name} (a digit "
                                    f"pair), got {_show(low)}")
        magnitude = h * _PAIR + (low - _PAIRS.start)
        if sign < 0 and magnitude == 0:
            raise CommandParseError(f"position {pos}: {owner}.{self.name} '-00 00' is not canonical, zero is '00 00'")
        t = sign * magnitude
        if not self.lo <= t <= self.hi:
            raise CommandParseError(f"{owner}.{self.name} = {c.fmt(t / _SCALE)} is out of {self.bounds()}")
        return t / _SCALE

    def bounds(self) -> str:
        return f"[{c.fmt(self.lo / _SCALE)}, {c.fmt(self.hi / _SCALE)}]"


@dataclass(frozen=True)
class _Choice:
    """One member of an enumeration (formation shape, side), one token each."""

    name: str
    ids: dict  # member -> token id
    width = 1

    def encode(self, value: Enum, owner: str) -> list[int]:
        return [self.ids[value]]

    def decode(self, toks: list[int], pos: int, owner: str) -> Enum:
        for member, tok in self.ids.items():
            if tok == toks[0]:
                return member
        raise CommandParseError(f"position {pos}: expected {owner}.{self.name} "
                                f"({' | '.join(_NAMES[t] for t in self.ids.values())}), got {_show(toks[0])}")


@dataclass(frozen=True)
class _Zone:
    """A no-fly zone NFZ-k, as the digit pair k."""

    name: str
    width = 1

    def encode(self, value: str, owner: str) -> list[int]:
        m = re.fullmatch(r"NFZ-([1-9][0-9]?)", value)
        if m is None:
            raise ValueError(f"{owner}.{self.name} = {value!r} is not a zone name NFZ-k")
        return [_PAIRS[int(m[1])]]

    def decode(self, toks: list[int], pos: int, owner: str) -> str:
        k = toks[0] - _PAIRS.start
        if toks[0] not in _PAIRS or k not in _ZONES:
            raise CommandParseError(f"position {pos}: expected {owner}.{self.name} (a digit pair "
                                    f"{_ZONES.start:02d}..{_ZONES.stop - 1:02d}), got {_show(toks[0])}")
        return f"NFZ-{k}"


# The token layout of every command kind: (kind token, command type, fields the kind fixes, fields in sentence order).
_KINDS = (
    ("takeoff", c.TakeOff, {}, ("altitude_m",)),
    ("move", c.MoveTo, {"keep_formation": False}, ("x", "y", "z", "speed_ms")),
    ("move_keep", c.MoveTo, {"keep_formation": True}, ("x", "y", "z", "speed_ms")),
    ("formation", c.SetFormation, {}, ("shape", "spacing_m", "heading_deg")),
    ("hold", c.Hold, {}, ("duration_s",)),
    ("orbit", c.Orbit, {}, ("x", "y", "radius_m", "altitude_m")),
    ("inspect", c.Inspect, {}, ("x", "y", "altitude_m")),
    ("climb", c.Climb, {}, ("altitude_m",)),
    ("detour", c.Detour, {}, ("side", "clearance_m")),
    ("reroute", c.Reroute, {}, ("zone", "x", "y", "z")),
    ("slow", c.ReduceSpeed, {}, ("speed_ms",)),
    ("rth", c.ReturnToHome, {}, ()),
    ("land", c.Land, {}, ()),
)


@dataclass(frozen=True)
class _Kind:
    token: int
    name: str
    cls: type
    fixed: dict
    fields: tuple

    @property
    def width(self) -> int:
        return sum(f.width for f in self.fields)

    def layout(self) -> str:
        return " ".join(f"{f.name}:{f.width}" for f in self.fields) or "no fields"


def _number_bounds(cls: type, name: str) -> tuple[int, int]:
    lo = hi = None
    for m in cls.model_fields[name].metadata:
        if getattr(m, "ge", None) is not None:
            lo = _tenths(m.ge)
        if getattr(m, "gt", None) is not None:
            lo = _tenths(m.gt) + 1
        if getattr(m, "le", None) is not None:
            hi = _tenths(m.le)
        if getattr(m, "lt", None) is not None:
            hi = _tenths(m.lt) - 1
    if lo is None or hi is None or lo > hi:
        _fail(f"{cls.__name__}.{name} has no closed bounds")
    return lo, hi


_KIND_IDS = _V.add_range(name for name, *_ in _KINDS)
_ENUMS = {e: {m: _V.add(m.value) for m in e} for e in (c.Formation, c.Side)}
_PAIRS = _V.add_range(f"{k:02d}" for k in range(_PAIR))

_SPECS: list[tuple[str, type, dict, list]] = []
for _name, _cls, _fixed, _layout in _KINDS:
    if _cls not in c.COMMAND_TYPES or _name not in (_cls.model_fields["kind"].default,
                                                    _cls.model_fields["kind"].default + "_keep"):
        _fail(f"kind token {_name!r} for {_cls.__name__}")
    if set(_cls.model_fields) != {"kind", *_fixed, *_layout}:
        _fail(f"{_cls.__name__} has fields {sorted(_cls.model_fields)}, "
              f"the codec lays out {['kind', *_fixed, *_layout]}")
    _fields = []
    for _f in _layout:
        _ann = _cls.model_fields[_f].annotation
        if _ann is float:
            _fields.append(_Number(_f, *_number_bounds(_cls, _f)))
        elif _ann in _ENUMS:
            _fields.append(_Choice(_f, _ENUMS[_ann]))
        elif _f == "zone" and [getattr(m, "pattern", None) for m in _cls.model_fields[_f].metadata] == [_ZONE_PATTERN]:
            _fields.append(_Zone(_f))
        else:
            _fail(f"{_cls.__name__}.{_f}: no token encoding for {_ann}")
    _SPECS.append((_name, _cls, _fixed, _fields))
if {cls for _, cls, _, _ in _SPECS} != set(c.COMMAND_TYPES):
    _fail("not every command type has a kind token")

_NUMBERS = [f for *_, fields in _SPECS for f in fields if isinstance(f, _Number)]
if max(max(-f.lo, f.hi) for f in _NUMBERS) >= _PAIR * _PAIR:
    _fail("a bound needs more than four digits of tenths")
_NEG_HIGH = _V.add_range(f"-{k:02d}" for k in range(max(-f.lo for f in _NUMBERS) // _PAIR + 1))

_KIND_BY_TOKEN = {tok: _Kind(tok, name, cls, fixed, tuple(fields))
                  for tok, (name, cls, fixed, fields) in zip(_KIND_IDS, _SPECS, strict=True)}
_NAMES = tuple(_V.names)
del _V, _name, _cls, _fixed, _layout, _fields, _f, _ann

VOCAB_SIZE = len(_NAMES)
"""173 = 2 specials + 13 kinds + 5 shapes + 2 sides + 100 digit pairs + 51 negative high parts, counted from the
grammar above. It is the width of the LM head and of its secure argmax."""

TOKENS_PER_KIND = {k.name: 1 + k.width + 1 for k in _KIND_BY_TOKEN.values()}
"""The length of each kind's encoding, kind token and end token included."""

MAX_COMMAND_TOKENS = max(TOKENS_PER_KIND.values())
"""10: Orbit and MoveTo (kind, four two-token numbers, end), from TOKENS_PER_KIND. It is the public number T of decode
steps of every secure generation."""

MAX_COMMAND_TOKENS_REQUIRED = 10  # the budget the encoding was designed to (issue: constant-length decoding)
if MAX_COMMAND_TOKENS > MAX_COMMAND_TOKENS_REQUIRED:
    _fail(f"the longest command takes {MAX_COMMAND_TOKENS} tokens, over {MAX_COMMAND_TOKENS_REQUIRED}")


# --- encode and decode ------------------------------------------------------------------------------------------------

def vocabulary() -> list[str]:
    """The human-readable name of every token id, in id order (e.g. for a tokenizer file)."""
    return list(_NAMES)


def _grid_tenths(value: float, what: str) -> int:
    """The exact integer tenths of a number on the grid; the digits are the ones ``fmt`` writes."""
    t = int(Decimal(c.fmt(value)).scaleb(c.DECIMALS))
    if t / _SCALE != float(value):
        raise ValueError(f"{what} = {value!r} is not on the {c.DECIMALS}-decimal grid")
    return t


def number_tokens(tenths: int) -> list[int] | None:
    """The two tokens of a number given in integer tenths, as a command field writes it, or None when the encoding
    has no tokens for it (|tenths| >= 10000, or below -5099). The command model's prompt writes a caption's numbers
    this way too (command_model.prompt_numbers), so copying a number is copying its tokens."""
    high, low = divmod(abs(tenths), _PAIR)
    table = _NEG_HIGH if tenths < 0 else _PAIRS
    if high >= len(table):
        return None
    return [table[high], _PAIRS[low]]


def zone_token(k: int) -> int | None:
    """The token of zone NFZ-k as a Reroute writes it, or None when k names no zone. The command model's prompt
    writes a caption's zone names this way too (command_model.prompt_numbers)."""
    return _PAIRS[k] if k in _ZONES else None


def number_token_ids() -> tuple[range, range]:
    """The digit pairs and the negative high parts, the two ranges of number tokens (a zone is a digit pair)."""
    return _PAIRS, _NEG_HIGH


def _show(tok: int) -> str:
    return f"{_NAMES[tok]!r}" if 0 <= tok < VOCAB_SIZE else f"unknown token id {tok}"


def encode(cmd: c._Command) -> list[int]:
    """The token ids of a command: its kind, its fields, then the end token."""
    if not isinstance(cmd, c.COMMAND_TYPES):
        raise TypeError(f"not a command: {type(cmd).__name__}")
    for kind in _KIND_BY_TOKEN.values():
        if type(cmd) is kind.cls and all(getattr(cmd, k) == v for k, v in kind.fixed.items()):
            ids = [kind.token]
            for f in kind.fields:
                ids += f.encode(getattr(cmd, f.name), kind.name)
            return ids + [END_ID]
    raise TypeError(f"no kind token for {cmd!r}")  # unreachable: every type has one


def _body(ids: Iterable[int]) -> list[int]:
    """The tokens before the first end token. Whatever follows that token is not read."""
    if isinstance(ids, (str, bytes)):
        raise CommandParseError("token ids must be a sequence of integers, not text")
    try:
        seq = iter(ids)
    except TypeError:
        raise CommandParseError(f"token ids must be a sequence of integers, got {type(ids).__name__}") from None
    body: list[int] = []
    for pos, raw in enumerate(seq):
        if pos >= MAX_COMMAND_TOKENS:
            break
        if isinstance(raw, bool):
            raise CommandParseError(f"position {pos}: token ids are integers, got {raw!r}")
        try:
            tok = operator.index(raw)
        except TypeError:
            raise CommandParseError(f"position {pos}: token ids are integers, got {raw!r}") from None
        if not 0 <= tok < VOCAB_SIZE:
            raise CommandParseError(f"position {pos}: unknown token id {tok}")
        if tok == END_ID:
            return body
        if tok == PAD_ID:
            raise CommandParseError(f"position {pos}: pad token before the end token")
        body.append(tok)
    if len(body) < MAX_COMMAND_TOKENS:
        raise CommandParseError(f"no end token in {len(body)} tokens")
    raise CommandParseError(f"no end token in the first {MAX_COMMAND_TOKENS} tokens "
                            f"(the longest command has {MAX_COMMAND_TOKENS}, end token included)")


def decode(ids: Iterable[int]) -> c._Command:
    """The command of a token sequence, read up to its first end token (e.g. all T decode steps of a generation).

    Raises CommandParseError if there is no end token, a token is unknown or out of place, a field is missing or extra
    for the kind, or a value is out of its field's bounds or not canonical. Such a sequence must not be flown.
    """
    body = _body(ids)
    if not body:
        raise CommandParseError("empty command: the end token comes first")
    kind = _KIND_BY_TOKEN.get(body[0])
    if kind is None:
        raise CommandParseError(f"position 0: expected a command kind, got {_show(body[0])}")
    if len(body) - 1 != kind.width:
        raise CommandParseError(f"{kind.name} takes {kind.width} field tokens ({kind.layout()}) before the end "
                                f"token, got {len(body) - 1}")
    values, pos = dict(kind.fixed), 1
    for f in kind.fields:
        values[f.name] = f.decode(body[pos:pos + f.width], pos, kind.name)
        pos += f.width
    try:
        return kind.cls(**values)
    except ValueError as exc:  # pydantic's ValidationError; the checks above should leave nothing for it
        raise CommandParseError(f"{kind.cls.__name__} refused by the command language: {exc}") from None


def decode_text(ids: Iterable[int]) -> str:
    """The canonical sentence of a token sequence: ``render(decode(ids))``."""
    return c.render(decode(ids))
