"""Consistent Overhead Byte Stuffing in pure Python, for MicroPython and as the reference codec.

``encode_into``/``decode_into`` work between caller-owned buffers and allocate nothing.
"""


def encode_into(src, n, dst, pos):
    """COBS-encode src[:n] into dst starting at pos; return the index after the last byte written."""
    code_pos = pos
    out = pos + 1
    code = 1
    full = False  # the last block was closed for length, not by a zero
    for i in range(n):
        b = src[i]
        if b == 0:
            dst[code_pos] = code
            code_pos = out
            out += 1
            code = 1
            full = False
        else:
            dst[out] = b
            out += 1
            code += 1
            full = False
            if code == 0xFF:
                dst[code_pos] = code
                code_pos = out
                out += 1
                code = 1
                full = True
    if full:
        # Data ending on a full 254-byte block needs no closing code byte.
        return code_pos
    dst[code_pos] = code
    return out


def decode_into(src, start, end, dst):
    """Decode COBS bytes src[start:end] (no 0x00 inside) into dst; return length or -1 if malformed."""
    out = 0
    i = start
    while i < end:
        code = src[i]
        if code == 0 or i + code > end:
            return -1
        i += 1
        stop = i + code - 1
        while i < stop:
            dst[out] = src[i]
            out += 1
            i += 1
        if code != 0xFF and i < end:
            dst[out] = 0
            out += 1
    return out


def encode(data):
    """COBS-encode bytes, returning new bytes (no delimiters)."""
    n = len(data)
    dst = bytearray(n + n // 254 + 1)
    return bytes(dst[:encode_into(data, n, dst, 0)])


def decode(data):
    """Decode COBS bytes (no delimiters); raises ValueError when malformed."""
    dst = bytearray(len(data))
    n = decode_into(data, 0, len(data), dst)
    if n < 0:
        raise ValueError("malformed COBS data")
    return bytes(dst[:n])
