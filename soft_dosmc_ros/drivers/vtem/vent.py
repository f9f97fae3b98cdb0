"""Vent of a VTEM: every setpoint 0, wait for the chambers to exhaust, regulation off.

    python -m soft_dosmc_ros.drivers.vtem.vent --host HOST [--port 502] [--params-file FILE]
                                               [--convention offset|literal] [--device-id N]
                                               [--exhaust-s S] [--timeout S] [--attempts N]
                                               [--driver-log FILE [--watch-pid PID [--grace-s S]]]

What ``scripts/run_hardware.sh`` writes when ``vtem_driver_node`` is gone without its own
switch-off (SIGKILL, a crash): nothing else writes to the terminal then, and a VTEM keeps the
setpoints it last received, so the chambers would stay pressurised. Writes 0 to all 16 valves
and switches all 8 slots off (harmless on unused ones), so it needs no valve map. The address
convention, device id and exhaust time come from ``vtem_driver_node``'s ``vtem.*`` section of
``--params-file`` (the scenario the driver ran with), command-line options override them.
Retries the connection ``--attempts`` times (default 5, 0.2 s apart: a terminal that was
paused answers late).

``--driver-log FILE``: write nothing when the driver's log shows its own switch-off
(:func:`switched_off`, the one test of it: the script asks it through this option).

``--watch-pid PID`` (with ``--driver-log``) makes it the *vent sentinel* the script starts
once the driver is READY: imports done and settings read, it prints ``READY``, waits for the
driver's exit (``sentinel.DriverWatch``: a pidfd, no polling; never connecting while the
driver lives), then decides and vents at once. It ends with the script (``SDR_PARENT_PID``),
after giving a driver that got its stop signal too ``--grace-s`` (default ``exhaust_s`` +
10 s) to switch off by itself. Stopped alone (SIGINT/SIGTERM/SIGHUP while the script and the
driver live) it writes nothing and exits 128 + the signal without a verdict: the script then
stops the graph, and its fallback decides once the driver has stopped.

The last line is the verdict, one of (``run_hardware.sh`` reads them by these words)::

    vent written: VTEM at HOST:PORT: all setpoints 0, exhausted S s, regulation off
    vent not needed: vtem_driver_node switched the VTEM off itself (FILE)
    vent FAILED: ...; exhaust the chambers by hand

Exit status 0 for the first two, 1 when the vent could not be written (the operator must then
exhaust the chambers by hand), 2 for a usage error, 128 + N when stopped alone by signal N.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time

import yaml

from . import registers as R
from .errors import VtemError
from .sentinel import StoppedWhileDriverRuns

#: vtem_driver_node's log line after its switch-off sequence was written
#: ("VTEM at HOST:PORT: setpoints 0, exhausted S s, regulation off")
SWITCH_OFF_LINE = re.compile(r"VTEM at \S+: setpoints 0, exhausted \S+ s, regulation off")

#: the script's environment variable naming the process whose death ends this one (lib.sh)
PARENT_ENV = "SDR_PARENT_PID"
#: the sentinel's wait for a driver that got its stop signal too, beyond ``exhaust_s``, s
GRACE_MARGIN_S = 10.0


def switched_off(driver_log: str) -> bool:
    """Whether ``vtem_driver_node``'s log shows its own switch-off (an unreadable log does
    not: then the vent is written)."""
    try:
        with open(driver_log, encoding="utf-8", errors="replace") as handle:
            return SWITCH_OFF_LINE.search(handle.read()) is not None
    except OSError:
        return False


def driver_settings(path: str) -> dict:
    """``vtem.address_convention``, ``device_id`` and ``exhaust_s`` of the driver's section
    (or ``/**``) of a ROS 2 parameter file; missing ones are left out."""
    with open(path, encoding="utf-8") as handle:
        document = yaml.safe_load(handle) or {}
    found: dict = {}
    for section in ("/**", "vtem_driver_node"):
        vtem = ((document.get(section) or {}).get("ros__parameters") or {}).get("vtem") or {}
        found.update({k: vtem[k] for k in ("address_convention", "device_id", "exhaust_s")
                      if k in vtem})
    return found


def _convention(name: str) -> R.AddressConvention:
    if name not in R.CONVENTIONS:
        raise ValueError(f"convention: expected one of {sorted(R.CONVENTIONS)}, got {name!r}")
    return R.CONVENTIONS[name]


def vent(host: str, port: int, *, convention: str = "offset", device_id: int = 1,
         exhaust_s: float = 1.0, timeout: float = 0.5, attempts: int = 5) -> None:
    """Write the vent; raises :class:`VtemError` when it could not be written."""
    from .client import VtemClient

    client = VtemClient(host, port, device_id=device_id, timeout=timeout,
                        convention=_convention(convention))
    last: Exception | None = None
    for attempt in range(max(1, attempts)):
        try:
            client.connect()
            client.switch_off(exhaust_s)
            return
        except VtemError as error:
            last = error
            client.close()
            time.sleep(0.2)
        finally:
            if client.connected:
                client.close()
    raise VtemError(f"VTEM at {host}:{port}: vent not written after {attempts} attempt(s): "
                    f"{last}")


def _watch(args, settings: dict):
    """The sentinel's set-up, all before the death: the client made once (pymodbus imported,
    the settings checked), the driver held (``sentinel.DriverWatch``), the script followed;
    prints READY."""
    from ...processes import end_with_parent
    from .client import VtemClient
    from .sentinel import DriverWatch

    VtemClient(args.host, args.port, device_id=settings["device_id"], timeout=args.timeout,
               convention=_convention(settings["address_convention"])).close()
    parent = os.environ.get(PARENT_ENV, "")
    follows = end_with_parent(int(parent)) if parent.isdigit() else False
    watch = DriverWatch(args.watch_pid, parent_pid=int(parent) if follows else None)
    print(f"READY vtem_sentinel: watching vtem_driver_node pid {args.watch_pid} "
          f"({watch.method}{', its process group' if watch.leads_group else ''}); at its exit, "
          f"unless {args.driver_log} shows its switch-off, vents {args.host}:{args.port}"
          f"{'; ends with the script' if follows else ''}", flush=True)
    return watch


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--host", required=True)
    parser.add_argument("--port", type=int, default=502)
    parser.add_argument("--params-file", default=None)
    parser.add_argument("--convention", default=None, choices=sorted(R.CONVENTIONS))
    parser.add_argument("--device-id", type=int, default=None)
    parser.add_argument("--exhaust-s", type=float, default=None)
    parser.add_argument("--timeout", type=float, default=0.5)
    parser.add_argument("--attempts", type=int, default=5)
    parser.add_argument("--driver-log", default=None,
                        help="vtem_driver_node's log: nothing is written if it shows the "
                             "driver's own switch-off")
    parser.add_argument("--watch-pid", type=int, default=None,
                        help="sentinel: first wait for this process (vtem_driver_node) to exit")
    parser.add_argument("--grace-s", type=float, default=None,
                        help="sentinel: after SIGINT/SIGTERM/SIGHUP, the driver's time to stop "
                             "by itself before it is SIGKILLed (default exhaust_s + 10 s)")
    args = parser.parse_args(argv)
    if args.watch_pid is not None and not args.driver_log:
        parser.error("--watch-pid needs --driver-log (the sentinel vents only if the driver "
                     "did not switch off)")
    settings = {"address_convention": "offset", "device_id": 1, "exhaust_s": 1.0}
    if args.params_file:
        try:
            settings.update(driver_settings(args.params_file))
        except (OSError, yaml.YAMLError) as error:
            print(f"vent: --params-file {args.params_file}: {error}", file=sys.stderr)
            return 2
    for key, value in (("address_convention", args.convention), ("device_id", args.device_id),
                       ("exhaust_s", args.exhaust_s)):
        if value is not None:
            settings[key] = value
    try:   # every setting checked before a sentinel waits, not after the death
        settings["device_id"] = device_id = int(settings["device_id"])
        exhaust_s = float(settings["exhaust_s"])
        if not 0.0 <= exhaust_s < math.inf:
            raise ValueError(f"exhaust_s: expected a non-negative float, got {exhaust_s}")
        grace_s = exhaust_s + GRACE_MARGIN_S if args.grace_s is None else args.grace_s
        if not 0.0 <= grace_s < math.inf:
            raise ValueError(f"--grace-s: expected a non-negative float, got {grace_s}")
        watch = None if args.watch_pid is None else _watch(args, settings)
    except ValueError as error:
        print(f"vent: {error}", file=sys.stderr)
        return 2
    try:
        if watch is not None:
            try:
                note = watch.wait(grace_s)
            except StoppedWhileDriverRuns as stopped:
                # no verdict line: the script's fallback then decides after the driver's stop
                print(f"{stopped}: stopped while vtem_driver_node (pid {args.watch_pid}) runs "
                      f"and the script lives: not watching any more, nothing written",
                      flush=True)
                return 128 + stopped.signum
            print(f"vtem_driver_node (pid {args.watch_pid}) "
                  f"{'exited' if note is None else note}", flush=True)
        if args.driver_log and switched_off(args.driver_log):
            print(f"vent not needed: vtem_driver_node switched the VTEM off itself "
                  f"({args.driver_log})")
            return 0
        vent(args.host, args.port, convention=settings["address_convention"],
             device_id=device_id, exhaust_s=exhaust_s, timeout=args.timeout,
             attempts=args.attempts)
    except ValueError as error:
        print(f"vent: {error}", file=sys.stderr)
        return 2
    except VtemError as error:
        print(f"vent FAILED: {error}; exhaust the chambers by hand", file=sys.stderr)
        return 1
    finally:
        if watch is not None:      # a stop signal while venting changed nothing
            watch.close()
    print(f"vent written: VTEM at {args.host}:{args.port}: all setpoints 0, exhausted "
          f"{exhaust_s} s, regulation off")
    return 0


if __name__ == "__main__":
    sys.exit(main())
