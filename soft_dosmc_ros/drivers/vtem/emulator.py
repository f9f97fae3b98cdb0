"""Modbus TCP emulator of a Festo VTEM in proportional-pressure mode (pymodbus server API).

Behaviour (see :mod:`.registers` for the map and the address conventions):

* control word app 3 / control 3: the slot reports app 3 and, after ``enable_delay_s``,
  valve state 2 (running); until then state 0. A slot in error stays in error.
* app 62 / control 1: clears a slot error (state 1, off).
* app 61 / control 0: regulation off (state 1); the actual pressures decay to 0.
* setpoints (mbar) of a running slot are clamped to ``max_mbar`` and followed by the actual
  pressures through a first-order lag (``time_constant_s``) integrated by a background thread
  at ``rate_hz``; slots not running (or in error) exhaust towards 0.
* :meth:`VtemModel.inject_error` puts a slot in error state 3 (vented) until acknowledged.
* :meth:`VtemModel.fail_next` (fault injection for tests): the next N read or write requests
  are answered with a Modbus exception reply (default code 4, device failure); a refused
  write changes nothing and is not logged.
* every applied write is logged with a ``time.monotonic()`` stamp (:meth:`VtemModel.writes`);
  ``on_write`` (``--log-writes`` on the command line: one ``write T ADDRESS V,V..`` line per
  write on stdout) lets a test follow the writes of an emulator in another process.

Run ``python -m soft_dosmc_ros.drivers.vtem.emulator --port 0`` (or the ``vtem_emulator``
executable): binds 127.0.0.1 by default and prints ``vtem_emulator listening on HOST:PORT``
once ready; SIGINT/SIGTERM stop it cleanly (exit 0).
"""
from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.server import ModbusTcpServer

from . import registers as R

FC_READ_HOLDING = 3
FC_READ_INPUT = 4
FC_WRITE_SINGLE = 6
FC_WRITE_MULTIPLE = 16
FC_READ_WRITE_MULTIPLE = 23


class WriteRecord(NamedTuple):
    t: float                 # time.monotonic() when the server handled the write
    address: int             # PDU address of the first register
    values: tuple[int, ...]

    def offsets(self, convention: R.AddressConvention) -> range:
        start = self.address - convention.output_base
        return range(start, start + len(self.values))


@dataclass
class _Slot:
    app_id: int = R.APP_SWITCH_OFF
    state: int = R.STATE_OFF
    running_at: float | None = None   # when a pending enable becomes running
    error: bool = False


class VtemModel:
    """Register state and dynamics of the emulated terminal; thread-safe."""

    def __init__(self, *, time_constant_s: float = 0.05, max_mbar: int = 2000,
                 enable_delay_s: float = 0.05, convention: R.AddressConvention = R.DEFAULT_CONVENTION,
                 on_write: Callable[[WriteRecord], None] | None = None):
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s: expected > 0, got {time_constant_s}")
        if not 0 < max_mbar <= R.REGISTER_MAX:
            raise ValueError(f"max_mbar: expected 1..65535, got {max_mbar}")
        self.time_constant_s = float(time_constant_s)
        self.max_mbar = int(max_mbar)
        self.enable_delay_s = float(enable_delay_s)
        self.convention = convention
        self.on_write = on_write
        self._lock = threading.Lock()
        self._failing = {"read": [0, 0], "write": [0, 0]}   # kind -> [requests left, code]
        self.reset()

    def reset(self) -> None:
        """Power-on state: all slots off (app 61, state 1), setpoints and pressures 0."""
        with getattr(self, "_lock", threading.Lock()):
            self._slots = [_Slot() for _ in range(R.N_SLOTS)]
            self._output = [0] * R.OUTPUT_BLOCK_SIZE       # holding image, raw as written
            self._pressure = [0.0] * R.N_VALVES             # actual, mbar
            self._log: list[WriteRecord] = []

    # --- observation (tests) -----------------------------------------------------------

    def writes(self) -> list[WriteRecord]:
        with self._lock:
            return list(self._log)

    def clear_log(self) -> None:
        with self._lock:
            self._log.clear()

    def setpoint_raw(self, valve: int) -> int:
        with self._lock:
            return self._output[R.setpoint_offset(valve)]

    def control_word(self, slot: int) -> int:
        with self._lock:
            return self._output[R.control_word_offset(slot)]

    def actual_mbar(self, valve: int) -> float:
        with self._lock:
            return self._pressure[valve]

    def status(self, slot: int, now: float | None = None) -> R.SlotStatus:
        with self._lock:
            return R.unpack_status_word(self._status_word(slot, time.monotonic() if now is None else now))

    def target_mbar(self, valve: int, now: float | None = None) -> int:
        with self._lock:
            return self._target(valve, time.monotonic() if now is None else now)

    def input_image(self, now: float | None = None) -> list[int]:
        with self._lock:
            return self._input_image(time.monotonic() if now is None else now)

    # --- faults ------------------------------------------------------------------------

    def inject_error(self, slot: int) -> None:
        """Slot goes to error state 3 and vents; needs app 62 / control 1 to clear."""
        R.control_word_offset(slot)
        with self._lock:
            s = self._slots[slot]
            s.error, s.state, s.running_at = True, R.STATE_ERROR, None

    def fail_next(self, kind: str, count: int = 1, code: int = ExcCodes.DEVICE_FAILURE) -> None:
        """Answer the next ``count`` requests of ``kind`` ('read' or 'write') with Modbus
        exception ``code`` (1..11); ``count=0`` stops a pending injection."""
        if kind not in self._failing:
            raise ValueError(f"kind: expected 'read' or 'write', got {kind!r}")
        if count < 0:
            raise ValueError(f"count: expected >= 0, got {count}")
        code = ExcCodes(code)
        with self._lock:
            self._failing[kind] = [int(count), code]

    def take_fault(self, kind: str) -> ExcCodes | None:
        """The exception code a request of ``kind`` gets now (consumes one), or None."""
        with self._lock:
            pending = self._failing[kind]
            if pending[0] <= 0:
                return None
            pending[0] -= 1
            return pending[1]

    # --- internals (lock held) ---------------------------------------------------------

    def _running(self, slot: int, now: float) -> bool:
        s = self._slots[slot]
        return (not s.error and s.app_id == R.APP_PROPORTIONAL_PRESSURE
                and s.running_at is not None and now >= s.running_at)

    def _status_word(self, slot: int, now: float) -> int:
        s = self._slots[slot]
        if s.error:
            state = R.STATE_ERROR
        elif s.running_at is not None:
            state = R.STATE_RUNNING if now >= s.running_at else 0
        else:
            state = s.state
        return R.pack_status_word(s.app_id, state)

    def _target(self, valve: int, now: float) -> int:
        if not self._running(valve // 2, now):
            return 0
        return min(self._output[R.setpoint_offset(valve)], self.max_mbar)

    def _input_image(self, now: float) -> list[int]:
        img = [0] * R.INPUT_BLOCK_SIZE
        for slot in range(R.N_SLOTS):
            img[R.status_word_offset(slot)] = self._status_word(slot, now)
        for v in range(R.N_VALVES):
            img[R.actual_pressure_offset(v)] = max(0, min(R.REGISTER_MAX, int(round(self._pressure[v]))))
        return img

    def _control(self, slot: int, word: int, now: float) -> None:
        app, ctl = R.unpack_control_word(word)
        s = self._slots[slot]
        if app == R.APP_PROPORTIONAL_PRESSURE and ctl == R.APP_CONTROL_BOTH_VALVES:
            s.app_id = app
            if not s.error and s.running_at is None:
                s.running_at = now + self.enable_delay_s
        elif app == R.APP_ACKNOWLEDGE_ERRORS and ctl == R.APP_CONTROL_ACKNOWLEDGE:
            s.app_id, s.error, s.state, s.running_at = app, False, R.STATE_OFF, None
        elif app == R.APP_SWITCH_OFF and ctl == R.APP_CONTROL_SWITCH_OFF:
            s.app_id, s.state, s.running_at = app, R.STATE_OFF, None
        # Any other word is stored but ignored (the real terminal knows more apps).

    def handle_write(self, offset: int, values: Sequence[int], address: int, now: float) -> None:
        record = WriteRecord(now, address, tuple(int(v) for v in values))
        with self._lock:
            self._log.append(record)
            for i, v in enumerate(values):
                off = offset + i
                if not 0 <= off < R.OUTPUT_BLOCK_SIZE:
                    continue
                self._output[off] = int(v)
                rel = off - R.OUTPUT_SLOT0_OFFSET
                if rel >= 0 and rel % R.WORDS_PER_SLOT == 0:
                    self._control(rel // R.WORDS_PER_SLOT, int(v), now)
        if self.on_write is not None:
            self.on_write(record)

    def step(self, dt: float, now: float) -> None:
        """Advance the first-order lag by ``dt`` seconds."""
        alpha = 1.0 - math.exp(-dt / self.time_constant_s)
        with self._lock:
            for v in range(R.N_VALVES):
                self._pressure[v] += (self._target(v, now) - self._pressure[v]) * alpha


class EmulatorServer:
    """The emulator in a background thread: ``with EmulatorServer() as emu: emu.port ...``.

    ``port=0`` picks a free port; :meth:`stop` then :meth:`start` again reuses the same port
    and keeps the model (a network outage, not a power cycle; call ``model.reset()`` for that).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, model: VtemModel | None = None,
                 rate_hz: float = 1000.0, **model_kwargs):
        self.host, self.port = host, int(port)
        self.model = model if model is not None else VtemModel(**model_kwargs)
        self.rate_hz = float(rate_hz)
        self._thread: threading.Thread | None = None
        self._physics: threading.Thread | None = None
        self._halt = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_async: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.last_request_t: float | None = None   # steady clock of the last request served

    @property
    def convention(self) -> R.AddressConvention:
        return self.model.convention

    # --- pymodbus wiring ---------------------------------------------------------------

    def _device(self) -> SimDevice:
        conv = self.convention
        hr = [SimData(conv.output_base, count=R.OUTPUT_BLOCK_SIZE, values=0, datatype=DataType.REGISTERS)]
        ir = [SimData(conv.input_base, count=R.INPUT_BLOCK_SIZE, values=0, datatype=DataType.REGISTERS)]
        if conv.input_function == "holding":
            hr.append(SimData(conv.input_base, count=R.INPUT_BLOCK_SIZE, values=0,
                              datatype=DataType.REGISTERS, readonly=True))
        coils = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        discrete = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        return SimDevice(0, simdata=(coils, discrete, hr, ir), action=self._action)

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        # Called by pymodbus for every valid request with the live register list of the block;
        # inputs are refreshed from the model, writes are forwarded to it.
        now = time.monotonic()
        self.last_request_t = now
        conv = self.convention
        in_block = conv.input_base <= address < conv.input_base + R.INPUT_BLOCK_SIZE
        fault = self.model.take_fault("read" if set_values is None else "write")
        if fault is not None:
            return fault
        if set_values is None:
            if in_block and (function_code == FC_READ_INPUT or conv.input_function == "holding"):
                img = self.model.input_image(now)
                first = conv.input_base - start_address
                registers[first:first + R.INPUT_BLOCK_SIZE] = img
            return None
        if function_code in (FC_WRITE_SINGLE, FC_WRITE_MULTIPLE, FC_READ_WRITE_MULTIPLE):
            self.model.handle_write(address - conv.output_base, list(set_values), address, now)
        return None

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_async = asyncio.Event()
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        await server.serve_forever(background=True)
        try:
            sockets = server.transport.sockets  # asyncio.Server
            self.port = sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop_async.wait()
        finally:
            await server.shutdown()

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as err:  # reported by start()
            self._error = err
            self._ready.set()

    def _physics_loop(self) -> None:
        period = 1.0 / self.rate_hz
        last = time.monotonic()
        while not self._halt.wait(period):
            now = time.monotonic()
            self.model.step(now - last, now)
            last = now

    # --- public ------------------------------------------------------------------------

    def start(self, timeout_s: float = 5.0) -> "EmulatorServer":
        if self._thread is not None:
            raise RuntimeError("emulator already running")
        self._ready.clear()
        self._error = None
        self._halt.clear()
        self._thread = threading.Thread(target=self._run, name="vtem-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            err = self._error
            self.stop()
            raise RuntimeError(f"vtem emulator failed to listen on {self.host}:{self.port}: {err}") from err
        self._physics = threading.Thread(target=self._physics_loop, name="vtem-physics", daemon=True)
        self._physics.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._halt.set()
        if self._loop is not None and self._stop_async is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop_async.set)
            except RuntimeError:
                pass  # loop already closed
        for th in (self._thread, self._physics):
            if th is not None:
                th.join(timeout_s)
        self._thread = self._physics = None
        self._loop = self._stop_async = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "EmulatorServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vtem_emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5020, help="TCP port; 0 = pick a free one (default 5020)")
    p.add_argument("--time-constant", type=float, default=0.05, help="pressure lag time constant, s")
    p.add_argument("--max-mbar", type=int, default=2000, help="device maximum setpoint, mbar")
    p.add_argument("--enable-delay", type=float, default=0.05, help="delay from app 3 to running, s")
    p.add_argument("--rate", type=float, default=1000.0, help="dynamics update rate, Hz")
    p.add_argument("--address-convention", choices=sorted(R.CONVENTIONS), default=R.DEFAULT_CONVENTION.name,
                   help="PDU address convention (see soft_dosmc_ros.drivers.vtem.registers)")
    p.add_argument("--inject-error", type=int, action="append", default=[], metavar="SLOT",
                   help="start with SLOT in error state (needs acknowledgement); repeatable")
    p.add_argument("--log-writes", action="store_true",
                   help="print every applied write as 'write T ADDRESS V,V..' (T: time.monotonic())")
    return p


def print_write(record: WriteRecord) -> None:
    print(f"write {record.t:.6f} {record.address} {','.join(map(str, record.values))}", flush=True)


def parse_write(line: str) -> WriteRecord | None:
    """A ``--log-writes`` line -> :class:`WriteRecord` (None for any other line)."""
    parts = line.split()
    if len(parts) != 4 or parts[0] != "write":
        return None
    return WriteRecord(float(parts[1]), int(parts[2]), tuple(int(v) for v in parts[3].split(",")))


#: started by a script (``scripts/lib.sh``): the script's pid, the emulator ends with it
PARENT_ENV = "SDR_PARENT_PID"
#: after its script died: serve on while clients still talk to it (the driver's switch-off
#: and the vent sentinel's vent come after the script's death), until this long without a
#: request, and never longer than LINGER_MAX_S
LINGER_IDLE_S = 2.0
LINGER_MAX_S = 30.0


def _follow_parent() -> int:
    """SIGTERM when the script named by ``SDR_PARENT_PID`` dies (``processes.end_with_parent``),
    so a SIGKILLed script leaves no emulator behind; -> that pid, 0 when not set."""
    from soft_dosmc_ros.processes import end_with_parent

    try:
        parent = int(os.environ.get(PARENT_ENV, "0") or 0)
    except ValueError:
        return 0
    if parent > 0:
        end_with_parent(parent)
    return max(parent, 0)


def _linger(server: "EmulatorServer") -> None:
    """The script died (not a plain stop): the nodes it started got the same SIGTERM and the
    driver is switching the terminal off through this server. Keep serving until the link has
    been idle for LINGER_IDLE_S (or LINGER_MAX_S passed), so that switch-off and the
    sentinel's vent are not cut off by the emulator's own exit."""
    start = time.monotonic()
    while time.monotonic() - start < LINGER_MAX_S and server.running:
        last = server.last_request_t
        if time.monotonic() - (start if last is None else max(last, start)) >= LINGER_IDLE_S:
            return
        time.sleep(0.1)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        print(f"vtem_emulator: --port: expected 0..65535, got {args.port}", file=sys.stderr)
        return 2
    try:
        model = VtemModel(time_constant_s=args.time_constant, max_mbar=args.max_mbar,
                          enable_delay_s=args.enable_delay,
                          convention=R.CONVENTIONS[args.address_convention],
                          on_write=print_write if args.log_writes else None)
        for slot in args.inject_error:
            model.inject_error(slot)
    except ValueError as err:
        print(f"vtem_emulator: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    parent = _follow_parent()

    def on_signal(signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    server = EmulatorServer(args.host, args.port, model=model, rate_hz=args.rate)
    try:
        try:
            server.start()
        except RuntimeError as err:
            print(f"vtem_emulator: {err}", file=sys.stderr)
            return 1
        print(f"vtem_emulator listening on {args.host}:{server.port}", flush=True)
        while not stop.wait(0.2):
            if not server.running:
                print("vtem_emulator: server thread ended unexpectedly", file=sys.stderr)
                return 1
        if parent and os.getppid() != parent:
            _linger(server)
        return 0
    finally:
        server.stop()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
