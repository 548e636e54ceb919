"""Battery pack whose terminal voltage sags under load: V = V_oc(charge) - I * R_internal."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class BatteryParams:
    full_voltage: float = 12.6  # open-circuit voltage when full (3S LiPo)
    empty_voltage: float = 10.5  # open-circuit voltage when empty
    capacity_ah: float = 2.2
    internal_resistance: float = 0.15  # ohm
    idle_current: float = 0.35  # A drawn by the electronics (Pi, Teensy, sensors)
    initial_charge: float = 1.0  # state of charge 0..1


class Battery:
    """Linear open-circuit curve over the state of charge; the load current is set by the motors each step."""

    def __init__(self, p: BatteryParams) -> None:
        self.p = p
        self.charge = p.initial_charge
        self.current = p.idle_current

    def open_circuit(self) -> float:
        p = self.p
        return p.empty_voltage + (p.full_voltage - p.empty_voltage) * self.charge

    def voltage(self) -> float:
        return self.open_circuit() - self.current * self.p.internal_resistance

    def step(self, dt: float, motor_current: float) -> None:
        """Draw idle + motor current for dt seconds."""
        self.current = self.p.idle_current + max(0.0, motor_current)
        self.charge = max(0.0, self.charge - self.current * dt / (3600.0 * self.p.capacity_ah))
