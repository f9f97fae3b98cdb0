"""Control laws in the virtual input ``u = B^-1 tau_q``: DOSMC (12)-(16) and the two baselines
GC-PID and ISMC, with the shared saturation round trip in :mod:`.common`.

Every law: ``Law(gains, saturate, ...)``, ``law.initial_state(n)``, ``law.step(state, *, dt, q,
qd, reference, terms, d_hat=None) -> (ControlOutput, new_state)``, ``law.with_gains(gains)``;
gains from ``<Law>Gains.from_mapping(mapping, n)``, parameter descriptions in ``PARAMS``.
"""
from .common import ControlOutput, Reference, saturate_command, sgn, sig
from .dosmc import Dosmc, DosmcGains, DosmcState, sliding_surface
from .gc_pid import GcPid, GcPidGains, GcPidState
from .ismc import Ismc, IsmcGains, IsmcState

__all__ = [
    "ControlOutput", "Reference", "saturate_command", "sgn", "sig",
    "Dosmc", "DosmcGains", "DosmcState", "sliding_surface",
    "GcPid", "GcPidGains", "GcPidState",
    "Ismc", "IsmcGains", "IsmcState",
]
