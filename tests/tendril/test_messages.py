"""Property tests of the codec: every valid message round-trips, nothing else gets in."""

import contextlib
import math
import types
import typing
from typing import Annotated, Literal, get_args, get_origin

import msgpack
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tendril import keys
from tendril import messages as m

MESSAGES = sorted({k.message for k in keys.ALL} | {m.Target}, key=lambda c: c.__name__)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(-(2**63), 2**63 - 1)


def is_message(hint) -> bool:
    return isinstance(hint, type) and issubclass(hint, msgspec.Struct)


def vector(hint) -> tuple[object, int] | None:
    """(item type, length) of a fixed-length vector (messages.vector), else None."""
    if get_origin(hint) is not Annotated:
        return None
    inner, meta = get_args(hint)
    if meta.min_length is None:
        return None
    assert meta.min_length == meta.max_length
    return get_args(inner)[0], meta.min_length


def valid(hint) -> st.SearchStrategy:
    """Values that the schema `hint` accepts."""
    origin = get_origin(hint)
    if (vec := vector(hint)) is not None:
        item, length = vec
        return st.lists(valid(item), min_size=length, max_size=length).map(tuple)
    if origin is Annotated:  # messages.Finite
        return finite
    if origin is tuple:
        return st.lists(valid(get_args(hint)[0]), max_size=5).map(tuple)
    if origin in (types.UnionType, typing.Union):
        return st.one_of(*(st.none() if a is type(None) else valid(a) for a in get_args(hint)))
    if origin is Literal:
        return st.sampled_from(get_args(hint))
    if is_message(hint):
        fields = typing.get_type_hints(hint, include_extras=True)
        return st.fixed_dictionaries({n: valid(h) for n, h in fields.items()}).map(
            lambda kw: hint(**kw))
    return {float: finite, int: ints, bool: st.booleans(),
            str: st.text(max_size=20)}[hint]


@pytest.mark.parametrize("cls", [c for c in MESSAGES if issubclass(c, m.Message)],
                         ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_every_valid_message_round_trips(cls, data):
    msg = data.draw(valid(cls))
    assert m.decode(cls, m.encode(msg)) == msg


@pytest.mark.parametrize("cls", [c for c in MESSAGES if issubclass(c, m.Message)],
                         ids=lambda c: c.__name__)
@settings(max_examples=80, deadline=None)
@given(payload=st.binary(max_size=200))
def test_random_bytes_are_rejected_with_the_error_type(cls, payload):
    with contextlib.suppress(m.BadPayload):
        m.decode(cls, payload)


def corrupt_value(hint) -> st.SearchStrategy:
    """A value of the wrong type, length or finiteness for `hint`."""
    origin = get_origin(hint)
    if (vec := vector(hint)) is not None:
        item, length = vec
        wrong_length = st.integers(0, length + 3).filter(lambda n: n != length).flatmap(
            lambda n: st.lists(valid(item), min_size=n, max_size=n))
        one_bad_item = st.tuples(st.lists(valid(item), min_size=length, max_size=length),
                                 st.integers(0, length - 1), corrupt_value(item)).map(
            lambda t: [*t[0][:t[1]], t[2], *t[0][t[1] + 1:]])
        return st.one_of(wrong_length, one_bad_item, st.text(max_size=3))
    if origin is tuple:
        return st.one_of(ints, st.lists(corrupt_value(get_args(hint)[0]), min_size=1,
                                                  max_size=2))
    if origin is Annotated:  # messages.Finite
        return corrupt_value(float)
    if origin in (types.UnionType, typing.Union):
        (inner,) = (a for a in get_args(hint) if a is not type(None))
        return corrupt_value(inner).filter(lambda v: v is not None)
    if origin is Literal:
        return st.one_of(st.text(max_size=8).filter(lambda s: s not in get_args(hint)),
                         ints)
    if is_message(hint):
        return st.one_of(ints, st.lists(ints, max_size=2), st.just({}))
    return {
        float: st.one_of(st.sampled_from([math.nan, math.inf, -math.inf]), st.text(max_size=3),
                         st.booleans(), st.none()),
        int: st.one_of(finite, st.text(max_size=3), st.booleans(), st.none()),
        bool: st.one_of(ints, st.text(max_size=3), st.none()),
        str: st.one_of(ints, finite, st.none(), st.binary(max_size=3)),
    }[hint]


@pytest.mark.parametrize("cls", [c for c in MESSAGES if issubclass(c, m.Message)],
                         ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_wrong_types_lengths_and_non_finite_numbers_are_rejected(cls, data):
    wire = m.as_dict(data.draw(valid(cls)))
    schema = typing.get_type_hints(cls, include_extras=True)
    name = data.draw(st.sampled_from(sorted(schema)))
    wire[name] = data.draw(corrupt_value(schema[name]))
    with pytest.raises(m.BadPayload):
        m.decode(cls, msgpack.packb(wire))


@pytest.mark.parametrize("cls", [c for c in MESSAGES if issubclass(c, m.Message)],
                         ids=lambda c: c.__name__)
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_missing_and_unknown_fields_are_rejected(cls, data):
    wire = m.as_dict(data.draw(valid(cls)))
    name = data.draw(st.sampled_from(sorted(wire)))
    missing = {k: v for k, v in wire.items() if k != name}
    with pytest.raises(m.BadPayload, match="missing"):
        m.decode(cls, msgpack.packb(missing))
    with pytest.raises(m.BadPayload, match="unknown"):
        m.decode(cls, msgpack.packb({**wire, "extra_field": 1}))


def test_a_payload_that_is_not_a_map_is_rejected():
    for payload in (msgpack.packb([1, 2]), msgpack.packb(3), b"", b"\xc1"):
        with pytest.raises(m.BadPayload):
            m.decode(m.MotorGoal, payload)


def test_numpy_values_encode_as_plain_numbers():
    np = pytest.importorskip("numpy")
    goal = m.MotorGoal(t=np.float64(1.5), tick=np.int64(3), pull_mm=np.arange(9.0))
    back = m.decode(m.MotorGoal, m.encode(goal))
    assert back.pull_mm == tuple(float(x) for x in range(9)) and back.tick == 3


def test_encode_refuses_what_decode_would_refuse():
    with pytest.raises(m.BadPayload, match="finite"):
        m.encode(m.MotorGoal(pull_mm=(math.nan,) * 9))
    with pytest.raises(m.BadPayload, match="9 values"):
        m.encode(m.Pull(pull_mm=(0.0,) * 8))
