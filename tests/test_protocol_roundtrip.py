"""Round trip of every message type with random in-range values, host codec and pure frames codec."""

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from assistloc_host.link import codec
from assistloc_host.link.random_messages import WireMessage, int_range, load_encoder, random_message, si_fields
from assistloc_protocol import schema
from assistloc_protocol.frames import FrameDecoder, FrameEncoder

TYPE_IDS = [m[0] for m in schema.MESSAGES]
NAMES = {m[0]: m[1] for m in schema.MESSAGES}


def _wire(fields: tuple, decoded: dict) -> list:
    """Decoded SI fields back to wire integers (bytes for text)."""
    out = []
    for f in fields:
        v = decoded[f[0]]
        out.append(v.encode("ascii") if f[2] is None else (v if f[2] == 1 else round(v / f[2])))
    return out


def _host_wire(msg: codec.Message) -> WireMessage:
    entry = schema.BY_ID[msg.type_id]
    items = [_wire(entry[5][2], it) for it in msg.fields[entry[5][0]]] if entry[5] else []
    tail = msg.fields[entry[6][0]].encode("ascii") if entry[6] else b""
    return WireMessage(msg.type_id, msg.seq, _wire(entry[4], msg.fields), items, tail)


@pytest.mark.parametrize("type_id", TYPE_IDS, ids=NAMES.get)
@settings(max_examples=120, deadline=None)
@given(rng=st.randoms(use_true_random=False))
def test_host_codec_round_trip(type_id, rng):
    msg = random_message(rng, type_id)
    frame = codec.encode(type_id, msg.seq, **si_fields(msg))
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    assert len(frame) <= schema.MAX_FRAME
    dec = codec.StreamDecoder()
    out = dec.feed(frame, t_host=1.5)
    assert len(out) == 1 and dec.rejected == 0
    assert out[0].name == NAMES[type_id] and out[0].t_host == 1.5
    assert _host_wire(out[0]) == msg


@pytest.mark.parametrize("type_id", TYPE_IDS, ids=NAMES.get)
@settings(max_examples=120, deadline=None)
@given(rng=st.randoms(use_true_random=False))
def test_pure_codec_round_trip_and_byte_identical_to_host(type_id, rng):
    msg = random_message(rng, type_id)
    enc = FrameEncoder()
    count, tail_len = load_encoder(enc, msg)
    frame = bytes(enc.encode(type_id, msg.seq, count, tail_len))
    assert frame == codec.encode(type_id, msg.seq, **si_fields(msg))
    got = []
    dec = FrameDecoder(lambda t, s, vals: got.append(
        WireMessage(t, s, [v.rstrip(b"\0") if isinstance(v, bytes) else v for v in vals],
                    [list(i) for i in dec.items(t)[:dec.count]] if dec.items(t) else [],
                    bytes(dec.tail(t)[:dec.tail_len]))))
    dec.feed(b"\x17\x00garbage" + frame)  # resynchronises on the frame's own delimiter
    assert got == [msg]
    assert dec.ok == 1 and dec.rejected() == 2  # "\x17" and "garbage"


@pytest.mark.parametrize("entry", [e for e in schema.MESSAGES if e[4]], ids=lambda e: e[1])
def test_out_of_range_field_is_refused_by_name(entry):
    name, code, scale = entry[4][0][:3]
    msg = random_message(random.Random(0), entry[0])
    kwargs = si_fields(msg)
    kwargs[name] = (int_range(code)[1] + 1) * scale
    with pytest.raises(codec.ProtocolError, match=name):
        codec.encode(entry[0], 0, **kwargs)
