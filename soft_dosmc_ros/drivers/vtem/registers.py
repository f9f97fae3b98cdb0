"""Festo VTEM register map: constants and pure functions (no I/O, no pymodbus).

Register facts (from the group's public VTEM driver), written in Festo's reference numbers:

* output data = holding registers from **40001**: the control word of slot ``s`` at
  ``40001 + 2 + 3*s`` = ``(app_control << 6) | motion_app_id``; the setpoint (mbar) of valve
  ``v`` at ``40001 + 2 + 3*(v//2) + 1 + v%2``;
* input data from **45392**: the status word of slot ``s`` at ``45392 + 3 + 3*s``
  (``motion_app_id`` = bits 0-5, ``valve_state`` = bits 6-7); the actual pressure (mbar) of
  valve ``v`` at ``45392 + 3 + 3*(v//2) + 1 + v%2``.

Address convention (how a reference number becomes the address in the Modbus PDU)
--------------------------------------------------------------------------------
Everything below is computed as an *offset* from the start of a block (``output_offset(...)``,
``input_offset(...)``); an :class:`AddressConvention` then turns offsets into PDU addresses
and says which function code reads the input block. Two conventions are provided:

``OFFSET_CONVENTION`` (the default, as specified for this package): the classic Modicon
    "4xxxx" reading, reference ``40001`` is PDU address 0, so the output block starts at PDU
    address ``40001 - 40001 = 0``; the input block starts at PDU address
    ``45392 - 40001 = 5391`` and is read with function code 4 (read input registers).
    Example: setpoint of valve 5 = reference 40001+2+6+1+1 = 40011 -> PDU address 10.

``LITERAL_CONVENTION``: the reference numbers *are* the PDU addresses (output block at PDU
    40001, input block at PDU 45392) and the input block is read with function code 3 (read
    holding registers). This is what the group's libmodbus driver does
    (``modbus_read_registers(ctx, 45392 + 3 + 3*slot, ...)``; libmodbus takes raw PDU
    addresses), i.e. the only convention with evidence of working on a real terminal.

The two differ, so check against the terminal (or its Festo manual) before the first run:
with the wrong one the device answers with an "illegal data address" exception, which
:class:`~.client.VtemClient` reports as a :class:`~.errors.VtemError` naming the address.
The emulator implements either convention (``--address-convention``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, NamedTuple, Sequence

# Festo reference numbers of the first register of each block.
OUTPUT_BASE_REF = 40001
INPUT_BASE_REF = 45392
# Modicon 4xxxx convention: reference 40001 is PDU address 0.
MODICON_HOLDING_REF0 = 40001

# Registers before slot 0 inside each block (module-level words of the CPX/VTEM image).
OUTPUT_SLOT0_OFFSET = 2
INPUT_SLOT0_OFFSET = 3
WORDS_PER_SLOT = 3          # control/status word, valve a, valve b
N_SLOTS = 8
VALVES_PER_SLOT = 2
N_VALVES = N_SLOTS * VALVES_PER_SLOT

# Block sizes: offsets 0 .. last valve register inclusive.
OUTPUT_BLOCK_SIZE = OUTPUT_SLOT0_OFFSET + WORDS_PER_SLOT * N_SLOTS      # 26
INPUT_BLOCK_SIZE = INPUT_SLOT0_OFFSET + WORDS_PER_SLOT * N_SLOTS        # 27

# Motion apps and app-control values.
APP_PROPORTIONAL_PRESSURE = 3
APP_CONTROL_BOTH_VALVES = 3
APP_ACKNOWLEDGE_ERRORS = 62
APP_CONTROL_ACKNOWLEDGE = 1
APP_SWITCH_OFF = 61
APP_CONTROL_SWITCH_OFF = 0

# Valve states (bits 6-7 of the status word).
STATE_OFF = 1
STATE_RUNNING = 2
# The register facts do not name an error code; the emulator reports 3 for a slot fault and
# the client treats every state other than RUNNING as "not running".
STATE_ERROR = 3

APP_ID_MASK = 0x3F
APP_CONTROL_SHIFT = 6
REGISTER_MAX = 0xFFFF


@dataclass(frozen=True)
class AddressConvention:
    """How block offsets map to Modbus PDU addresses, and how the input block is read.

    ``output_base`` / ``input_base``: PDU address of offset 0 of each block.
    ``input_function``: ``"input"`` (FC4, read input registers) or ``"holding"`` (FC3).
    """

    name: str
    output_base: int
    input_base: int
    input_function: str

    def __post_init__(self):
        if self.input_function not in ("input", "holding"):
            raise ValueError(f"input_function: expected 'input' or 'holding', got {self.input_function!r}")
        for field, value in (("output_base", self.output_base), ("input_base", self.input_base)):
            if not 0 <= value <= REGISTER_MAX:
                raise ValueError(f"{field}: expected 0..65535, got {value}")

    def output_address(self, offset: int) -> int:
        return self.output_base + offset

    def input_address(self, offset: int) -> int:
        return self.input_base + offset


OFFSET_CONVENTION = AddressConvention(
    "offset", OUTPUT_BASE_REF - MODICON_HOLDING_REF0, INPUT_BASE_REF - MODICON_HOLDING_REF0, "input")
LITERAL_CONVENTION = AddressConvention("literal", OUTPUT_BASE_REF, INPUT_BASE_REF, "holding")
DEFAULT_CONVENTION = OFFSET_CONVENTION
CONVENTIONS = {c.name: c for c in (OFFSET_CONVENTION, LITERAL_CONVENTION)}


def _check_slot(slot: int) -> int:
    if isinstance(slot, bool) or not isinstance(slot, int) or not 0 <= slot < N_SLOTS:
        raise ValueError(f"slot: expected an int in 0..{N_SLOTS - 1}, got {slot!r}")
    return slot


def _check_valve(valve: int) -> int:
    if isinstance(valve, bool) or not isinstance(valve, int) or not 0 <= valve < N_VALVES:
        raise ValueError(f"valve: expected an int in 0..{N_VALVES - 1}, got {valve!r}")
    return valve


def slot_of_valve(valve: int) -> int:
    return _check_valve(valve) // VALVES_PER_SLOT


# --- offsets inside a block (convention-free) --------------------------------------------

def control_word_offset(slot: int) -> int:
    """Offset of the control word of ``slot`` in the output block (reference 40001 + this)."""
    return OUTPUT_SLOT0_OFFSET + WORDS_PER_SLOT * _check_slot(slot)


def setpoint_offset(valve: int) -> int:
    """Offset of the setpoint (mbar) of ``valve`` in the output block."""
    _check_valve(valve)
    return OUTPUT_SLOT0_OFFSET + WORDS_PER_SLOT * (valve // 2) + 1 + valve % 2


def status_word_offset(slot: int) -> int:
    """Offset of the status word of ``slot`` in the input block (reference 45392 + this)."""
    return INPUT_SLOT0_OFFSET + WORDS_PER_SLOT * _check_slot(slot)


def actual_pressure_offset(valve: int) -> int:
    """Offset of the actual pressure (mbar) of ``valve`` in the input block."""
    _check_valve(valve)
    return INPUT_SLOT0_OFFSET + WORDS_PER_SLOT * (valve // 2) + 1 + valve % 2


# --- reference numbers (as written in the facts) -----------------------------------------

def control_word_ref(slot: int) -> int:
    return OUTPUT_BASE_REF + control_word_offset(slot)


def setpoint_ref(valve: int) -> int:
    return OUTPUT_BASE_REF + setpoint_offset(valve)


def status_word_ref(slot: int) -> int:
    return INPUT_BASE_REF + status_word_offset(slot)


def actual_pressure_ref(valve: int) -> int:
    return INPUT_BASE_REF + actual_pressure_offset(valve)


# --- PDU addresses ------------------------------------------------------------------------

def control_word_address(slot: int, convention: AddressConvention = DEFAULT_CONVENTION) -> int:
    return convention.output_address(control_word_offset(slot))


def setpoint_address(valve: int, convention: AddressConvention = DEFAULT_CONVENTION) -> int:
    return convention.output_address(setpoint_offset(valve))


def status_word_address(slot: int, convention: AddressConvention = DEFAULT_CONVENTION) -> int:
    return convention.input_address(status_word_offset(slot))


def actual_pressure_address(valve: int, convention: AddressConvention = DEFAULT_CONVENTION) -> int:
    return convention.input_address(actual_pressure_offset(valve))


# --- words --------------------------------------------------------------------------------

def pack_control_word(motion_app_id: int, app_control: int) -> int:
    """``(app_control << 6) | motion_app_id``; app id 0..63, app control 0..1023."""
    if not 0 <= motion_app_id <= APP_ID_MASK:
        raise ValueError(f"motion_app_id: expected 0..63, got {motion_app_id}")
    if not 0 <= app_control <= REGISTER_MAX >> APP_CONTROL_SHIFT:
        raise ValueError(f"app_control: expected 0..1023, got {app_control}")
    return (app_control << APP_CONTROL_SHIFT) | motion_app_id


def unpack_control_word(word: int) -> tuple[int, int]:
    """-> ``(motion_app_id, app_control)``."""
    _check_register(word, "control word")
    return word & APP_ID_MASK, word >> APP_CONTROL_SHIFT


class SlotStatus(NamedTuple):
    """Decoded status word of a slot."""

    motion_app_id: int
    valve_state: int
    raw: int

    @property
    def running(self) -> bool:
        return self.valve_state == STATE_RUNNING

    def __str__(self) -> str:
        return f"app {self.motion_app_id} state {self.valve_state} (raw 0x{self.raw:04x})"


def pack_status_word(motion_app_id: int, valve_state: int) -> int:
    if not 0 <= motion_app_id <= APP_ID_MASK:
        raise ValueError(f"motion_app_id: expected 0..63, got {motion_app_id}")
    if not 0 <= valve_state <= 3:
        raise ValueError(f"valve_state: expected 0..3, got {valve_state}")
    return (valve_state << APP_CONTROL_SHIFT) | motion_app_id


def unpack_status_word(word: int) -> SlotStatus:
    """Bits 0-5 app id, bits 6-7 valve state; higher bits are ignored (kept in ``raw``)."""
    _check_register(word, "status word")
    return SlotStatus(word & APP_ID_MASK, (word >> APP_CONTROL_SHIFT) & 0x3, word)


def _check_register(word: int, what: str) -> None:
    if isinstance(word, bool) or not isinstance(word, int) or not 0 <= word <= REGISTER_MAX:
        raise ValueError(f"{what}: expected an int in 0..65535, got {word!r}")


def contiguous_runs(items: Iterable[tuple[int, int]]) -> list[tuple[int, list[int]]]:
    """Group ``(address, value)`` pairs into runs of consecutive addresses.

    -> ``[(start_address, [values...]), ...]`` sorted by address; duplicate addresses are an
    error (two values for one register in one batch is a caller bug).
    """
    ordered = sorted(items)
    runs: list[tuple[int, list[int]]] = []
    last = None
    for address, value in ordered:
        if address == last:
            raise ValueError(f"address {address}: two values in one batch")
        if runs and address == last + 1:
            runs[-1][1].append(value)
        else:
            runs.append((address, [value]))
        last = address
    return runs


def slots_of_valves(valves: Sequence[int]) -> tuple[int, ...]:
    """Sorted distinct slots that hold ``valves``."""
    return tuple(sorted({slot_of_valve(v) for v in valves}))
