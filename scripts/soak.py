#!/usr/bin/env python3
"""Soak: the SITL in real time and `aeromanip run` (release build, defaults:
250 Hz, .tlogs, companion telemetry) hovering for a while, with a pymavlink
ground station reading everything. Prints the daemon's CPU share and RSS.

    cargo build --release --workspace
    .venv/bin/python scripts/soak.py 600        # seconds (default 300)

AEROMANIP_SOAK_WRAP puts a command in front of the daemon, e.g.
AEROMANIP_SOAK_WRAP="heaptrack -o /tmp/daemon" to see where memory goes
(the CPU figure is then the wrapper's, not the daemon's).
"""

import os
import socket
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(REPO, "target", "release")


def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def main():
    duration = float(sys.argv[1]) if len(sys.argv) > 1 else 300.0
    fcu, gcs = free_port(), free_port()
    d = tempfile.mkdtemp(prefix="aeromanip-soak-")
    sitl = subprocess.Popen([os.path.join(BIN, "aeromanip-sitl"), "run", "--config", "config/sitl.toml",
                             "--fcu-address", f"127.0.0.1:{fcu}", "--servo-link", f"{d}/ssc32", "--out", f"{d}/sitl"],
                            cwd=REPO, stdout=open(f"{d}/sitl.log", "w"), stderr=subprocess.STDOUT)
    end = time.monotonic() + 20
    while not os.path.exists(f"{d}/ssc32"):
        if time.monotonic() > end:
            sys.exit("the SITL did not start")
        time.sleep(0.1)
    wrap = os.environ.get("AEROMANIP_SOAK_WRAP", "").split()
    daemon = subprocess.Popen(wrap + [os.path.join(BIN, "aeromanip"), "run", "--fcu", f"udpin:127.0.0.1:{fcu}",
                               "--gcs", f"udpout:127.0.0.1:{gcs}", "--servo-port", f"{d}/ssc32",
                               "--log-dir", f"{d}/daemon", "--state-dir", f"{d}/state"],
                              cwd=REPO, stdout=open(f"{d}/daemon.log", "w"), stderr=subprocess.STDOUT)
    try:
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, source_component=190)
        if c.recv_match(type="HEARTBEAT", blocking=True, timeout=20) is None:
            sys.exit("no heartbeat from the daemon")
        end = time.monotonic() + 30
        while time.monotonic() < end:
            c.mav.command_long_send(1, 191, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            if m is not None and m.command == mavutil.mavlink.MAV_CMD_NAV_TAKEOFF and m.result == mavutil.mavlink.MAV_RESULT_IN_PROGRESS:
                break
        else:
            sys.exit("take-off not accepted")
        tick = os.sysconf("SC_CLK_TCK")
        page = os.sysconf("SC_PAGE_SIZE")
        t0 = time.monotonic()
        samples = []
        while time.monotonic() - t0 < duration:
            st = open(f"/proc/{daemon.pid}/stat").read().rsplit(")", 1)[1].split()
            cpu = (int(st[11]) + int(st[12])) / tick
            rss = int(open(f"/proc/{daemon.pid}/statm").read().split()[1]) * page / 1e6
            samples.append((time.monotonic() - t0, cpu, rss))
            end = time.monotonic() + 10
            while time.monotonic() < end:
                c.recv_match(blocking=True, timeout=0.5)
                c.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        t, cpu, rss = samples[-1]
        k = min(3, len(samples) - 2)
        t30, cpu30, rss30 = samples[k]
        print(f"soak {t:.0f} s: daemon CPU {(cpu - cpu30) / (t - t30) * 100:.1f} % of a core after {t30:.0f} s; "
              f"RSS {samples[0][2]:.2f} MB at start, {rss30:.2f} at {t30:.0f} s, {rss:.2f} at {t:.0f} s, "
              f"max {max(s[2] for s in samples):.2f}; run directory {d}")
    finally:
        daemon.terminate()
        daemon.wait(10)
        sitl.terminate()
        sitl.wait(10)


if __name__ == "__main__":
    main()
