"""A noisy line: corrupted frames mixed into a stream never cost an intact frame and are almost never accepted."""

import binascii
import random

import pytest
from cobs import cobs as c_cobs

from assistloc_host.link import codec
from assistloc_host.link.random_messages import random_message, si_fields
from assistloc_protocol import schema
from assistloc_protocol.frames import FrameDecoder

CORRUPTED = 100_000


def corrupt(rng: random.Random, frame: bytes) -> bytes:
    """One to three random edits of the wire bytes (delimiters included): flip, drop, insert, duplicate."""
    b = bytearray(frame)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        i = rng.randrange(len(b))
        kind = rng.randrange(4)
        if kind == 0:
            b[i] ^= 1 << rng.randrange(8)
        elif kind == 1 and len(b) > 1:
            del b[i]
        elif kind == 2:
            b.insert(i, rng.randrange(256))
        else:
            b.insert(i, b[i])
    return bytes(b)


def key(m: codec.Message) -> tuple:
    return m.type_id, m.seq, repr(m.fields)


def noisy_stream(seed: int, n_corrupted: int):
    """Random messages, each sent intact (3 in 10) or corrupted, until n_corrupted were corrupted.

    Returns the frames as sent, whether each is intact, and each one's original decoded key; keys are
    unique (a repeat is drawn again), so every decoded message names the frame it came from.
    """
    rng = random.Random(seed)
    frames, intact, originals = [], [], []
    seen = set()
    n_bad = 0
    while n_bad < n_corrupted:
        msg = random_message(rng)
        payload = codec.encode_payload(msg.type_id, msg.seq, si_fields(msg))
        k = key(codec.decode_payload(payload))
        if k in seen:
            continue
        seen.add(k)
        ok = rng.random() < 0.3
        n_bad += not ok
        frame = b"\x00" + c_cobs.encode(payload) + b"\x00"
        frames.append(frame if ok else corrupt(rng, frame))
        intact.append(ok)
        originals.append(k)
    return frames, intact, originals


def test_host_decoder_recovers_every_intact_frame_and_rejects_corruption():
    frames, intact, originals = noisy_stream(2024, CORRUPTED)
    assert len(frames) - sum(intact) == CORRUPTED >= 100_000
    dec = codec.StreamDecoder()
    rng = random.Random(5)
    out = []
    stream = b"".join(frames)
    pos = 0
    while pos < len(stream):  # arbitrary read sizes, as from a serial port
        step = rng.randint(1, 512)
        out += dec.feed(stream[pos:pos + step])
        pos += step
    got = [key(m) for m in out]
    good = {k for k, ok in zip(originals, intact) if ok}
    bad_originals = {k for k, ok in zip(originals, intact) if not ok}
    assert [k for k in got if k in good] == [k for k, ok in zip(originals, intact) if ok]
    # A corrupted frame may decode to its own original (e.g. a duplicated delimiter): that is not a false accept.
    false_accepts = [k for k in got if k not in good and k not in bad_originals]
    assert len(false_accepts) / CORRUPTED <= 1e-4
    assert dec.rejected > 0.9 * CORRUPTED
    assert set(dec.counts) == set(codec.StreamDecoder.COUNTERS) and all(dec.counts[c] > 0 for c in
                                                                        ("cobs_errors", "crc_errors", "bad_length"))


def test_pure_decoder_survives_the_same_noise():
    frames, intact, originals = noisy_stream(77, 10_000)
    got = []
    dec = FrameDecoder(lambda t, s, vals: got.append((t, s)))
    for f in frames:
        dec.feed(f)
    intact_ids = [(k[0], k[1]) for k, ok in zip(originals, intact) if ok]
    it = iter(got)
    assert all(any(g == want for g in it) for want in intact_ids)  # an ordered subsequence
    # It accepts and rejects exactly what the host codec does, kind for kind.
    host = codec.StreamDecoder()
    assert got == [(m.type_id, m.seq) for m in host.feed(b"".join(frames))]
    assert dec.ok == len(got) and dec.rejected() == host.rejected
    assert (dec.cobs_errors, dec.crc_errors, dec.bad_length) == tuple(
        host.counts[c] for c in ("cobs_errors", "crc_errors", "bad_length"))


def burst(rng: random.Random, data: bytes, lo: int = 0) -> bytes:
    """XOR a burst of 1..16 bits (first and last bit of the span set) at a random bit offset >= lo*8."""
    length = rng.randint(1, 16)
    pattern = 1 if length == 1 else (1 << (length - 1)) | rng.getrandbits(length - 1) | 1
    start = rng.randrange(lo * 8, len(data) * 8 - length + 1)
    as_int = int.from_bytes(data, "big") ^ (pattern << (len(data) * 8 - start - length))
    return as_int.to_bytes(len(data), "big")


def test_every_payload_burst_up_to_16_bits_is_detected():
    """CRC-16/CCITT: any burst of <= 16 bits in type|seq|body|CRC fails the check (x^0 and x^16 in g(x))."""
    rng = random.Random(16)
    for _ in range(100_000):
        msg = random_message(rng)
        payload = codec.encode_payload(msg.type_id, msg.seq, si_fields(msg))
        bad = burst(rng, payload)
        assert binascii.crc_hqx(bad[:-2], 0xFFFF) != int.from_bytes(bad[-2:], "big")
        assert not isinstance(codec.decode_payload(bad), codec.Message)


@pytest.mark.parametrize("seed", [1, 2])
def test_every_wire_burst_up_to_16_bits_is_rejected(seed):
    """Bursts in the COBS bytes between the delimiters: framing or CRC catches each one."""
    rng = random.Random(seed)
    for _ in range(20_000):
        msg = random_message(rng)
        frame = codec.encode(msg.type_id, msg.seq, **si_fields(msg))
        bad = b"\x00" + burst(rng, frame[1:-1]) + b"\x00"
        assert codec.StreamDecoder().feed(bad) == [], bad.hex()


@pytest.mark.parametrize("type_id", [m[0] for m in schema.MESSAGES], ids=[m[1] for m in schema.MESSAGES])
def test_every_single_bit_flip_including_delimiters_is_rejected(type_id):
    """Exhaustive over the bits of a few frames per type. A 0x00 -> 0x01 flip of the trailing delimiter
    appends 0x00 to the payload, which CRC-16/CCITT-FALSE alone does not catch: the length rules must."""
    rng = random.Random(type_id)
    for _ in range(4):
        msg = random_message(rng, type_id)
        frame = codec.encode(type_id, msg.seq, **si_fields(msg))
        for bit in range(8 * len(frame)):
            bad = bytearray(frame)
            bad[bit // 8] ^= 1 << (bit % 8)
            # Bytes before and after stand for the neighbouring frames' delimiters.
            assert codec.StreamDecoder().feed(b"\x00" + bytes(bad) + b"\x00") == [], (bit, bad.hex())
