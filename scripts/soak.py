#!/usr/bin/env python3
"""Soak: the SITL in real time and `aeromanip run` (defaults: 250 Hz,
.tlogs, companion telemetry) hovering for a while, with ground stations
reading everything. Prints the daemon's CPU share, its RSS and the .tlogs'
size; with --faults, the FCU link loses 5 % of its datagrams with 5-15 ms of
latency (both ways) and the servo line goes silent for 3 s every
--servo-drop-every seconds.

    cargo build --release --workspace
    .venv/bin/python scripts/soak.py 1800 --rate-hz 1000 --gcs 5 --faults   # issue 13's soak
    .venv/bin/python scripts/soak.py 600                        # fault-free, one station

It fails (exit 1, saying why) on a FAILSAFE or a state other than HOVERING
once hovering, RSS growth over 5 % after the first quarter (at least 30 s),
a ground station's heartbeat gap over 3 s, or a link's .tlogs over their
bound (--tlog-max-mb, --tlog-keep-mb: one file being written on top).
--json writes the figures.

AEROMANIP_SOAK_WRAP puts a command in front of the daemon, e.g.
AEROMANIP_SOAK_WRAP="heaptrack -o /tmp/daemon" to see where memory goes
(the CPU figure is then the wrapper's, not the daemon's).
"""

import argparse
import json
import os
import pathlib
import re
import socket
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parent.parent
M = mavutil.mavlink
SERVO_DROP = 3.0  # s the servo line is silent each time


def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def sitl_config(d, a, takeoff_by):
    text = (REPO / "config" / "sitl.toml").read_text()
    if a.faults:
        text += "\n[faults.link]\nloss = 0.05\nlatency_ms = 5.0\njitter_ms = 10.0\nseed = 13\n"
        t = takeoff_by + a.servo_drop_every
        while t + SERVO_DROP < takeoff_by + a.duration:
            text += f'\n[[faults.servo]]\nkind = "silent"\nat = {t}\nduration = {SERVO_DROP}\n'
            t += a.servo_drop_every
    path = d / "sitl.toml"
    path.write_text(text)
    return path


def vehicle_config(d, a):
    text = (REPO / "config" / "pelican.toml").read_text()
    # Its files' paths are relative to it: made absolute for the copy.
    text = re.sub(r'"((?:gains|trajectories)/[^"]+)"', lambda m: f'"{REPO / "config" / m.group(1)}"', text)
    edits = (("tlog_max_mb", a.tlog_max_mb), ("tlog_keep_mb", a.tlog_keep_mb),
             ("rate_hz", a.rate_hz), ("telemetry_hz", a.rate_hz))
    for key, value in edits:
        text, n = re.subn(rf"(?m)^{key} = [0-9.]+", f"{key} = {value}", text)
        assert n == 1, f"config/pelican.toml: no single {key}"
    path = d / "vehicle.toml"
    path.write_text(text)
    return path


def tlog_sizes(d):
    """MB of .tlogs per link (file stem without its index)."""
    out = {}
    for f in (d / "daemon").glob("*.tlog"):
        link = f.stem.rsplit("-", 1)[0]
        out[link] = out.get(link, 0.0) + f.stat().st_size / 1e6
    return out


def proc_sample(pid, t0):
    st = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    cpu = (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")
    rss = int(open(f"/proc/{pid}/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    return time.monotonic() - t0, cpu, rss


def take_off(c, stations):
    end = time.monotonic() + 40
    while time.monotonic() < end:
        for s in stations:
            s.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.mav.command_long_send(1, 191, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if m is not None and m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_IN_PROGRESS:
            break
        time.sleep(0.5)  # refused until the FCU is heard: ask again, not in a burst
    else:
        sys.exit("take-off not accepted")
    end = time.monotonic() + 60
    while time.monotonic() < end:
        for s in stations:
            s.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == M.MAV_CMD_NAV_TAKEOFF and m.result != M.MAV_RESULT_IN_PROGRESS:
            if m.result != M.MAV_RESULT_ACCEPTED:
                sys.exit(f"take-off ended with {m.result}")
            return
    sys.exit("not hovering 60 s after the take-off began")


def soak(a, d, daemon, stations):
    """Hover for the duration, every station read; returns (samples, problems, per-station stats)."""
    for s in stations:  # what came during the take-off
        while s.recv_match(blocking=False) is not None:
            pass
    t0 = time.monotonic()
    samples, problems = [proc_sample(daemon.pid, t0)], []
    last_hb = [time.monotonic()] * len(stations)
    worst_gap = [0.0] * len(stations)
    next_sample = t0 + 10
    next_beat = 0.0
    while time.monotonic() - t0 < a.duration:
        now = time.monotonic()
        if now >= next_beat:
            next_beat = now + 0.5
            for s in stations:
                s.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for i, s in enumerate(stations):
            while (m := s.recv_match(blocking=False)) is not None:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191:
                    at = time.monotonic()
                    worst_gap[i] = max(worst_gap[i], at - last_hb[i])
                    last_hb[i] = at
                    if m.custom_mode != 2 and len(problems) < 20:
                        problems.append(f"station {i}: state {m.custom_mode} at {now - t0:.1f} s")
        if now >= next_sample:
            next_sample += 10
            samples.append(proc_sample(daemon.pid, t0))
        time.sleep(0.005)
    samples.append(proc_sample(daemon.pid, t0))
    for i in range(len(stations)):
        worst_gap[i] = max(worst_gap[i], time.monotonic() - last_hb[i])
    return samples, problems, worst_gap


def report(a, d, samples, problems, worst_gap, log):
    t, cpu, rss = samples[-1]
    k = max(1, next(i for i, s in enumerate(samples) if s[0] >= max(30.0, a.duration / 4)) if t > 40 else 1)
    tk, cpuk, rssk = samples[k]
    growth = (max(s[2] for s in samples[k:]) - rssk) / rssk
    tlogs = tlog_sizes(d)
    bound = (a.tlog_keep_mb or float("inf")) + a.tlog_max_mb
    if "to=FAILSAFE" in log:
        problems.append("FAILSAFE in the daemon's log")
    if growth > 0.05:
        problems.append(f"RSS grew {growth * 100:.1f} % after {tk:.0f} s")
    problems += [f"station {i}: heartbeat gap {g:.1f} s" for i, g in enumerate(worst_gap) if g > 3.0]
    problems += [f"{link}: {mb:.1f} MB of .tlogs > {bound:.1f}" for link, mb in tlogs.items() if mb > bound]
    figures = {
        "duration_s": round(t, 1), "stations": len(worst_gap), "faults": a.faults, "rate_hz": a.rate_hz,
        "cpu_percent": round((cpu - cpuk) / (t - tk) * 100, 2), "rss_mb_start": round(samples[0][2], 2),
        "rss_mb_from": round(rssk, 2), "rss_from_s": round(tk, 1), "rss_mb_end": round(rss, 2),
        "rss_growth_percent": round(growth * 100, 2), "worst_heartbeat_gap_s": round(max(worst_gap), 2),
        "servo_lost_reports": log.count("servo controller silent"), "tlogs_deleted": log.count("tlog deleted"), "tlog_mb": {k: round(v, 2) for k, v in tlogs.items()},
        "tlog_bound_mb": bound, "problems": problems, "run_directory": str(d),
    }
    print(f"soak {t:.0f} s at {a.rate_hz:.0f} Hz, {len(worst_gap)} ground station(s), faults {'on' if a.faults else 'off'}: "
          f"daemon CPU {figures['cpu_percent']:.1f} % of a core after {tk:.0f} s; RSS {samples[0][2]:.2f} MB at start, "
          f"{rssk:.2f} at {tk:.0f} s, {rss:.2f} at {t:.0f} s (growth {growth * 100:.1f} %); worst heartbeat gap "
          f"{max(worst_gap):.2f} s; servo line lost {figures['servo_lost_reports']} time(s); .tlogs "
          f"{', '.join(f'{k} {v:.1f} MB' for k, v in sorted(tlogs.items()))} (bound {bound:.1f}); run directory {d}")
    for p in problems:
        print("PROBLEM:", p)
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(figures, indent=1))
    return not problems


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("duration", type=float, nargs="?", default=300.0, help="s of hovering (default 300)")
    p.add_argument("--gcs", type=int, default=1, help="ground stations, each on its own udpout endpoint")
    p.add_argument("--faults", action="store_true", help="5 %% loss and 5-15 ms on the FCU link; servo drops")
    p.add_argument("--servo-drop-every", type=float, default=180.0, help="s between servo-line drops (--faults)")
    p.add_argument("--rate-hz", type=float, default=250.0, help="the daemon's tick and the FCU streams it asks for")
    p.add_argument("--tlog-max-mb", type=float, default=64.0)
    p.add_argument("--tlog-keep-mb", type=float, default=2048.0)
    p.add_argument("--bin", default=os.environ.get("AEROMANIP_BIN_DIR", str(REPO / "target" / "release")))
    p.add_argument("--json", help="write the figures here")
    a = p.parse_args()
    if not (a.duration > 0 and 1 <= a.gcs <= 16 and a.servo_drop_every > SERVO_DROP):
        sys.exit("soak: duration > 0, --gcs in [1, 16], --servo-drop-every > 3 s")
    d = pathlib.Path(tempfile.mkdtemp(prefix="aeromanip-soak-"))
    fcu, ports = free_port(), [free_port() for _ in range(a.gcs)]
    # The servo drops start after the take-off: it is done within 45 s of the SITL's start.
    sitl = subprocess.Popen([os.path.join(a.bin, "aeromanip-sitl"), "run", "--config", str(sitl_config(d, a, 45.0)),
                             "--fcu-address", f"127.0.0.1:{fcu}", "--servo-link", f"{d}/ssc32", "--out", f"{d}/sitl"],
                            cwd=REPO, stdout=open(d / "sitl.log", "w"), stderr=subprocess.STDOUT)
    end = time.monotonic() + 20
    while not (d / "ssc32").exists():
        if time.monotonic() > end or sitl.poll() is not None:
            sys.exit(f"the SITL did not start: {(d / 'sitl.log').read_text()[-2000:]}")
        time.sleep(0.1)
    wrap = os.environ.get("AEROMANIP_SOAK_WRAP", "").split()
    gcs_args = [x for port in ports for x in ("--gcs", f"udpout:127.0.0.1:{port}")]
    daemon = subprocess.Popen(wrap + [os.path.join(a.bin, "aeromanip"), "--config", str(vehicle_config(d, a)), "run",
                                      "--fcu", f"udpin:127.0.0.1:{fcu}", *gcs_args, "--servo-port", f"{d}/ssc32",
                                      "--log-dir", f"{d}/daemon", "--state-dir", f"{d}/state"],
                              cwd=REPO, stdout=open(d / "daemon.log", "w"), stderr=subprocess.STDOUT)
    stations = []
    try:
        stations = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=240 + i, source_component=190)
                    for i, port in enumerate(ports)]
        c = stations[0]
        if c.recv_match(type="HEARTBEAT", blocking=True, timeout=20) is None:
            sys.exit("no heartbeat from the daemon")
        take_off(c, stations)
        samples, problems, gaps = soak(a, d, daemon, stations)
        ok = report(a, d, samples, problems, gaps, (d / "daemon.log").read_text())
    finally:
        for s in stations:
            s.close()
        daemon.terminate()
        daemon.wait(10)
        sitl.terminate()
        sitl.wait(10)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
