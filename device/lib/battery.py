"""Battery voltage through a resistor divider on an ADC pin, filtered, with a low-voltage flag."""


class Battery:
    """``sample()`` once per period; ``mv`` is the filtered voltage, ``low`` has 100 mV hysteresis."""

    def __init__(self, adc, divider_ratio, vref_mv, low_mv):
        self._read = adc.read_u16
        # mv = (raw >> 4) * k // 4096 keeps every product below 2**30 (12-bit reading, k < 2**18).
        self._k = int(vref_mv * divider_ratio)
        self.low_mv = low_mv
        self.mv = 0
        self.low = False

    def sample(self):
        mv = ((self._read() >> 4) * self._k) >> 12
        # First-order filter, weight 1/4: ADC noise out, a sagging battery still shows within seconds.
        self.mv = mv if self.mv == 0 else self.mv + ((mv - self.mv) >> 2)
        if self.low:
            self.low = self.mv < self.low_mv + 100
        else:
            self.low = self.mv < self.low_mv
