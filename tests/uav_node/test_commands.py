"""The command language: canonical text round-trips, and anything else is refused."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_node.language import commands as c


def _num(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.integers(int(round(lo * 10)), int(round(hi * 10))).map(lambda n: n / 10)


coord = _num(-c.COORD_LIMIT_M, c.COORD_LIMIT_M)
down = _num(-c.MAX_ALTITUDE_M, 0)
alt = _num(0.1, c.MAX_ALTITUDE_M)
speed = _num(0.1, c.MAX_SPEED_MS)

COMMANDS = st.one_of(
    st.builds(c.TakeOff, altitude_m=alt),
    st.builds(c.MoveTo, x=coord, y=coord, z=down, speed_ms=speed, keep_formation=st.booleans()),
    st.builds(c.SetFormation, shape=st.sampled_from(list(c.Formation)), spacing_m=_num(*c.SPACING_RANGE_M),
              heading_deg=_num(0, 359.9)),
    st.builds(c.Hold, duration_s=_num(0.1, c.MAX_HOLD_S)),
    st.builds(c.Orbit, x=coord, y=coord, radius_m=_num(*c.RADIUS_RANGE_M), altitude_m=alt),
    st.builds(c.Inspect, x=coord, y=coord, altitude_m=alt),
    st.builds(c.Climb, altitude_m=alt),
    st.builds(c.Detour, side=st.sampled_from(list(c.Side)), clearance_m=_num(*c.CLEARANCE_RANGE_M)),
    st.builds(c.Reroute, zone=st.integers(1, 99).map(lambda k: f"NFZ-{k}"), x=coord, y=coord, z=down),
    st.builds(c.ReduceSpeed, speed_ms=speed),
    st.just(c.ReturnToHome()),
    st.just(c.Land()),
)


@settings(max_examples=600, deadline=None)
@given(COMMANDS)
def test_render_parse_round_trip(cmd):
    text = c.render(cmd)
    assert c.parse(text) == cmd
    assert c.render(c.parse(text)) == text
    assert c.from_json(c.to_json(cmd)) == cmd
    assert len(text) <= c.MAX_COMMAND_CHARS


def test_every_command_type_is_covered_by_the_grammar():
    kinds = {t.model_fields["kind"].default for t in c.COMMAND_TYPES}
    assert len(kinds) == len(c.COMMAND_TYPES) == 12


def test_the_seed_example_is_canonical():
    text = "Move to position (10, 10, -25) at 5 m/s, maintain formation spacing"
    assert c.parse(text) == c.MoveTo(x=10, y=10, z=-25, speed_ms=5, keep_formation=True)


@pytest.mark.parametrize("text", [
    "", "land", "Land.", " Land", "Land ", "Return home",
    "Move to position (10, 10, -25) at 5 m/s,",
    "Move to position (10.0, 10, -25) at 5 m/s",  # non-canonical number
    "Move to position (010, 10, -25) at 5 m/s",
    "Move to position (10, 10, -0) at 5 m/s",
    "Move to position (10, 10, 25) at 5 m/s",  # below ground in NED
    "Move to position (10, 10, -25) at 0 m/s",
    "Move to position (10, 10, -25) at 25 m/s",  # faster than MAX_SPEED_MS
    "Move to position (10, 10, -250) at 5 m/s",  # above the ceiling
    "Move to position (10, 10) at 5 m/s",
    "Move to position (1e1, 10, -25) at 5 m/s",
    "Take off to 0 m altitude",
    "Take off to 20.25 m altitude",
    "Form a hexagon formation with 5 m spacing, heading 90 degrees",
    "Form a V formation with 5 m spacing, heading 360 degrees",
    "Reroute around no-fly zone NFZ-0 to (1, 2, -3)",
    "Detour up around obstacle with 5 m clearance",
    "Hold position for 10 s Land",
    "Land\nLand",
    "x" * 500,
])
def test_malformed_texts_are_refused(text):
    with pytest.raises(c.CommandParseError):
        c.parse(text)


@pytest.mark.parametrize("value, text", [(10.0, "10"), (-0.04, "0"), (2.25, "2.2"), (2.35, "2.4"), (-7.5, "-7.5")])
def test_number_format(value, text):
    assert c.fmt(value) == text


def test_non_text_is_refused():
    with pytest.raises(c.CommandParseError):
        c.parse(None)  # type: ignore[arg-type]
