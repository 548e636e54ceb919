"""The pure-Python COBS of the protocol package against the C `cobs` package, byte for byte."""

from cobs import cobs as c_cobs
from hypothesis import example, given, settings
from hypothesis import strategies as st

from assistloc_protocol import cobs as pure_cobs

# Runs of non-zero bytes around the 254-byte block boundary are where COBS implementations differ.
blocks = st.lists(st.one_of(st.binary(max_size=8), st.builds(lambda n, b: bytes([b]) * n,
                                                              st.integers(250, 260), st.integers(1, 255))),
                  max_size=6).map(b"".join)
payloads = st.one_of(st.binary(max_size=600), blocks)


@settings(max_examples=600, deadline=None)
@given(payloads)
@example(b"")
@example(b"\x00")
@example(b"\x01" * 254)
@example(b"\x01" * 254 + b"\x00")
@example(b"\x01" * 255)
def test_pure_encode_is_byte_identical_to_c(data):
    encoded = pure_cobs.encode(data)
    assert encoded == c_cobs.encode(data)
    assert pure_cobs.decode(encoded) == data


@settings(max_examples=600, deadline=None)
@given(payloads)
def test_encode_into_writes_only_its_frame(data):
    dst = bytearray(b"\xaa" * (len(data) + len(data) // 254 + 10))
    end = pure_cobs.encode_into(data, len(data), dst, 3)
    assert bytes(dst[3:end]) == c_cobs.encode(data)
    assert dst[:3] == b"\xaa" * 3 and set(dst[end:]) <= {0xAA}


def _no_zero(b: bytes) -> bytes:
    return b.replace(b"\x00", b"\x01")


@settings(max_examples=1000, deadline=None)
@given(st.binary(min_size=1, max_size=300).map(_no_zero) | st.binary(max_size=40).map(_no_zero)
       | st.lists(st.integers(1, 12), max_size=12).map(bytes))  # short codes: many malformed chunks
def test_pure_decode_accepts_and_rejects_what_c_does(chunk):
    """On what the framer hands it: the bytes between two delimiters, so never a 0x00."""
    try:
        expected = c_cobs.decode(chunk)
    except c_cobs.DecodeError:
        expected = None
    dst = bytearray(len(chunk))
    n = pure_cobs.decode_into(chunk, 0, len(chunk), dst)
    assert (None if n < 0 else bytes(dst[:n])) == expected
