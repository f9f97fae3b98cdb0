"""One-shot vent of a VTEM: every setpoint 0, wait for the chambers to exhaust, regulation off.

    python -m soft_dosmc_ros.drivers.vtem.vent --host HOST [--port 502] [--params-file FILE]
                                               [--convention offset|literal] [--device-id N]
                                               [--exhaust-s S] [--timeout S] [--attempts N]

What ``scripts/run_hardware.sh`` runs when ``vtem_driver_node`` is gone without its own
switch-off (SIGKILL, a crash): nothing else writes to the terminal then, and a VTEM keeps the
setpoints it last received, so the chambers would stay pressurised. Writes 0 to all 16 valves
and switches all 8 slots off (harmless on unused ones), so it needs no valve map. The address
convention, device id and exhaust time come from ``vtem_driver_node``'s ``vtem.*`` section of
``--params-file`` (the scenario the driver ran with), command-line options override them.
Retries the connection ``--attempts`` times (default 5, 0.2 s apart: a terminal that was
paused answers late). Exit status 0 when the vent was written, 1 when it could not be (the
message says why: the operator must then exhaust the chambers by hand), 2 for a usage error.
"""
from __future__ import annotations

import argparse
import sys
import time

import yaml

from . import registers as R
from .errors import VtemError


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


def vent(host: str, port: int, *, convention: str = "offset", device_id: int = 1,
         exhaust_s: float = 1.0, timeout: float = 0.5, attempts: int = 5) -> None:
    """Write the vent; raises :class:`VtemError` when it could not be written."""
    from .client import VtemClient

    if convention not in R.CONVENTIONS:
        raise ValueError(f"convention: expected one of {sorted(R.CONVENTIONS)}, got "
                         f"{convention!r}")
    client = VtemClient(host, port, device_id=device_id, timeout=timeout,
                        convention=R.CONVENTIONS[convention])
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
    args = parser.parse_args(argv)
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
    try:
        vent(args.host, args.port, convention=settings["address_convention"],
             device_id=int(settings["device_id"]), exhaust_s=float(settings["exhaust_s"]),
             timeout=args.timeout, attempts=args.attempts)
    except ValueError as error:
        print(f"vent: {error}", file=sys.stderr)
        return 2
    except VtemError as error:
        print(f"vent FAILED: {error}; exhaust the chambers by hand", file=sys.stderr)
        return 1
    print(f"VTEM at {args.host}:{args.port}: all setpoints 0, exhausted "
          f"{settings['exhaust_s']} s, regulation off")
    return 0


if __name__ == "__main__":
    sys.exit(main())
