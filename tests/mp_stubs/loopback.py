"""A stand-in USB serial for the firmware's Link: injected input, output counted into a fixed buffer."""


class LoopbackSerial:
    def __init__(self, size=256, record=False):
        self.record = bytearray() if record else None  # every byte written (allocates: not for alloc tests)
        self.rx = bytearray(size)
        self.rx_n = 0
        self.rx_pos = 0
        self.tx_bytes = 0
        self.tx_frames = 0
        self.last = bytearray(128)  # first bytes of the newest frame written
        self.last_n = 0

    def inject(self, data):
        n = len(data)
        for i in range(n):
            self.rx[i] = data[i]
        self.rx_n = n
        self.rx_pos = 0

    def readinto(self, buf):
        n = 0
        while n < len(buf) and self.rx_pos < self.rx_n:
            buf[n] = self.rx[self.rx_pos]
            self.rx_pos += 1
            n += 1
        return n

    def write(self, data):
        n = len(data)
        m = n if n < len(self.last) else len(self.last)
        for i in range(m):
            self.last[i] = data[i]
        self.last_n = m
        self.tx_bytes += n
        self.tx_frames += 1
        if self.record is not None:
            self.record.extend(data)
