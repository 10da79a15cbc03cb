#!/usr/bin/env python3
"""MAVSDK as a ground station on the sim-autopilot's ground-station stream.

MAVSDK (``pip install mavsdk``, the native binding since v4; its C++ core is the same
MAVSDK that MAVSDK-Python's mavsdk_server ran) listens on ``--port`` (the sim-autopilot
sends there: ``mavlink.autopilot_gcs_link = "udpout:127.0.0.1:PORT"``), waits for the
autopilot, and prints one JSON object: the autopilot type MAVSDK saw, its flight mode and
armed state, its version (AUTOPILOT_VERSION, ``info.get_version``), its parameters
(``param.get_all_params``) and, with ``--arm``, the result of ``action.arm()`` and the
armed state after it.

Exit codes: 0 done (the JSON says what worked), 2 no autopilot within ``--timeout``.
"""

import argparse
import json
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action, ActionError
from mavsdk.plugins.info import Info, InfoError
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True, help="UDP port to listen on")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for the autopilot")
    p.add_argument("--arm", action="store_true", help="arm with action.arm()")
    p.add_argument("--wait-mode", help="wait (up to --timeout) for this flight mode and armed")
    args = p.parse_args()

    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    out = {"mavsdk_version": mavsdk.version()}
    out["connection"] = str(mavsdk.add_any_connection(f"udpin://127.0.0.1:{args.port}"))
    system = mavsdk.first_autopilot(args.timeout)
    if system is None:
        out["error"] = "no autopilot"
        print(json.dumps(out))
        return 2
    out["autopilot_type"] = system.autopilot_type().name
    out["vehicle_type"] = system.vehicle_type().name
    telemetry = Telemetry(system)
    # The first heartbeats carry the mode and arming; give them a moment to be read.
    time.sleep(1.5)
    if args.wait_mode:
        until = time.monotonic() + args.timeout
        while time.monotonic() < until and not (
            telemetry.flight_mode().name == args.wait_mode and telemetry.armed()
        ):
            time.sleep(0.1)
    out["flight_mode"] = telemetry.flight_mode().name
    out["armed"] = bool(telemetry.armed())
    info = Info(system)
    try:
        v = info.get_version()
        out["version"] = [v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch]
    except InfoError as e:
        out["version_error"] = str(e)
    params = Param(system).get_all_params()
    out["float_params"] = {q.name: q.value for q in params.float_params}
    out["int_params"] = {q.name: q.value for q in params.int_params}
    if args.arm:
        try:
            Action(system).arm()
            out["arm"] = "ok"
        except ActionError as e:
            out["arm"] = str(e)
        time.sleep(1.5)
        out["armed_after"] = bool(telemetry.armed())
    print(json.dumps(out))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
