"""Streaming, allocation-free parser of GamesOnTrack receiver frames.

Frame: STX(0x02) LEN <layer-3 packet> CKS_LO CKS_HI ETX(0x03); inside, 0x02/0x03/0x10 travel as
0x10, byte+0x20. LEN counts the unescaped packet bytes; Fletcher-16 (mod 255) covers the packet.
Message type 1: type, receiver id (3), level, [quiet time], n masters, then per master rssi, tx id (3),
time us (2). The 18-byte frame (one master) has quiet time, the 17-byte older variant not: LEN decides.
"""

from micropython import const

STX = const(0x02)
ETX = const(0x03)
ESC = const(0x10)
MAX_PACKET = const(7 + 6 * 8)
MAX_BEACONS = const(8)
NO_QUIET_TIME = const(255)

_IDLE = const(0)  # between frames: bytes are line noise
_IN = const(1)
_ESCAPED = const(2)


class GotParser:
    """``feed(buf, n)``; each good type-1 frame fills the fields below and calls ``handler()``."""

    def __init__(self, handler):
        self.handler = handler
        self._buf = bytearray(MAX_PACKET + 3)  # LEN, packet, checksum (unescaped)
        self._n = 0
        self._state = _IDLE
        self.receiver_id = 0
        self.level = 0
        self.quiet_time = NO_QUIET_TIME
        self.count = 0
        self.tx_id = [0] * MAX_BEACONS
        self.rssi = [0] * MAX_BEACONS
        self.time_us = [0] * MAX_BEACONS
        self.ok = 0
        self.bad_checksum = 0
        self.bad_length = 0
        self.bad_type = 0
        self.truncated = 0  # a new STX, a stray escape or an overlong frame cut a frame short

    def bad(self):
        return self.bad_checksum + self.bad_length + self.bad_type + self.truncated

    def feed(self, data, n=-1):
        if n < 0:
            n = len(data)
        buf = self._buf
        cap = len(buf)
        for i in range(n):
            b = data[i]
            st = self._state
            if b == STX:
                if st != _IDLE:
                    self.truncated += 1
                self._state = _IN
                self._n = 0
            elif st == _IDLE:
                pass
            elif b == ETX:
                self._state = _IDLE
                if st == _ESCAPED:
                    self.truncated += 1
                else:
                    self._frame()
            elif st == _ESCAPED:
                if self._n < cap:
                    buf[self._n] = (b - 0x20) & 0xFF
                    self._n += 1
                    self._state = _IN
                else:
                    self.truncated += 1
                    self._state = _IDLE
            elif b == ESC:
                self._state = _ESCAPED
            elif self._n < cap:
                buf[self._n] = b
                self._n += 1
            else:
                self.truncated += 1
                self._state = _IDLE

    def _frame(self):
        buf = self._buf
        n = self._n
        if n < 3 or buf[0] != n - 3:
            self.bad_length += 1
            return
        plen = buf[0]
        s1 = 0
        s2 = 0
        for i in range(1, plen + 1):
            s1 = (s1 + buf[i]) % 255
            s2 = (s2 + s1) % 255
        if s1 != buf[plen + 1] or s2 != buf[plen + 2]:
            self.bad_checksum += 1
            return
        if buf[1] != 1:
            self.bad_type += 1
            return
        # Header is 7 bytes with quiet time, 6 without; each master adds 6 (lengths differ mod 6).
        if plen >= 7 and (plen - 7) % 6 == 0 and buf[7] == (plen - 7) // 6:
            quiet = buf[6]
            first = 8
        elif plen >= 6 and (plen - 6) % 6 == 0 and buf[6] == (plen - 6) // 6:
            quiet = NO_QUIET_TIME
            first = 7
        else:
            self.bad_length += 1
            return
        count = buf[first - 1]
        if count > MAX_BEACONS:
            self.bad_length += 1
            return
        self.receiver_id = buf[2] | (buf[3] << 8) | (buf[4] << 16)
        self.level = buf[5]
        self.quiet_time = quiet
        self.count = count
        p = first
        for k in range(count):
            self.rssi[k] = buf[p]
            self.tx_id[k] = buf[p + 1] | (buf[p + 2] << 8) | (buf[p + 3] << 16)
            self.time_us[k] = buf[p + 4] | (buf[p + 5] << 8)
            p += 6
        self.ok += 1
        self.handler()

