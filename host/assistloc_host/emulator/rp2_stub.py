"""The ``rp2`` module under the emulator: ``asm_pio`` assembles the firmware's PIO program and a small
interpreter runs it, event-driven: after every change of its input pins the state machine executes until
it is back at the top of its loop with nothing new to do (real PIO samples at MHz rates, far above any
encoder edge rate, so running "until settled" is the same observable behaviour).

Only what a sampling program needs is modelled: mov, in, jmp (always, !x, x--, !y, y--, x!=y), push,
set; left shift; a joined 8-deep RX FIFO; a full FIFO stalls the machine on push, as in silicon.
"""

from __future__ import annotations

import types
from collections import deque
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from assistloc_host.emulator.board import BoardIO

MASK32 = 0xFFFFFFFF
MAX_SETTLE = 1000  # instructions per settle; a program that never returns to its top is a bug


class _Operand:
    def __init__(self, name: str, inverted: bool = False) -> None:
        self.name = name
        self.inverted = inverted

    def __invert__(self) -> _Operand:
        return _Operand(self.name, not self.inverted)


class Program:
    def __init__(self, fifo_join: int, in_shiftdir: int) -> None:
        self.instrs: list[tuple] = []
        self.labels: dict[str, int] = {}
        self.wrap_target = 0
        self.wrap = -1
        self.fifo_join = fifo_join
        self.in_shiftdir = in_shiftdir


def _namespace(emit: Callable[[tuple], None], prog: Program | None) -> dict[str, Any]:
    ns: dict[str, Any] = {n: _Operand(n) for n in (
        "pins", "x", "y", "null", "isr", "osr", "pc", "exec", "status",
        "not_x", "x_dec", "not_y", "y_dec", "x_not_y", "pin", "not_osre", "block", "noblock")}

    def label(name: str) -> None:
        prog.labels[name] = len(prog.instrs)

    def wrap_target() -> None:
        prog.wrap_target = len(prog.instrs)

    def wrap() -> None:
        prog.wrap = len(prog.instrs) - 1

    def jmp(cond: Any, target: Any = None) -> None:
        if target is None:
            cond, target = None, cond
        emit(("jmp", cond.name if cond is not None else None, target))

    ns.update(
        label=label, wrap_target=wrap_target, wrap=wrap, jmp=jmp,
        mov=lambda dst, src: emit(("mov", dst.name, src.name, src.inverted)),
        in_=lambda src, n: emit(("in", src.name, n)),
        push=lambda block=ns["block"]: emit(("push", block.name == "block")),
        set=lambda dst, v: emit(("set", dst.name, v)),
    )
    return ns


class PIO:
    SHIFT_LEFT = 0
    SHIFT_RIGHT = 1
    JOIN_NONE = 0
    JOIN_TX = 1
    JOIN_RX = 2
    IN_LOW = 0
    IN_HIGH = 1
    OUT_LOW = 0
    OUT_HIGH = 1


def asm_pio(*, fifo_join: int = PIO.JOIN_NONE, in_shiftdir: int = PIO.SHIFT_LEFT, **_: Any):
    """Run the program function with the PIO instruction names in its globals, as MicroPython's rp2 does."""

    def assemble(fn: Callable) -> Program:
        prog = Program(fifo_join, in_shiftdir)
        ns = _namespace(prog.instrs.append, prog)
        g = fn.__globals__
        saved = {k: g[k] for k in ns if k in g}
        g.update(ns)
        try:
            fn()
        finally:
            for k in ns:
                g.pop(k, None)
            g.update(saved)
        if prog.wrap < 0:
            prog.wrap = len(prog.instrs) - 1
        return prog

    return assemble


class StateMachine:
    def __init__(self, io: BoardIO, sm_id: int, prog: Program, freq: int = 125_000_000, *,
                 in_base: Any = None, **_: Any) -> None:
        if in_base is None:
            raise ValueError("StateMachine needs in_base for an input program")
        self._io = io
        self.id = sm_id
        self.prog = prog
        self.base = in_base.id
        self.x = self.y = self.isr = 0
        self.pc = prog.wrap_target
        self.fifo: deque[int] = deque()
        self.depth = 8 if prog.fifo_join == PIO.JOIN_RX else 4
        self.running = False
        self.stalled = False
        io.pio_machines.append(self)

    def active(self, on: int | None = None) -> bool | None:
        if on is None:
            return self.running
        self.running = bool(on)
        if self.running:
            self.settle()
        return None

    def rx_fifo(self) -> int:
        return len(self.fifo)

    def get(self, buf: Any = None, shift: int = 0) -> int:
        if not self.fifo:
            raise RuntimeError("the emulator does not block in StateMachine.get(): check rx_fifo() first")
        v = self.fifo.popleft() >> shift
        if self.stalled:
            self.settle()
        return v

    def exec(self, instr: str) -> None:
        """Execute one instruction given as text, out of program order (the pc does not move)."""
        code: list[tuple] = []
        eval(instr, _namespace(code.append, None))
        self._execute(code[0], forced=True)

    def _pins(self, n: int) -> int:
        v = 0
        for i in range(n):
            v |= self._io.pin_level(self.base + i) << i
        return v

    def _read(self, src: str, inverted: bool) -> int:
        if src not in ("null", "x", "y", "isr"):
            raise ValueError(f"mov from {src} is not modelled (read pins with in_)")
        v = 0 if src == "null" else getattr(self, src)
        return (~v & MASK32) if inverted else v

    def _execute(self, ins: tuple, forced: bool = False) -> bool:
        """Run one instruction; False when it stalls."""
        op = ins[0]
        nxt = self.pc + 1 if self.pc != self.prog.wrap else self.prog.wrap_target
        if op == "mov":
            setattr(self, ins[1], self._read(ins[2], ins[3]))
        elif op == "in":
            bits = self._pins(ins[2]) if ins[1] == "pins" else self._read(ins[1], False) & ((1 << ins[2]) - 1)
            self.isr = ((self.isr << ins[2]) | bits) & MASK32
        elif op == "set":
            setattr(self, ins[1], ins[2] & 31)
        elif op == "push":
            if len(self.fifo) >= self.depth:
                if ins[1]:
                    return False
            else:
                self.fifo.append(self.isr)
            self.isr = 0
        elif op == "jmp":
            cond = ins[1]
            take = True
            if cond == "x_not_y":
                take = self.x != self.y
            elif cond == "not_x":
                take = self.x == 0
            elif cond == "not_y":
                take = self.y == 0
            elif cond == "x_dec":
                take = self.x != 0
                self.x = (self.x - 1) & MASK32
            elif cond == "y_dec":
                take = self.y != 0
                self.y = (self.y - 1) & MASK32
            if take:
                nxt = self.prog.labels[ins[2]] if isinstance(ins[2], str) else ins[2]
        if not forced:
            self.pc = nxt
        return True

    def settle(self) -> None:
        """Execute until the loop top is reached twice in a row without a push, or a push stalls."""
        if not self.running:
            return
        self.stalled = False
        quiet_tops = 0
        for _ in range(MAX_SETTLE):
            if self.pc == self.prog.wrap_target:
                quiet_tops += 1
                if quiet_tops > 2:
                    return
            ins = self.prog.instrs[self.pc]
            if ins[0] == "push":
                quiet_tops = 0
            if not self._execute(ins):
                self.stalled = True
                return
        raise RuntimeError("PIO program did not settle: it never returns to its wrap target")


def make_rp2(io: BoardIO) -> types.ModuleType:
    m = types.ModuleType("rp2")
    m.PIO = PIO
    m.asm_pio = asm_pio
    m.StateMachine = lambda sm_id, prog, freq=125_000_000, **kw: StateMachine(io, sm_id, prog, freq, **kw)
    return m
