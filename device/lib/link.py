"""The host link: frames over the USB serial (binary stdin/stdout), decoded and encoded without allocation."""

from assistloc_protocol.frames import FrameDecoder, FrameEncoder

READ_CHUNK = 64  # bytes taken per loop iteration: bounds the time spent on input


class UsbSerial:
    """sys.stdin.buffer / sys.stdout.buffer, polled with select; Ctrl-C is data, not KeyboardInterrupt."""

    def __init__(self):
        import micropython
        import select
        import sys
        micropython.kbd_intr(-1)
        self._in = sys.stdin.buffer
        self._write = sys.stdout.buffer.write
        self._readinto = self._in.readinto
        p = select.poll()
        p.register(self._in, select.POLLIN)
        self._ipoll = p.ipoll
        self._one = bytearray(1)

    def _readable(self):
        for _ in self._ipoll(0):
            return True
        return False

    def readinto(self, buf):
        """Bytes already waiting, up to len(buf); never blocks (stdin reads block until the count is met)."""
        n = 0
        one = self._one
        while n < len(buf) and self._readable():
            if not self._readinto(one):
                break  # end of input (a host-side stdin), nothing to wait for
            buf[n] = one[0]
            n += 1
        return n

    def write(self, data):
        self._write(data)


class Link:
    """``poll()`` feeds received bytes to the decoder (commands reach ``handler``); ``send`` frames one message."""

    def __init__(self, serial, handler):
        self._serial = serial
        self._readinto = serial.readinto
        self._write = serial.write
        self.decoder = FrameDecoder(handler)
        self._feed = self.decoder.feed
        self.enc = FrameEncoder()
        self._encode = self.enc.encode
        self._buf = bytearray(READ_CHUNK)
        self._seq = 0
        self.tx_frames = 0

    def poll(self):
        n = self._readinto(self._buf)
        if n:
            self._feed(self._buf, n)

    def send(self, type_id, count, tail_len):
        self._write(self._encode(type_id, self._seq, count, tail_len))
        self._seq = (self._seq + 1) & 0xFF
        self.tx_frames += 1

    def log(self, level, text):
        """A LOG line (allocates: for rare events only)."""
        from assistloc_protocol.schema import T_LOG
        self.enc.values(T_LOG)[0] = level
        data = text.encode()
        n = self.enc.set_tail(T_LOG, data)
        self.send(T_LOG, 0, n)
