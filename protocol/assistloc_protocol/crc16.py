"""CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection), table-driven, allocation-free."""

from array import array

INIT = 0xFFFF


def _make_table():
    t = array("H", [0] * 256)
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        t[i] = c & 0xFFFF
    return t


_TABLE = _make_table()


def crc16(buf, start=0, end=-1, crc=INIT):
    """CRC of buf[start:end] (end=-1: to the end) without slicing."""
    if end < 0:
        end = len(buf)
    t = _TABLE
    for i in range(start, end):
        crc = ((crc << 8) & 0xFF00) ^ t[((crc >> 8) ^ buf[i]) & 0xFF]
    return crc
