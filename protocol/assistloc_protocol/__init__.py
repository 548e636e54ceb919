"""assistloc wire protocol: one schema, shared by the MicroPython firmware and the CPython host."""
