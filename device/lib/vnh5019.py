"""VNH5019 H-bridge: PWM duty plus INA/INB direction; brake (INA = INB = 0, low sides on) and coast."""

from micropython import const

DUTY_FULL = const(10000)  # duty unit: 1e-4, as on the wire


class VNH5019:
    """``set(duty)`` with duty in -10000..10000; ``en`` (EN/DIAG pin, optional) is needed for a true coast."""

    def __init__(self, pwm, ina, inb, en=None, invert=False):
        self._duty_u16 = pwm.duty_u16
        self._ina = ina.value
        self._inb = inb.value
        self._en = en.value if en is not None else None
        self._sign = -1 if invert else 1
        self.duty = 0
        self.braking = False
        self.coast()

    def set(self, duty):
        if duty > DUTY_FULL:
            duty = DUTY_FULL
        elif duty < -DUTY_FULL:
            duty = -DUTY_FULL
        self.duty = duty
        self.braking = False
        if self._en is not None:
            self._en(1)
        d = duty * self._sign
        if d >= 0:
            self._ina(1)
            self._inb(0)
        else:
            self._ina(0)
            self._inb(1)
            d = -d
        # 10000 * 65535 stays below 2**30: no big int.
        self._duty_u16(d * 65535 // DUTY_FULL)

    def brake(self):
        """Both low-side switches on: the motor is shorted through ground."""
        self.duty = 0
        self.braking = True
        if self._en is not None:
            self._en(1)
        self._ina(0)
        self._inb(0)
        self._duty_u16(65535)

    def coast(self):
        """Bridge off: with EN wired the outputs float; without it PWM 0 is the closest thing."""
        self.duty = 0
        self.braking = False
        self._duty_u16(0)
        self._ina(0)
        self._inb(0)
        if self._en is not None:
            self._en(0)
