#!/usr/bin/env python3
"""A ground station written with pymavlink, to test gecko-bridge's ground-station link
(``[mavlink] gcs_links``) from outside; tests/gcs.rs runs it beside a ``gecko hil`` run.

It binds ``udpin:127.0.0.1:--port`` (the bridge's gcs link is ``udpout:`` to it), decodes
everything the bridge sends and, once it knows the bridge's address, sends every
``--send-period-s``:

* COMMAND_LONG (MAV_CMD_COMPONENT_ARM_DISARM, disarm) and a SET_ACTUATOR_CONTROL_TARGET with
  out-of-range controls, both as a ground station (255, 190) to the autopilot (1, 1);
* frames that pretend to be the vehicle: a HEARTBEAT and a non-finite ATTITUDE_QUATERNION
  as the autopilot (1, 1), a SET_ACTUATOR_CONTROL_TARGET as the bridge (1, 191).

With ``--key-hex`` (64 hex digits: the link's signing key) it checks the signatures of what
it receives (pymavlink refuses frames that do not verify and counts them) and signs the
ground station's own frames (255, 190); the frames that pretend to be the vehicle stay
unsigned.

None of them may reach the autopilot or count as its state (the test checks the bridge's and
the sim-autopilot's counters). It prints ``ready`` once its port is bound. It stops when nothing came for ``--quiet-s`` after the first
frame, or after ``--max-s``, and writes a JSON report to ``--out``: per sender and message
type the count, first and last arrival time; the bridge's HEARTBEAT fields, STATUSTEXTs and
NAMED_VALUE_FLOATs; and how many frames it sent. Exit code 0 when it ran.
"""

import argparse
import json
import math
import os
import socket
import time

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--send-period-s", type=float, default=0.1)
    p.add_argument("--quiet-s", type=float, default=2.0)
    p.add_argument("--max-s", type=float, default=90.0)
    p.add_argument("--key-hex", default=None)
    a = p.parse_args()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", a.port))
    sock.settimeout(0.05)
    # The test starts the bridge once the port is bound.
    print("ready", flush=True)
    rx = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    rx.robust_parsing = True
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    as_autopilot = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    as_bridge = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    if a.key_hex:
        key = bytes.fromhex(a.key_hex)
        rx.signing.secret_key = key
        gcs.signing.secret_key = key
        gcs.signing.link_id = 7
        gcs.signing.sign_outgoing = True

    by_type = {}
    heartbeats = []
    texts = []
    values = []
    sys_status = []
    bridge = None
    sent = {"gcs": 0, "spoofed": 0}
    t0 = time.monotonic()
    last_rx = None
    next_send = 0.0
    while True:
        now = time.monotonic() - t0
        if now > a.max_s or (last_rx is not None and now - last_rx > a.quiet_s):
            break
        try:
            data, addr = sock.recvfrom(4096)
        except socket.timeout:
            data = None
        if data:
            bridge = addr
            last_rx = time.monotonic() - t0
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                key = "%d/%d/%s" % (m.get_srcSystem(), m.get_srcComponent(), m.get_type())
                e = by_type.setdefault(key, {"n": 0, "first_s": last_rx, "last_s": last_rx})
                e["n"] += 1
                e["last_s"] = last_rx
                if m.get_srcComponent() != 191:
                    continue
                t = m.get_type()
                if t == "HEARTBEAT":
                    heartbeats.append({"type": m.type, "autopilot": m.autopilot,
                                       "system_status": m.system_status, "t_s": last_rx})
                elif t == "STATUSTEXT":
                    text = m.text
                    if isinstance(text, bytes):
                        text = text.decode("utf-8", "replace")
                    texts.append({"severity": m.severity, "text": text.rstrip("\x00"),
                                  "t_s": last_rx})
                elif t == "NAMED_VALUE_FLOAT":
                    name = m.name
                    if isinstance(name, bytes):
                        name = name.decode("utf-8", "replace")
                    values.append({"name": name.rstrip("\x00"), "value": m.value,
                                   "time_boot_ms": m.time_boot_ms})
                elif t == "SYS_STATUS":
                    sys_status.append({"errors_count": [m.errors_count1, m.errors_count2,
                                                        m.errors_count3, m.errors_count4],
                                       "voltage_battery": m.voltage_battery})
        # Only while the bridge is there (its frames come every few ms): what is sent can
        # then be compared with what it counted.
        alive = last_rx is not None and now - last_rx < 0.2
        if bridge is not None and alive and now >= next_send:
            next_send = now + a.send_period_s
            if a.key_hex:
                # pymavlink only counts its timestamp up per frame: follow the clock (10 us
                # units since 2015-01-01 UTC), as a ground station does.
                stamp = int((time.time() - 1420070400) * 100000)
                gcs.signing.timestamp = max(gcs.signing.timestamp, stamp)
            frames = [
                (gcs, gcs.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                              0, 0, 0, 0, 0, 0, 0), "gcs"),
                (gcs, gcs.set_actuator_control_target_encode(0, 0, 1, 1,
                                                             [5.0] * 8), "gcs"),
                (as_autopilot, as_autopilot.heartbeat_encode(
                    mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_GENERIC, 0, 0,
                    mav.MAV_STATE_CRITICAL), "spoofed"),
                (as_autopilot, as_autopilot.attitude_quaternion_encode(
                    1, math.nan, 0, 0, 0, 0, 0, 0), "spoofed"),
                (as_bridge, as_bridge.set_actuator_control_target_encode(0, 0, 1, 1,
                                                                         [5.0] * 8), "spoofed"),
            ]
            for sender, msg, kind in frames:
                sock.sendto(msg.pack(sender), bridge)
                sent[kind] += 1

    report = {
        "by_type": by_type,
        "heartbeats": heartbeats,
        "texts": texts,
        "values": values,
        "sys_status": sys_status,
        "sent": sent,
        "signed": bool(a.key_hex),
        "badsig": rx.signing.badsig_count,
        "goodsig": rx.signing.goodsig_count,
        "unsigned": rx.signing.unsigned_count,
        "ran_s": time.monotonic() - t0,
    }
    with open(a.out, "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
