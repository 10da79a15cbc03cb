#!/usr/bin/env python3
"""A MAVLink 2 autopilot written with pymavlink, to test gecko-bridge against an
implementation that is not gecko's (tests/mavlink_interop.rs runs it).

The peer plays the autopilot on UDP: the bridge binds ``udpin:HOST:PORT`` and this script
sends to it (``udpout``), then reads the bridge's answers from the same socket.

What it does, until ``--duration`` seconds have passed:

* sends HEARTBEAT as (``--system-id``, ``--component-id``) = (1, 1) at ``--heartbeat-hz``,
  the first one before anything else, so that the bridge declares the link up;
* sends one ATTITUDE_QUATERNION (#31) + LOCAL_POSITION_NED (#32) pair per state period:
  pair k carries wall state ``states[k % len(states)]`` of the ``--states`` JSON file, with
  ``time_boot_ms = --time-origin-ms + k * --state-period-ms`` in both messages;
* decodes everything the bridge sends; every SET_ACTUATOR_CONTROL_TARGET (#139) is written
  to the ``--out`` JSON file with its time_usec, controls, group, targets, sender and
  whether its signature verified; every SET_ATTITUDE_TARGET (#82) likewise, with its
  time_boot_ms, type_mask, q, body rates (rad/s, FRD) and thrust;
* answers every TIMESYNC request (tc1 == 0) with its own clock (CLOCK_MONOTONIC, ns).

Signing: with ``--key-file`` or ``--key-hex`` (32 bytes; a file holds 32 raw bytes or 64 hex
digits, like the bridge's ``signing_key_file``) every outgoing frame is signed and every
incoming signature is checked with that key. Frames whose signature does not verify are
counted (pymavlink's ``MAVLink.signing.badsig_count``) and still decoded, so that the report
can tell what they carried; each frame's verdict is in the report. Without a key nothing is
signed and signatures are not checked.

The wall-to-MAVLink maps are computed here from the conventions documented at the top of
bridge/src/frames.rs, independently of gecko's Rust code:

* wall frame in local NED, psi = ``--azimuth-deg``: e1 = (-sin psi, cos psi, 0),
  e2 = (cos psi, sin psi, 0), e3 = (0, 0, -1); the wall point (y, z) is y e2 + z e3;
* attitude: R = Rx(beta) Ry(gamma) maps gecko's body axes to the wall; FRD = (b3, b2, -b1),
  so the quaternion of ATTITUDE_QUATERNION is that of R_ned_frd = A R F with A = [e1 e2 e3]
  and F = [b3 b2 -b1] (columns in body axes);
* body rate omega = beta' (cos gamma, 0, sin gamma) + gamma' (0, 1, 0) in gecko's body
  axes; in FRD that is (omega3, omega2, -omega1).

pymavlink's bundled ``common`` dialect may be generated from an older copy of the message
definitions than the Rust crate's (e.g. TIMESYNC without target_system/target_component).
With ``--mavlink-xml PATH`` the dialect is generated with pymavlink's mavgen from that
common.xml into a temporary directory, removed once loaded; without it the
bundled ``pymavlink.dialects.v20.common`` is used.

Everything it sends is a function of its arguments and the states file (the clock only
decides when); the report is written once, at the end. Exit code 0 when it ran, 2 on bad
arguments.
"""

import argparse
import importlib.util
import hashlib
import json
import math
import os
import select
import shutil
import socket
import sys
import tempfile
import time

os.environ["MAVLINK20"] = "1"

STATE_FIELDS = ("y", "z", "y_dot", "z_dot", "beta", "gamma", "beta_dot", "gamma_dot")


# --- frames (bridge/src/frames.rs conventions, computed independently) ----------------------


def mat_mul(a, b):
    """3x3 matrix product."""
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def mat_vec(a, v):
    """3x3 matrix times a 3-vector."""
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def wall_in_ned(psi):
    """A = [e1 e2 e3]: the wall axes as columns, in NED."""
    s, c = math.sin(psi), math.cos(psi)
    e1, e2, e3 = (-s, c, 0.0), (c, s, 0.0), (0.0, 0.0, -1.0)
    return [[e1[i], e2[i], e3[i]] for i in range(3)]


def rx_ry(beta, gamma):
    """R = Rx(beta) Ry(gamma)."""
    cb, sb = math.cos(beta), math.sin(beta)
    cg, sg = math.cos(gamma), math.sin(gamma)
    rx = [[1.0, 0.0, 0.0], [0.0, cb, -sb], [0.0, sb, cb]]
    ry = [[cg, 0.0, sg], [0.0, 1.0, 0.0], [-sg, 0.0, cg]]
    return mat_mul(rx, ry)


# F: columns forward = b3, right = b2, down = -b1, in gecko's body axes.
FRD_IN_BODY = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]


def quaternion(r):
    """The unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = r[0][0] + r[1][1] + r[2][2]
    if t > 0.0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    n = math.sqrt(sum(v * v for v in q))
    q = tuple(v / n for v in q)
    return q if q[0] >= 0.0 else tuple(-v for v in q)


def to_ned(x, psi):
    """A wall state (dict of STATE_FIELDS) as (position NED, velocity NED, q FRD->NED, FRD rates)."""
    a = wall_in_ned(psi)
    pos = mat_vec(a, [0.0, x["y"], x["z"]])
    vel = mat_vec(a, [0.0, x["y_dot"], x["z_dot"]])
    r_ned_frd = mat_mul(mat_mul(a, rx_ry(x["beta"], x["gamma"])), FRD_IN_BODY)
    q = quaternion(r_ned_frd)
    cg, sg = math.cos(x["gamma"]), math.sin(x["gamma"])
    omega = [x["beta_dot"] * cg, x["gamma_dot"], x["beta_dot"] * sg]
    rates = [omega[2], omega[1], -omega[0]]
    return pos, vel, q, rates


# --- pymavlink -----------------------------------------------------------------------------


def load_dialect(xml):
    """The MAVLink 2 common dialect: generated from `xml` with mavgen, or pymavlink's own."""
    if not xml:
        from pymavlink.dialects.v20 import common

        return common, "bundled:" + common.__file__
    from pymavlink.generator import mavgen

    out_dir = tempfile.mkdtemp(prefix="gecko-pymavlink-")
    out = os.path.join(out_dir, "gecko_common")
    opts = mavgen.Opts(out, wire_protocol="2.0", language="Python3", validate=False)
    stdout = sys.stdout
    sys.stdout = sys.stderr  # mavgen prints its progress; keep stdout for the summary
    try:
        ok = mavgen.mavgen(opts, [xml])
    finally:
        sys.stdout = stdout
    if not ok:
        raise SystemExit("mavgen failed on %s" % xml)
    try:
        spec = importlib.util.spec_from_file_location("gecko_common", out + ".py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)  # loaded: the generated file is not needed
    return module, "generated:" + xml


def read_key(args):
    """The 32-byte signing key of --key-hex or --key-file, or None."""
    if args.key_hex:
        raw = bytes.fromhex(args.key_hex)
    elif args.key_file:
        with open(args.key_file, "rb") as f:
            raw = f.read()
        if len(raw) != 32:
            raw = bytes.fromhex(raw.decode("ascii").strip())
    else:
        return None
    if len(raw) != 32:
        raise SystemExit("signing key: %d bytes, expected 32" % len(raw))
    return raw


class UdpOut:
    """The file pymavlink writes frames to: one datagram per frame, to the bridge."""

    def __init__(self, sock, addr):
        self.sock = sock
        self.addr = addr
        self.refused = 0

    def write(self, buf):
        try:
            self.sock.sendto(buf, self.addr)
        except ConnectionRefusedError:
            # Nobody bound there (yet): a lost datagram, as on a real link.
            self.refused += 1


def main():
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="See the module docstring (head of this file) for the frame conventions.",
    )
    p.add_argument("--host", default="127.0.0.1", help="the bridge's address (default 127.0.0.1)")
    p.add_argument("--port", type=int, required=True, help="the bridge's udpin port")
    p.add_argument("--states", required=True, help="JSON list of wall states {y, z, y_dot, ...}")
    p.add_argument("--out", required=True, help="JSON report written at the end")
    p.add_argument("--duration", type=float, default=4.0, help="seconds to run (default 4)")
    p.add_argument("--azimuth-deg", type=float, default=90.0,
                   help="mavlink.wall_azimuth_deg of the bridge's config (default 90)")
    p.add_argument("--system-id", type=int, default=1)
    p.add_argument("--component-id", type=int, default=1)
    p.add_argument("--heartbeat-hz", type=float, default=4.0, help="HEARTBEAT rate (default 4)")
    p.add_argument("--state-period-ms", type=int, default=5,
                   help="time_boot_ms step and send period of the state pairs (default 5)")
    p.add_argument("--time-origin-ms", type=int, default=1000,
                   help="time_boot_ms of the first state pair (default 1000)")
    p.add_argument("--state-delay", type=float, default=0.2,
                   help="seconds between the first HEARTBEAT and the first state (default 0.2)")
    key = p.add_mutually_exclusive_group()
    key.add_argument("--key-file", help="signing key: 32 raw bytes or 64 hex digits")
    key.add_argument("--key-hex", help="signing key as 64 hex digits")
    p.add_argument("--link-id", type=int, default=7, help="link id of our signatures (default 7)")
    p.add_argument("--also-check-key-hex",
                   help="also check every received signature against this other key (64 hex "
                        "digits), by hand: sha256(key + frame without its signature)[:6]")
    p.add_argument("--mavlink-xml",
                   help="generate the dialect from this common.xml (the Rust crate's copy)")
    args = p.parse_args()
    if args.state_period_ms <= 0 or args.duration <= 0 or args.heartbeat_hz <= 0:
        p.error("--state-period-ms, --duration and --heartbeat-hz must be positive")

    with open(args.states) as f:
        states = json.load(f)
    if not states or any(set(STATE_FIELDS) - set(s) for s in states):
        p.error("--states must be a non-empty list of objects with %s" % ", ".join(STATE_FIELDS))
    psi = math.radians(args.azimuth_deg)

    mavlink, dialect = load_dialect(args.mavlink_xml)
    secret = read_key(args)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("0.0.0.0", 0))
    sock.setblocking(False)
    out = UdpOut(sock, (args.host, args.port))
    mav = mavlink.MAVLink(out, srcSystem=args.system_id, srcComponent=args.component_id)
    mav.robust_parsing = True  # bad frames become MAVLink_bad_data, not exceptions
    if secret is not None:
        mav.signing.secret_key = secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = args.link_id
        # 10 us units since 2015-01-01, as mavutil.setup_signing starts it.
        mav.signing.timestamp = int((time.time() - 1420070400) * 100 * 1000)
        # Accept what does not verify, so that its content is still reported; the verdict
        # of each frame is kept (badsig_count counts the failures).
        mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    actuator = []
    attitude_target = []
    timesync_requests = []
    received = {}
    bad_data = []
    sig = {"good": 0, "bad": 0, "unsigned": 0}
    other_key = bytes.fromhex(args.also_check_key_hex) if args.also_check_key_hex else None
    other = {"good": 0, "bad": 0}
    sent = {"heartbeat": 0, "state_pairs": 0, "timesync_answers": 0, "frames": 0}

    def send(msg):
        mav.send(msg)
        sent["frames"] += 1

    def on_message(m):
        kind = m.get_type()
        if kind == "BAD_DATA":
            received["BAD_DATA"] = received.get("BAD_DATA", 0) + 1
            if len(bad_data) < 20:
                bad_data.append(str(getattr(m, "reason", m)))
            return
        received[kind] = received.get(kind, 0) + 1
        h = m.get_header()
        signed = bool(h.incompat_flags & 1)
        if secret is None:
            verified = None
        elif not signed:
            verified = False
            sig["unsigned"] += 1
        else:
            verified = bool(m.get_signed())
            sig["good" if verified else "bad"] += 1
        if other_key is not None and signed:
            buf = bytes(m.get_msgbuf())
            mine = hashlib.sha256(other_key + buf[:-6]).digest()[:6]
            other["good" if mine == buf[-6:] else "bad"] += 1
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            actuator.append({
                "time_usec": m.time_usec,
                "controls": list(m.controls),
                "group_mlx": m.group_mlx,
                "target_system": m.target_system,
                "target_component": m.target_component,
                "src_system": h.srcSystem,
                "src_component": h.srcComponent,
                "seq": h.seq,
                "signed": signed,
                "verified": verified,
            })
        elif kind == "SET_ATTITUDE_TARGET":
            attitude_target.append({
                "time_boot_ms": m.time_boot_ms,
                "type_mask": m.type_mask,
                "q": list(m.q),
                "body_rates": [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate],
                "thrust": m.thrust,
                "thrust_body": list(getattr(m, "thrust_body", [0.0, 0.0, 0.0])),
                "target_system": m.target_system,
                "target_component": m.target_component,
                "src_system": h.srcSystem,
                "src_component": h.srcComponent,
                "signed": signed,
                "verified": verified,
            })
        elif kind == "TIMESYNC" and m.tc1 == 0:
            timesync_requests.append({
                "ts1": m.ts1,
                "target_system": getattr(m, "target_system", None),
                "target_component": getattr(m, "target_component", None),
                "src_system": h.srcSystem,
                "src_component": h.srcComponent,
                "verified": verified,
            })
            fields = dict(tc1=time.monotonic_ns(), ts1=m.ts1)
            if "target_system" in m.fieldnames:
                fields.update(target_system=h.srcSystem, target_component=h.srcComponent)
            send(mav.timesync_encode(**fields))
            sent["timesync_answers"] += 1

    def heartbeat():
        send(mav.heartbeat_encode(
            mavlink.MAV_TYPE_GENERIC,
            mavlink.MAV_AUTOPILOT_GENERIC,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        ))
        sent["heartbeat"] += 1

    def state_pair(k):
        x = states[k % len(states)]
        t = args.time_origin_ms + k * args.state_period_ms
        pos, vel, q, rates = to_ned(x, psi)
        send(mav.attitude_quaternion_encode(t, q[0], q[1], q[2], q[3], rates[0], rates[1], rates[2],
                                            [0.0, 0.0, 0.0, 0.0]))
        send(mav.local_position_ned_encode(t, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2]))
        sent["state_pairs"] += 1

    start = time.monotonic()
    end = start + args.duration
    hb_period = 1.0 / args.heartbeat_hz
    state_period = args.state_period_ms * 1e-3
    next_hb = start
    first_state = start + args.state_delay
    k = 0
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if now >= next_hb:
            heartbeat()
            next_hb += hb_period
        # State pair k is due at first_state + k * period; a late peer catches up (the
        # pairs and their time_boot_ms do not depend on when they go out).
        while now >= first_state + k * state_period and first_state + k * state_period < end:
            state_pair(k)
            k += 1
        wake = min(next_hb, first_state + k * state_period, end)
        ready, _, _ = select.select([sock], [], [], max(0.0, wake - time.monotonic()))
        if ready:
            while True:
                try:
                    data, _addr = sock.recvfrom(4096)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:
                    continue
                m = mav.parse_char(data)
                while m is not None:
                    on_message(m)
                    m = mav.parse_char(b"")

    report = {
        "dialect": dialect,
        "azimuth_deg": args.azimuth_deg,
        "time_origin_ms": args.time_origin_ms,
        "state_period_ms": args.state_period_ms,
        "states_in_file": len(states),
        "sent": sent,
        "send_refused": out.refused,
        "received": received,
        "bad_data": bad_data,
        "signing": None if secret is None else {
            "sign_outgoing": True,
            "link_id": args.link_id,
            "good": sig["good"],
            "bad": sig["bad"],
            "unsigned": sig["unsigned"],
            "pymavlink_goodsig_count": mav.signing.goodsig_count,
            "other_key": None if other_key is None else other,
            "pymavlink_badsig_count": mav.signing.badsig_count,
            "pymavlink_sig_count": mav.signing.sig_count,
        },
        "actuator": actuator,
        "attitude_target": attitude_target,
        "timesync_requests": timesync_requests,
    }
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(report, f)
    os.replace(tmp, args.out)
    print(json.dumps({k: report[k] for k in ("dialect", "sent", "received", "signing")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
