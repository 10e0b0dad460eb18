"""The short command encoding: every command round-trips through its tokens, a T-token decode reads up to the first
end token, and any malformed sequence is refused with CommandParseError."""

from __future__ import annotations

import ast
import itertools
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_node.language import codec as k
from uav_node.language import commands as c

T = k.MAX_COMMAND_TOKENS
NAMES = k.vocabulary()


def tok(name: str) -> int:
    return NAMES.index(name)


def toks(text: str) -> list[int]:
    return [tok(n) for n in text.split()]


# Every field's range, stated from commands.py's constants, independently of how the codec reads the bounds.
COORD = (-c.COORD_LIMIT_M, c.COORD_LIMIT_M)
DOWN = (-c.MAX_ALTITUDE_M, 0.0)
ALT = (0.1, c.MAX_ALTITUDE_M)
SPEED = (0.1, c.MAX_SPEED_MS)
ZONES = [f"NFZ-{n}" for n in range(1, 100)]
FIELDS: dict[type, dict[str, object]] = {
    c.TakeOff: {"altitude_m": ALT},
    c.MoveTo: {"x": COORD, "y": COORD, "z": DOWN, "speed_ms": SPEED, "keep_formation": [False, True]},
    c.SetFormation: {"shape": list(c.Formation), "spacing_m": c.SPACING_RANGE_M, "heading_deg": (0.0, 359.9)},
    c.Hold: {"duration_s": (0.1, c.MAX_HOLD_S)},
    c.Orbit: {"x": COORD, "y": COORD, "radius_m": c.RADIUS_RANGE_M, "altitude_m": ALT},
    c.Inspect: {"x": COORD, "y": COORD, "altitude_m": ALT},
    c.Climb: {"altitude_m": ALT},
    c.Detour: {"side": list(c.Side), "clearance_m": c.CLEARANCE_RANGE_M},
    c.Reroute: {"zone": ZONES, "x": COORD, "y": COORD, "z": DOWN},
    c.ReduceSpeed: {"speed_ms": SPEED},
    c.ReturnToHome: {},
    c.Land: {},
}


def _grid(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Values on the one-decimal grid, drawn as integer tenths so that the extremes are exactly reachable."""
    return st.integers(round(lo * 10), round(hi * 10)).map(lambda n: n / 10)


def _strategy(cls: type, fields: dict) -> st.SearchStrategy:
    return st.builds(cls, **{name: _grid(*r) if isinstance(r, tuple) else st.sampled_from(r)
                             for name, r in fields.items()})


COMMANDS = st.one_of(*(_strategy(cls, fields) for cls, fields in FIELDS.items()))


def _extremes(cls: type) -> list:
    """Every combination of each field's ends (and of every shape and side; the first and last zone)."""
    options = {name: list(r) if isinstance(r, tuple) else (r if len(r) <= 5 else [r[0], r[-1]])
               for name, r in FIELDS[cls].items()}
    return [cls(**dict(zip(options, combo, strict=True))) for combo in itertools.product(*options.values())]


EXTREMES = [cmd for cls in FIELDS for cmd in _extremes(cls)]


def _kind(cmd) -> str:
    return cmd.kind + ("_keep" if isinstance(cmd, c.MoveTo) and cmd.keep_formation else "")


def test_the_test_tables_cover_every_command_type_and_field():
    assert set(FIELDS) == set(c.COMMAND_TYPES)
    for cls, fields in FIELDS.items():
        assert set(fields) | {"kind"} == set(cls.model_fields), cls.__name__


# --- round trips ------------------------------------------------------------------------------------------------------

def _check_round_trip(cmd) -> None:
    ids = k.encode(cmd)
    assert ids[-1] == k.END_ID and k.END_ID not in ids[:-1] and k.PAD_ID not in ids
    assert all(0 <= i < k.VOCAB_SIZE for i in ids)
    assert len(ids) == k.TOKENS_PER_KIND[_kind(cmd)] <= T
    assert k.decode(ids) == cmd
    assert k.decode_text(ids) == c.render(cmd)


@settings(max_examples=600, deadline=None)
@given(COMMANDS)
def test_random_commands_round_trip(cmd):
    _check_round_trip(cmd)


def test_the_extremes_of_every_field_round_trip():
    assert len(EXTREMES) > 100
    for cmd in EXTREMES:
        _check_round_trip(cmd)


@settings(max_examples=300, deadline=None)
@given(COMMANDS)
def test_canonical_texts_round_trip(cmd):
    text = c.render(cmd)
    assert c.render(k.decode(k.encode(c.parse(text)))) == text


@pytest.mark.parametrize("text, names", [
    ("Move to position (10, 10, -25) at 5 m/s, maintain formation spacing", "move_keep 01 00 01 00 -02 50 00 50"),
    ("Move to position (-0.5, 500, 0) at 0.1 m/s", "move -00 05 50 00 00 00 00 01"),
    ("Orbit point (40, 62) at radius 15 m, altitude 25 m", "orbit 04 00 06 20 01 50 02 50"),
    ("Form a V formation with 5 m spacing, heading 359.9 degrees", "formation V 00 50 35 99"),
    ("Reroute around no-fly zone NFZ-99 to (-500, -0.1, -120)", "reroute 99 -50 00 -00 01 -12 00"),
    ("Hold position for 600 s", "hold 60 00"),
    ("Detour right around obstacle with 1 m clearance", "detour right 00 10"),
    ("Land", "land"),
])
def test_documented_encodings(text, names):
    """The number scheme of docs/commands.md: the value in tenths as four digits, the sign on the high pair."""
    ids = k.encode(c.parse(text))
    assert [NAMES[i] for i in ids] == names.split() + ["<end>"]
    assert k.decode_text(ids) == text


NUMBER_FIELDS = [(cls, name) for cls, fields in FIELDS.items() for name, r in fields.items() if isinstance(r, tuple)]


def _with_number(cls: type, name: str, tenths: int) -> list[int]:
    """The encoding of a command of type cls whose field name is set to the given tenths by hand-written tokens."""
    ids = k.encode(cls(**{f: r[0] for f, r in FIELDS[cls].items()}))
    at = 1 + sum(2 if isinstance(FIELDS[cls][f], tuple) else (0 if f == "keep_formation" else 1)
                 for f in list(FIELDS[cls])[:list(FIELDS[cls]).index(name)])
    sign = "-" if tenths < 0 else ""
    ids[at:at + 2] = [tok(f"{sign}{abs(tenths) // 100:02d}"), tok(f"{abs(tenths) % 100:02d}")]
    return ids


@pytest.mark.parametrize("cls, name", list({FIELDS[cls][name]: (cls, name) for cls, name in NUMBER_FIELDS}.values()))
def test_every_grid_value_of_every_number_range_round_trips_exactly(cls, name):
    """Exhaustive over each distinct range: the text fmt writes comes back digit for digit, from the two tokens that
    spell the value in tenths."""
    lo, hi = (round(b * 10) for b in FIELDS[cls][name])
    for t in range(lo, hi + 1):
        ids = _with_number(cls, name, t)
        cmd = k.decode(ids)
        assert c.fmt(getattr(cmd, name)) == c.fmt(t / 10) and round(getattr(cmd, name) * 10) == t
        assert k.encode(cmd) == ids


@pytest.mark.parametrize("cls, name", NUMBER_FIELDS)
def test_every_number_field_has_exactly_the_bounds_of_the_language(cls, name):
    lo, hi = (round(b * 10) for b in FIELDS[cls][name])
    for t in (lo, hi):
        assert round(getattr(k.decode(_with_number(cls, name, t)), name) * 10) == t
    for t in (lo - 1, hi + 1):
        with pytest.raises(c.CommandParseError, match=f"{name} = .* is out of"):
            k.decode(_with_number(cls, name, t))


# --- constant-length decoding -----------------------------------------------------------------------------------------

@settings(max_examples=400, deadline=None)
@given(COMMANDS, st.data())
def test_a_t_token_decode_reads_up_to_the_first_end_token(cmd, data):
    ids = k.encode(cmd)
    tail = data.draw(st.lists(st.integers(0, k.VOCAB_SIZE - 1), min_size=T - len(ids), max_size=T - len(ids)))
    assert k.decode_text(ids + tail) == c.render(cmd)


def test_the_end_token_at_every_position_of_a_t_token_decode():
    by_end = {p: [cmd for cmd in EXTREMES if len(k.encode(cmd)) == p + 1] for p in range(T)}
    assert {p for p, cmds in by_end.items() if cmds} == {1, 3, 4, 6, 7, 8, 9}
    tails = [lambda n: [k.PAD_ID] * n, lambda n: [k.END_ID] * n,
             lambda n: [(7 * i + 3) % k.VOCAB_SIZE for i in range(n)],
             lambda n: [[-1, 10 ** 9, "x", None][i % 4] for i in range(n)]]  # after the end token nothing is read
    for p in range(T):
        for cmd in by_end[p]:
            for tail in tails:
                ids = k.encode(cmd) + tail(T - p - 1)
                assert len(ids) == T and ids.index(k.END_ID) == p
                assert k.decode_text(ids) == c.render(cmd)
        if not by_end[p]:  # no kind ends here: a longer command cut at p is refused
            longer = k.encode(c.Orbit(x=1, y=2, radius_m=3, altitude_m=4))
            with pytest.raises(c.CommandParseError):
                k.decode(longer[:p] + [k.END_ID] + [k.PAD_ID] * (T - p - 1))


# --- malformed sequences ----------------------------------------------------------------------------------------------

ORBIT = "orbit 04 00 06 20 01 50 02 50"


@pytest.mark.parametrize("names, message", [
    # no end token
    ("", "no end token"),
    ("land", "no end token"),
    (ORBIT, "no end token"),
    ("land " * T, "no end token"),
    (ORBIT + " 00 <end>", "no end token in the first 10"),
    # pad before the end
    ("land <pad> <end>", "pad token before the end token"),
    ("<pad> <end>", "pad token"),
    # empty, or a wrong number of field tokens
    ("<end>", "empty command"),
    ("takeoff 02 50 00 <end>", "takeoff takes 2 field tokens"),
    ("takeoff 02 <end>", "takeoff takes 2 field tokens"),
    ("land 00 <end>", "land takes 0 field tokens"),
    ("orbit 04 00 06 20 01 50 02 <end>", "orbit takes 8 field tokens"),
    ("reroute 02 08 00 02 00 -02 50 00 <end>", "reroute takes 7 field tokens"),
    # something other than a kind first
    ("02 50 <end>", "expected a command kind"),
    ("-02 50 <end>", "expected a command kind"),
    ("V <end>", "expected a command kind"),
    ("left 00 10 <end>", "expected a command kind"),
    # a kind or enumeration token where a value is expected, a value where an enumeration is
    ("takeoff land 50 <end>", "high part of takeoff.altitude_m"),
    ("takeoff 02 land <end>", "low part of takeoff.altitude_m"),
    ("takeoff 02 -50 <end>", "low part of takeoff.altitude_m"),
    ("formation left 00 50 09 00 <end>", "formation.shape"),
    ("formation 03 00 50 09 00 <end>", "formation.shape"),
    ("detour V 00 10 <end>", "detour.side"),
    ("reroute V 08 00 02 00 -02 50 <end>", "reroute.zone"),
    ("reroute 00 08 00 02 00 -02 50 <end>", "reroute.zone"),
    ("reroute -02 08 00 02 00 -02 50 <end>", "reroute.zone"),
    # values out of their field's bounds, or not canonical
    ("takeoff 00 00 <end>", r"takeoff.altitude_m = 0 is out of \[0.1, 120\]"),
    ("takeoff 12 01 <end>", "out of"),
    ("takeoff -01 00 <end>", "out of"),
    ("climb 99 99 <end>", "out of"),
    ("orbit 04 00 06 20 00 19 02 50 <end>", "orbit.radius_m = 1.9 is out of"),
    ("orbit 04 00 06 20 10 01 02 50 <end>", "orbit.radius_m = 100.1"),
    ("orbit 50 01 06 20 01 50 02 50 <end>", "orbit.x = 500.1"),
    ("inspect 04 00 -50 01 02 50 <end>", "inspect.y = -500.1"),
    ("move 01 00 01 00 00 01 00 50 <end>", "move.z = 0.1"),
    ("move 01 00 01 00 -12 01 00 50 <end>", "move.z = -120.1"),
    ("move 01 00 01 00 -02 50 20 01 <end>", "move.speed_ms = 200.1"),
    ("move 01 00 01 00 -02 50 02 01 <end>", "move.speed_ms = 20.1"),
    ("slow 00 00 <end>", "slow.speed_ms = 0 is out of"),
    ("formation V 00 09 09 00 <end>", "spacing_m = 0.9"),
    ("formation V 00 50 36 00 <end>", "heading_deg = 360"),
    ("hold 60 01 <end>", "hold.duration_s = 600.1"),
    ("detour left 05 01 <end>", "clearance_m = 50.1"),
    ("move -00 00 01 00 -02 50 00 50 <end>", "not canonical"),
])
def test_malformed_sequences_are_refused(names, message):
    ids = toks(names)
    if k.END_ID in ids:
        ids += [k.PAD_ID] * 3
    with pytest.raises(c.CommandParseError, match=message):
        k.decode(ids)


@pytest.mark.parametrize("ids, message", [
    ([-1, k.END_ID], "unknown token id -1"),
    ([k.VOCAB_SIZE, k.END_ID], f"unknown token id {k.VOCAB_SIZE}"),
    ([tok("takeoff"), tok("02"), 10 ** 9, k.END_ID], "unknown token id"),
    ([tok("land"), 1.0], "token ids are integers"),
    ([tok("land"), True], "token ids are integers"),
    ([tok("land"), None], "token ids are integers"),
    ("land", "not text"),
    (None, "sequence of integers"),
    (5, "sequence of integers"),
])
def test_non_token_input_is_refused(ids, message):
    with pytest.raises(c.CommandParseError, match=message):
        k.decode(ids)
    with pytest.raises(c.CommandParseError):
        k.decode_text(ids)


@settings(max_examples=500, deadline=None)
@given(COMMANDS, st.data())
def test_a_corrupted_sequence_is_refused_or_is_exactly_another_command(cmd, data):
    """No crash on any token sequence: one wrong token either makes it refused or makes it the canonical encoding of
    some (other) command; a decoded sequence is always that command's one encoding."""
    ids = k.encode(cmd) + [k.PAD_ID] * (T - len(k.encode(cmd)))
    at = data.draw(st.integers(0, T - 1))
    ids[at] = data.draw(st.integers(-2, k.VOCAB_SIZE + 1))
    try:
        got = k.decode(ids)
    except c.CommandParseError:
        return
    assert ids[:len(k.encode(got))] == k.encode(got)


@settings(max_examples=500, deadline=None)
@given(st.lists(st.integers(-1, k.VOCAB_SIZE), max_size=T + 2))
def test_random_sequences_never_crash(ids):
    try:
        got = k.decode(ids)
    except c.CommandParseError:
        return
    assert ids[:ids.index(k.END_ID) + 1] == k.encode(got)


def test_encode_refuses_what_is_not_a_command_on_the_grid():
    with pytest.raises(TypeError):
        k.encode("Land")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="grid"):
        k.encode(c.TakeOff.model_construct(altitude_m=10.05))
    with pytest.raises(ValueError, match="out of"):
        k.encode(c.TakeOff.model_construct(altitude_m=130.0))
    with pytest.raises(ValueError, match="zone"):
        k.encode(c.Reroute.model_construct(zone="NFZ-0", x=0.0, y=0.0, z=0.0))


# --- the constants and the vocabulary -------------------------------------------------------------------------------

def test_the_longest_command_and_the_vocabulary_size_are_what_the_grammar_gives():
    lengths = {}
    for cmd in EXTREMES:
        lengths.setdefault(_kind(cmd), set()).add(len(k.encode(cmd)))
    assert all(len(v) == 1 for v in lengths.values())  # a kind's length does not depend on its values
    assert {kind: v.pop() for kind, v in lengths.items()} == k.TOKENS_PER_KIND
    assert k.MAX_COMMAND_TOKENS == max(k.TOKENS_PER_KIND.values()) == 10 <= k.MAX_COMMAND_TOKENS_REQUIRED
    assert {kind for kind, n in k.TOKENS_PER_KIND.items() if n == T} == {"move", "move_keep", "orbit"}
    # 2 specials, a kind per command type plus move_keep, the shapes and sides, the digit pairs 00..99 and the
    # negative high parts -00 .. -50 of the most negative bound (-500.0 = "-50 00").
    expected = (2 + len(c.COMMAND_TYPES) + 1 + len(c.Formation) + len(c.Side) + 100
                + int(c.COORD_LIMIT_M * 10) // 100 + 1)
    assert k.VOCAB_SIZE == len(NAMES) == len(set(NAMES)) == expected == 173


def test_the_vocabulary_layout():
    assert NAMES[k.PAD_ID] == "<pad>" and NAMES[k.END_ID] == "<end>"
    assert (k.PAD_ID, k.END_ID) == (0, 1)
    assert NAMES[2:15] == list(k.TOKENS_PER_KIND)
    assert NAMES[15:22] == [f.value for f in c.Formation] + [s.value for s in c.Side]
    assert NAMES[22:122] == [f"{n:02d}" for n in range(100)]
    assert NAMES[122:] == [f"-{n:02d}" for n in range(51)]
    assert k.vocabulary() is not k.vocabulary()  # a copy: the caller cannot change the codec


def test_the_zone_range_is_the_one_the_language_allows():
    for n in (1, 99):
        c.Reroute(zone=f"NFZ-{n}", x=0, y=0, z=0)
    for bad in ("NFZ-0", "NFZ-100", "NFZ-07"):
        with pytest.raises(ValueError):
            c.Reroute(zone=bad, x=0, y=0, z=0)


def test_the_codec_imports_only_the_standard_library_and_the_command_language():
    tree = ast.parse(Path(k.__file__).read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    outside = {m for m in imported if m.split(".")[0] not in sys.stdlib_module_names and m != "__future__"}
    assert outside <= {"uav_node.language", "uav_node.language.commands"}, outside


def test_number_tokens_are_the_fields_tokens_and_none_outside_the_table():
    """command_model.prompt_numbers writes a caption's numbers with these, so they must be a field's own tokens."""
    cmd = c.Orbit(x=-25.0, y=359.9, radius_m=20.0, altitude_m=40.0)
    fields = k.encode(cmd)[1:-1]
    assert [t for v in (-250, 3599, 200, 400) for t in k.number_tokens(v)] == fields
    assert k.number_tokens(9999) is not None and k.number_tokens(10000) is None
    assert k.number_tokens(-5099) is not None and k.number_tokens(-5100) is None
