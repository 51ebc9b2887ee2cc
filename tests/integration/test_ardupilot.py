"""The daemon's ardupilot profile against the SITL's ArduPilot personality
(`aeromanip-sitl run --autopilot ardupilot`): stock parameters, no ground
station help."""

import csv
import re
import signal
import socket
import time

from conftest import REPO, command, mavutil, recv, score, wait_for
from pymavlink.generator.mavcrc import x25crc

M = mavutil.mavlink
GUIDED, LAND, GUIDED_NOGPS = 4, 9, 20


def ap_config(tmp, yaw_deg=None, **spec):
    """config/sitl.toml with an [fcu.ardupilot] section (and the vehicle
    standing at `yaw_deg`)."""
    text = (REPO / "config" / "sitl.toml").read_text()
    if yaw_deg is not None:
        assert "yaw_deg = 0.0" in text
        text = text.replace("yaw_deg = 0.0", f"yaw_deg = {yaw_deg}", 1)
    lines = [f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in spec.items()]
    path = tmp / "sitl-ardupilot.toml"
    path.write_text(text + "\n[fcu.ardupilot]\n" + "\n".join(lines) + "\n")
    return path


def start(rig, tmp, profile="ardupilot", gcs=None, **spec):
    rig.start_sitl(extra=["--autopilot", "ardupilot"], config=ap_config(tmp, **spec))
    rig.start_daemon(gcs=gcs, extra=["--profile", profile])
    gcs = rig.connect_gcs()
    fcu = recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, "the FCU's heartbeat")
    assert fcu.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and fcu.custom_mode == 0, fcu  # STABILIZE
    recv(gcs, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 191, "the companion's heartbeat")
    return gcs


def drain(conn):
    """Read what is queued (a socket left unread fills up and drops the ACKs)."""
    while conn.recv_match(blocking=False) is not None:
        pass


def take_off(gcs, limit=60):
    """NAV_TAKEOFF, asked again while TEMPORARILY_REJECTED; the reasons given."""
    reasons = []

    def ask():
        ack, texts = command(gcs, M.MAV_CMD_NAV_TAKEOFF)
        if ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED:
            reasons.extend(texts)
            return None
        return ack

    ack = wait_for(ask, limit, "the take-off accepted")
    assert ack.result == M.MAV_RESULT_IN_PROGRESS, ack
    final = recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result != M.MAV_RESULT_IN_PROGRESS, "hovering")
    assert final.result == M.MAV_RESULT_ACCEPTED
    return reasons


def land(gcs):
    """NAV_LAND to the end; the FCU's modes seen on the way."""
    modes = []
    ack, _ = command(gcs, M.MAV_CMD_NAV_LAND)
    assert ack.result == M.MAV_RESULT_IN_PROGRESS
    def watch(m):
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
            modes.append(m.custom_mode)
        return m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_NAV_LAND and m.result != M.MAV_RESULT_IN_PROGRESS
    final = recv(gcs, ["COMMAND_ACK", "HEARTBEAT"], 120, watch, "landed and disarmed")
    assert final.result == M.MAV_RESULT_ACCEPTED
    return modes


def test_stock_arducopter_takes_off_flies_lands_through_land_and_takes_off_again(rig_factory, tmp_path):
    rig = rig_factory(lockstep=True)
    # The EKF's origin at 30 s (real ArduCopter SITL: ~40 s; lockstep runs
    # the wait at 5x): no take-off before, with the reason.
    gcs = start(rig, tmp_path, ekf_origin_s=30.0)
    reasons = take_off(gcs)
    assert any("no position" in r for r in reasons), reasons
    log = rig.daemon.text()
    # Stock GUID_OPTIONS = 0: the daemon sets bit 3 and reads it back.
    assert re.search(r'setting the FCU parameter.*param="GUID_OPTIONS" to=8(\.0)?\b', log), log[-3000:]
    assert "FCU GUID_OPTIONS = 8: ok" in log
    # Stock GUID_TIMEOUT (3 s) is said to be unsafe, not changed.
    assert "FCU GUID_TIMEOUT = 3: set GUID_TIMEOUT <= 0.5 s" in log
    # No companion watch installed: said (after the FCU's last silence to
    # the asks), and where to read about it.
    said = "FCU AMW_ENABLE: not checked, no companion watch: see usage"
    wait_for(lambda: drain(gcs) or said in rig.daemon.text(), 20, "the missing watch said")
    ack, _ = command(gcs, M.MAV_CMD_MISSION_START)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    recv(gcs, "STATUSTEXT", 300, lambda m: "trajectory complete" in m.text, "the end of the trajectory")
    modes = land(gcs)
    # The landing goes straight to LAND, never through GUIDED (PX4's
    # AUTO.LAND main mode is GUIDED's number).
    assert LAND in modes and GUIDED not in modes, modes
    # ArduCopter stays in LAND and refuses to arm there: the daemon
    # switches to GUIDED_NOGPS first, then arms.
    take_off(gcs)
    modes = land(gcs)
    assert GUIDED not in modes, modes
    assert rig.daemon.stop() == 0
    rig.sitl.stop()
    rows = list(csv.DictReader(open(tmp_path / "sitl" / "truth.csv")))
    flown = {r["mode"] for r in rows if r["armed"] == "1"}
    assert flown <= {"GUIDED_NOGPS", "LAND"}, flown
    assert rows[-1]["armed"] == "0" and int(rows[-1]["contacts"]) >= 3 and rows[-1]["mode"] == "LAND"
    m = score(tmp_path)
    assert m["tracking"]["pos_rms_m"] < 0.03, m["tracking"]
    print(f"ArduPilot personality: EE {m['tracking']['pos_rms_m'] * 100:.2f} cm RMS, {m['tracking']['ori_rms_deg']:.2f} deg RMS over two flights")


def sitl_port(rig):
    m = re.search(r"new peer link=fcu peer=127\.0\.0\.1:(\d+)", rig.daemon.text())
    assert m, "the SITL's address is not in the daemon's log"
    return int(m.group(1))


def test_a_ground_station_cannot_starve_the_loop_and_a_dead_companion_is_landed(rig_factory, tmp_path):
    rig = rig_factory(lockstep=False)
    # As docs/usage.md says to set it up: the watch, and GUID_TIMEOUT 0.5 s.
    # The vehicle stands at -29.5 deg (where a crash once left one) and the
    # trajectory starts at 0: it turns in the climb, smoothly.
    gcs = start(rig, tmp_path, companion_watch=True, guid_timeout=0.5, yaw_deg=-29.5)
    take_off(gcs)
    # truth.csv is still being written (buffered): whole rows only.
    rows = [r for r in csv.DictReader(open(tmp_path / "sitl" / "truth.csv")) if r.get("contacts") not in (None, "")]
    psi = [(float(r["t"]), float(r["psi"])) for r in rows]
    assert psi[0][1] < -0.5, psi[0]
    rates = [abs(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(psi, psi[1:]) if b[0] > a[0]]
    assert abs(psi[-1][1]) < 0.05, f"heading at the start {psi[-1][1]:.3f} rad"
    assert max(rates) < 0.8, f"yaw rate up to {max(rates):.2f} rad/s"  # the climb's peak is 0.5 rad/s
    print(f"take-off from {psi[0][1]:.3f} rad: heading {psi[-1][1]:.3f} rad at the start, yaw rate at most {max(rates):.2f} rad/s")
    assert "FCU AMW_ENABLE = 1: ok" in rig.daemon.text()
    # MAVProxy's way through the companion: its SRn_ rates refused.
    gcs.mav.param_set_send(1, 1, b"SR0_EXTRA1", 4, M.MAV_PARAM_TYPE_INT16)
    recv(gcs, "STATUSTEXT", 5, lambda m: "SRn_ parameters: the companion sets rates" in m.text, "the SRn_ write refused")
    # A ground station on another of the FCU's links (a telemetry radio)
    # writes the companion port's SR0_EXTRA1: ATTITUDE cut to 4 Hz, which
    # the daemon cannot refuse; it asks for its rate again.
    radio = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sitl_port(rig)}", source_system=252)
    radio.mav.param_set_send(1, 1, b"SR0_EXTRA1", 4, M.MAV_PARAM_TYPE_INT16)
    wait_for(lambda: drain(gcs) or "asking for the streams again" in rig.daemon.text(), 10, "the streams asked for again")
    # Still hovering: no failsafe, the vehicle in GUIDED_NOGPS.
    hb = recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
    assert hb.custom_mode == GUIDED_NOGPS and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert "to=FAILSAFE" not in rig.daemon.text()
    # The companion dies: the watch script (emulated) lands the vehicle.
    rig.daemon.p.send_signal(signal.SIGKILL)
    rig.daemon.p.wait(5)
    killed = time.monotonic()
    fcu = mavutil.mavlink_connection(f"udpin:127.0.0.1:{rig.fcu_port}", source_system=255)
    try:
        recv(fcu, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1 and m.custom_mode == LAND, "LAND after the companion's death")
        landing = time.monotonic() - killed
        recv(fcu, "HEARTBEAT", 40, lambda m: m.get_srcComponent() == 1 and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "landed and disarmed")
    finally:
        fcu.close()
    # Heartbeats at 1 Hz, AMW_TIMEOUT 2.5 s.
    assert 1.4 < landing < 3.6, landing
    print(f"companion killed: LAND after {landing:.2f} s")


def test_the_profile_must_match_the_autopilot_and_ardupilots_messages_pass(rig_factory, tmp_path):
    rig = rig_factory(lockstep=False)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(0.2)
    second = f"udpout:127.0.0.1:{peer.getsockname()[1]}"
    gcs = start(rig, tmp_path, profile="px4", gcs=[f"udpout:127.0.0.1:{rig.gcs_port}", second])
    # Said in full, in MAVLink 2 chunks (id, chunk_seq) that join to it.
    first = recv(gcs, "STATUSTEXT", 10, lambda m: "FCU is ArduPilot, profile px4" in m.text, "the mismatch said")
    assert first.id != 0 and first.chunk_seq == 0, first
    parts = [first.text]
    while True:
        m = recv(gcs, "STATUSTEXT", 5, lambda m: m.id == first.id, "the next chunk")
        assert m.chunk_seq == len(parts), (m.chunk_seq, parts)
        parts.append(m.text)
        if len(m.text) < 50:
            break
    assert "".join(parts) == 'FCU is ArduPilot, profile px4: set [daemon] profile = "ardupilot" (--profile ardupilot)', parts
    ack, texts = command(gcs, M.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == M.MAV_RESULT_DENIED and any("profile px4" in t for t in texts), texts
    # ArduPilot's own messages (ardupilotmega dialect) are checked and passed.
    ack, _ = command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, (178, 100_000, 0, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ahrs2 = recv(gcs, "AHRS2", 5, what="AHRS2 through the companion")
    assert abs(ahrs2.roll) < 0.2 and abs(ahrs2.pitch) < 0.2
    # A message id no dialect here knows passes unchanged to the other
    # ground station, as MAVLink routers pass it.
    body = bytes([0xFD, 4, 0, 0, 7, 255, 190]) + (300_000).to_bytes(3, "little") + b"\x01\x02\x03\x04"
    crc = x25crc(body[1:])
    crc.accumulate(bytes([77]))
    frame = body + crc.crc.to_bytes(2, "little")
    got = []

    def passed():
        gcs.write(frame)
        until = time.monotonic() + 0.3
        while time.monotonic() < until:
            try:
                data, _ = peer.recvfrom(4096)
            except socket.timeout:
                return False
            if frame in data:
                got.append(data)
                return True
        return False

    wait_for(passed, 10, "the unknown-id frame at the other ground station")
    peer.close()
