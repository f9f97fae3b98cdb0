"""Synchronous Modbus TCP client of the Festo VTEM (pymodbus 3.x ``ModbusTcpClient``).

Every Modbus, socket or exception-response failure is raised as :class:`VtemError` naming the
operation and the PDU address (an exception reply as its subclass :class:`VtemDeviceError`:
the link works); after a transport failure the socket is closed so that the next call
reconnects from scratch. Pressures here are integer mbar, as on the wire.
"""
from __future__ import annotations

import time
from typing import Callable, Iterable, Mapping, Optional, Sequence

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from . import registers as R
from .errors import VtemDeviceError, VtemError

ALL_SLOTS = tuple(range(R.N_SLOTS))


class VtemClient:
    """One Modbus TCP connection to a VTEM.

    ``device_id`` is the Modbus unit/slave id (pymodbus 3.16 calls it ``device_id``);
    ``timeout`` (s) bounds connect and each response; ``retries`` resends per request (0 keeps
    a dead link from blocking a 100 Hz loop for several timeouts).
    """

    def __init__(self, host: str, port: int = 502, *, device_id: int = 1, timeout: float = 0.5,
                 retries: int = 0, convention: R.AddressConvention = R.DEFAULT_CONVENTION,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not 0 <= device_id <= 255:
            raise ValueError(f"device_id: expected 0..255, got {device_id}")
        if not timeout > 0:
            raise ValueError(f"timeout: expected a positive float, got {timeout}")
        self.host, self.port, self.device_id, self.timeout = host, int(port), device_id, timeout
        self.convention = convention
        self._clock, self._sleep = clock, sleep
        self._client = ModbusTcpClient(host, port=self.port, timeout=timeout, retries=retries)

    # --- connection --------------------------------------------------------------------

    def __repr__(self) -> str:
        return f"VtemClient({self.host}:{self.port}, device {self.device_id}, {self.convention.name})"

    @property
    def connected(self) -> bool:
        return self._client.connected

    def connect(self) -> None:
        try:
            ok = self._client.connect()
        except (ModbusException, OSError) as err:
            raise VtemError(f"connect to {self.host}:{self.port} failed: {err}") from err
        if not ok:
            raise VtemError(f"connect to {self.host}:{self.port} failed (no TCP connection)")

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> "VtemClient":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- raw register access -----------------------------------------------------------

    def _call(self, what: str, address: int, fn, *args, **kwargs):
        try:
            rr = fn(*args, device_id=self.device_id, **kwargs)
        except (ModbusException, OSError) as err:
            self._client.close()
            raise VtemError(f"{what} at address {address} on {self.host}:{self.port} failed: {err}") from err
        if rr is None:
            raise VtemError(f"{what} at address {address} on {self.host}:{self.port}: no reply")
        if rr.isError():
            raise VtemDeviceError(f"{what} at address {address} on {self.host}:{self.port}: "
                                  f"device answered {rr}")
        return rr

    def write_registers(self, address: int, values: Sequence[int]) -> None:
        """One FC16 write of consecutive registers starting at PDU ``address``."""
        values = [int(v) for v in values]
        for v in values:
            if not 0 <= v <= R.REGISTER_MAX:
                raise ValueError(f"register value at address {address}: expected 0..65535, got {v}")
        self._call("write_registers", address, self._client.write_registers, address, values)

    def read_input_block(self, offset: int, count: int) -> list[int]:
        """Read ``count`` registers of the input block from ``offset`` (FC per convention)."""
        address = self.convention.input_address(offset)
        if self.convention.input_function == "input":
            rr = self._call("read_input_registers", address, self._client.read_input_registers,
                            address, count=count)
        else:
            rr = self._call("read_holding_registers", address, self._client.read_holding_registers,
                            address, count=count)
        regs = list(rr.registers)
        if len(regs) < count:
            raise VtemError(f"read at address {address}: expected {count} registers, got {len(regs)}")
        return regs[:count]

    def read_output_block(self, offset: int, count: int) -> list[int]:
        address = self.convention.output_address(offset)
        rr = self._call("read_holding_registers", address, self._client.read_holding_registers,
                        address, count=count)
        return list(rr.registers)[:count]

    # --- VTEM operations ---------------------------------------------------------------

    def write_control_word(self, slot: int, motion_app_id: int, app_control: int) -> None:
        word = R.pack_control_word(motion_app_id, app_control)
        self.write_registers(R.control_word_address(slot, self.convention), [word])

    def acknowledge_errors(self, slots: Iterable[int] = ALL_SLOTS) -> None:
        """Motion app 62, app control 1 on each slot."""
        for slot in slots:
            self.write_control_word(slot, R.APP_ACKNOWLEDGE_ERRORS, R.APP_CONTROL_ACKNOWLEDGE)

    def enable_regulation(self, slots: Iterable[int], timeout_s: float = 2.0,
                          poll_s: float = 0.01) -> dict[int, R.SlotStatus]:
        """Start proportional pressure regulation (app 3, control 3) and wait until running.

        Raises :class:`VtemError` naming the first slot not running and the status it showed
        when ``timeout_s`` elapses. -> the final status of each slot.
        """
        slots = tuple(sorted(set(slots)))
        for slot in slots:
            self.write_control_word(slot, R.APP_PROPORTIONAL_PRESSURE, R.APP_CONTROL_BOTH_VALVES)
        deadline = self._clock() + timeout_s
        while True:
            status = self.read_status(slots)
            waiting = [s for s in slots if not (status[s].running and
                                                status[s].motion_app_id == R.APP_PROPORTIONAL_PRESSURE)]
            if not waiting:
                return status
            if self._clock() >= deadline:
                s = waiting[0]
                raise VtemError(
                    f"enable_regulation: slot {s} not running after {timeout_s:.3g} s "
                    f"(status word at address {R.status_word_address(s, self.convention)}: "
                    f"{status[s]}; expected app {R.APP_PROPORTIONAL_PRESSURE} state {R.STATE_RUNNING})")
            self._sleep(poll_s)

    def write_setpoints_mbar(self, setpoints: Mapping[int, int],
                             proceed: Optional[Callable[[], bool]] = None) -> bool:
        """Write ``{valve: mbar}``; consecutive registers go in one FC16 write each.

        The two valves of one slot are adjacent; slots are separated by their control word,
        which is never rewritten here, so a full 16-valve update is 8 writes. ``proceed``
        (optional) is asked before every write after the first: False stops there (the rest
        is not written) and this returns False; True otherwise.
        """
        items = []
        for valve, mbar in setpoints.items():
            mbar = int(mbar)
            if not 0 <= mbar <= R.REGISTER_MAX:
                raise ValueError(f"setpoint of valve {valve}: expected 0..65535 mbar, got {mbar}")
            items.append((R.setpoint_address(valve, self.convention), mbar))
        for k, (address, values) in enumerate(R.contiguous_runs(items)):
            if k and proceed is not None and not proceed():
                return False
            self.write_registers(address, values)
        return True

    def _read_input_span(self, offsets: Sequence[int]) -> dict[int, int]:
        lo, hi = min(offsets), max(offsets)
        regs = self.read_input_block(lo, hi - lo + 1)
        return {off: regs[off - lo] for off in offsets}

    def read_actual_mbar(self, valves: Iterable[int]) -> dict[int, int]:
        """-> ``{valve: actual mbar}`` from one read covering all requested valves."""
        valves = tuple(valves)
        if not valves:
            return {}
        offs = {v: R.actual_pressure_offset(v) for v in valves}
        words = self._read_input_span(list(offs.values()))
        return {v: words[o] for v, o in offs.items()}

    def read_status(self, slots: Iterable[int] = ALL_SLOTS) -> dict[int, R.SlotStatus]:
        slots = tuple(slots)
        if not slots:
            return {}
        offs = {s: R.status_word_offset(s) for s in slots}
        words = self._read_input_span(list(offs.values()))
        return {s: R.unpack_status_word(words[o]) for s, o in offs.items()}

    def read_image(self, slots: Iterable[int]) -> tuple[dict[int, R.SlotStatus], dict[int, int]]:
        """Status of ``slots`` and actual mbar of both their valves in a single read."""
        slots = tuple(slots)
        if not slots:
            return {}, {}
        valves = [2 * s + k for s in slots for k in (0, 1)]
        offs = [R.status_word_offset(s) for s in slots] + [R.actual_pressure_offset(v) for v in valves]
        words = self._read_input_span(offs)
        status = {s: R.unpack_status_word(words[R.status_word_offset(s)]) for s in slots}
        actual = {v: words[R.actual_pressure_offset(v)] for v in valves}
        return status, actual

    def switch_off(self, exhaust_s: float = 1.0, slots: Iterable[int] = ALL_SLOTS) -> None:
        """All setpoints of ``slots`` to 0, wait ``exhaust_s`` for the chambers to exhaust,
        then motion app 61 (control 0) on each slot."""
        slots = tuple(slots)
        self.write_setpoints_mbar({2 * s + k: 0 for s in slots for k in (0, 1)})
        self._sleep(exhaust_s)
        for slot in slots:
            self.write_control_word(slot, R.APP_SWITCH_OFF, R.APP_CONTROL_SWITCH_OFF)
