"""The daemon and the SITL as real processes, pymavlink as the ground station."""

import csv
import json
import math
import os
import signal
import subprocess
import termios
import time
import tty

from conftest import (BIN, REPO, Proc, command, free_port, gcs_peer, heartbeats, mavutil, recv, score, vehicle_config,
                      wait_for)

M = mavutil.mavlink


def test_both_heartbeats_reach_the_ground_station(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    fcu = recv(gcs, "HEARTBEAT", 15, lambda m: m.get_srcComponent() == 1, "the FCU's heartbeat, forwarded")
    assert fcu.autopilot == M.MAV_AUTOPILOT_PX4 and fcu.type == M.MAV_TYPE_QUADROTOR
    comp = recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191, "the companion's heartbeat")
    assert comp.type == M.MAV_TYPE_ONBOARD_CONTROLLER and comp.autopilot == M.MAV_AUTOPILOT_INVALID
    # The companion takes the vehicle's system id from the FCU.
    wait_for(lambda: recv(gcs, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 191).get_srcSystem() == fcu.get_srcSystem(), 10, "system id")


def test_commands_in_the_wrong_state_are_refused_with_the_right_ack(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 15, lambda m: m.get_srcComponent() == 191)
    # The ACK comes first, then the companion's reason.
    gcs.mav.command_long_send(1, 191, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
    first = recv(gcs, ["COMMAND_ACK", "STATUSTEXT"], 5,
                 lambda m: m.get_srcComponent() == 191 and (m.get_type() == "COMMAND_ACK" or "take off first" in m.text))
    assert first.get_type() == "COMMAND_ACK" and first.result == M.MAV_RESULT_DENIED, first
    recv(gcs, "STATUSTEXT", 5, lambda m: "take off first" in m.text, "the reason, after the ACK")
    ack, texts = command(gcs, M.MAV_CMD_MISSION_START)
    assert ack.result == M.MAV_RESULT_DENIED
    assert any("take off first" in t for t in texts), texts
    # Landing in IDLE: "ask again" until the FCU has been heard (it might be
    # flying without us), then refused on the ground.
    land = wait_for(lambda: (lambda a: a if a.result != M.MAV_RESULT_TEMPORARILY_REJECTED else None)(
        command(gcs, M.MAV_CMD_NAV_LAND)[0]), 20, "the FCU heard")
    assert land.result == M.MAV_RESULT_DENIED
    ack, _ = command(gcs, M.MAV_CMD_DO_PAUSE_CONTINUE, (0, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_ROI)
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    # A command for the FCU goes through the companion and is answered by it.
    ack, _ = command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255, "the FCU answers the GCS itself, not the companion"
    # PX4's rules (measured with PX4 SITL): on the ground OFFBOARD is taken
    # before any setpoint stream, but arming then waits for one (the daemon
    # is idle): TEMPORARILY_REJECTED. A mode without its custom-mode flag is
    # ACCEPTED and changes nothing.
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_MODE, (1, 6, 0, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ack, _ = command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_MODE, (0, 4, 3, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    hb = recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1 and m.custom_mode == 6 << 16)
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_MODE, (1, 4, 3, 0, 0, 0, 0), target_component=1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    # COMMAND_INT reaches the companion too.
    gcs.mav.command_int_send(1, 191, 0, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = recv(gcs, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_MISSION_START)
    assert ack.result == M.MAV_RESULT_DENIED


def test_full_flight_tracks_the_helix_and_lands(rig_factory, tmp_path):
    rig = rig_factory(lockstep=True)
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    # A take-off is long: IN_PROGRESS with progress, then the final result.
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way (links up)")
    acks = []
    final = recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and (acks.append(m) or m.result != M.MAV_RESULT_IN_PROGRESS), "the take-off's final result")
    assert final.result == M.MAV_RESULT_ACCEPTED
    progress = [a.progress for a in acks if a.result == M.MAV_RESULT_IN_PROGRESS]
    assert progress and progress == sorted(progress) and max(progress) > 0, progress
    ack, _ = command(gcs, M.MAV_CMD_MISSION_START)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    # Taking off again while flying makes no sense.
    ack, _ = command(gcs, M.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == M.MAV_RESULT_DENIED
    recv(gcs, "STATUSTEXT", 300, lambda m: "trajectory complete" in m.text, "the end of the trajectory")
    ack, _ = command(gcs, M.MAV_CMD_NAV_LAND)
    assert ack.result == M.MAV_RESULT_IN_PROGRESS
    final = recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_LAND and m.result != M.MAV_RESULT_IN_PROGRESS, "landed and disarmed")
    assert final.result == M.MAV_RESULT_ACCEPTED
    assert rig.daemon.stop() == 0
    rig.sitl.stop()
    m = score(tmp_path)
    assert m["tracking"]["pos_rms_m"] < 0.03, m["tracking"]
    assert m["tracking"]["ori_rms_deg"] < 3.0, m["tracking"]
    assert m["max_rotor_force_n"] < 6.0
    # On the ground, disarmed, at the end.
    rows = list(csv.DictReader(open(tmp_path / "sitl" / "truth.csv")))
    assert rows[-1]["armed"] == "0" and int(rows[-1]["contacts"]) >= 3
    summary = json.loads((tmp_path / "sitl" / "summary.json").read_text())
    assert summary["latency_samples"] > 50_000 and summary["mavlink_bad_datagrams"] == 0


def hovering(rig_factory):
    """A real-time SITL and daemon, the vehicle taken off and hovering."""
    rig = rig_factory(lockstep=False)
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED, "hovering")
    return rig, gcs


def test_sigkill_mid_flight_makes_the_fcu_leave_offboard_and_hold(rig_factory):
    rig, gcs = hovering(rig_factory)
    rig.daemon.p.send_signal(signal.SIGKILL)
    rig.daemon.p.wait(5)
    killed = time.monotonic()
    # The SITL still sends its telemetry to the daemon's (now free) port.
    fcu = mavutil.mavlink_connection(f"udpin:127.0.0.1:{rig.fcu_port}", source_system=255)
    try:
        hb = recv(fcu, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF != 6, "the FCU out of OFFBOARD")
        left = time.monotonic() - killed
        assert hb.custom_mode == (4 << 16 | 3 << 24), "Hold (AUTO.LOITER) is the configured action"
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "still armed, holding"
        # COM_OF_LOSS_T is 1 s; heartbeats come at 1 Hz.
        assert left < 1.0 + 1.2, left
        # Holding: two seconds later (60 samples at 30 Hz) it is still in
        # the air near where it was. The emulated FCU's own altitude loop
        # sags a little after the switch (its hover throttle is a guess).
        z0 = recv(fcu, "LOCAL_POSITION_NED", 5).z
        for _ in range(60):
            z1 = recv(fcu, "LOCAL_POSITION_NED", 5).z
        assert z0 < -0.5 and z1 < -0.5 and abs(z1 - z0) < 0.4, (z0, z1)
    finally:
        fcu.close()


def test_sigterm_in_flight_hands_the_vehicle_to_the_fcus_hold_before_exiting(rig_factory, tmp_path):
    rig, gcs = hovering(rig_factory)
    t0 = time.monotonic()
    assert rig.daemon.stop(signal.SIGTERM) == 0
    took = time.monotonic() - t0
    # Asked, flown on until the FCU reported its Hold (heartbeats at 1 Hz).
    assert took < 4.0, took
    recv(gcs, "STATUSTEXT", 5, lambda m: "stopping in flight: FCU asked to hold" in m.text, "the companion's word")
    assert "the FCU flies on its own" in rig.daemon.text(), rig.daemon.text()[-2000:]
    fcu = mavutil.mavlink_connection(f"udpin:127.0.0.1:{rig.fcu_port}", source_system=255)
    try:
        hb = recv(fcu, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
        assert hb.custom_mode == (4 << 16 | 3 << 24) and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, hb
        assert recv(fcu, "LOCAL_POSITION_NED", 5).z < -0.5, "still in the air"
    finally:
        fcu.close()
    rig.sitl.stop()
    journal = [line for _, line in json.loads((tmp_path / "sitl" / "summary.json").read_text())["journal"]]
    assert "mode OFFBOARD -> AUTO.LOITER" in journal, journal
    assert not any("Offboard lost" in line for line in journal), "the offboard-loss failsafe had to act"


def test_a_stall_of_the_daemon_itself_is_not_taken_for_the_fcus_silence(rig_factory):
    """SIGSTOP for 0.7 s: longer than the link timeout (0.5 s), shorter than
    the FCU's offboard-loss time (1 s). The FCU was fine all along."""
    rig, gcs = hovering(rig_factory)
    rig.daemon.p.send_signal(signal.SIGSTOP)
    # The stall itself is the stimulus: a fixed length, not a wait.
    time.sleep(0.7)
    rig.daemon.p.send_signal(signal.SIGCONT)
    text = recv(gcs, "STATUSTEXT", 5, lambda m: "companion stalled" in m.text, "the stall reported as ours")
    stalled = float(text.text.split()[2])
    assert 0.6 <= stalled < 1.5, text.text
    # Still hovering, and it never was anything else.
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        hb = recv(gcs, "HEARTBEAT", 2, lambda m: m.get_srcComponent() == 191)
        assert hb.custom_mode == 2, f"state {hb.custom_mode} after our own stall"
    log = rig.daemon.text()
    assert "FCU link lost" not in log and "to=FAILSAFE" not in log, log[-2000:]
    print(f"own stall of {stalled} s: hovering throughout")


def _sitl_port(rig):
    """The SITL FCU's own UDP port, as the daemon heard it."""
    import re
    m = re.search(r"new peer link=fcu peer=127\.0\.0\.1:(\d+)", rig.daemon.text())
    assert m, "the SITL's address is not in the daemon's log"
    return int(m.group(1))


def test_a_dead_servo_line_is_reported_holds_the_track_and_refuses_the_arm(rig_factory):
    rig, gcs = hovering(rig_factory)
    # The world kills the SSC-32's line: the SITL's failure injection (unit
    # 102, servos), sent to the SITL directly as a test bench would.
    world = mavutil.mavlink_connection(f"udpout:127.0.0.1:{_sitl_port(rig)}", source_system=250)
    inject = lambda kind: world.mav.command_long_send(1, 1, 420, 0, 102, kind, 0, 0, 0, 0, 0)  # MAV_CMD_INJECT_FAILURE
    lost = lambda: recv(gcs, "STATUSTEXT", 5, lambda m: "servo controller silent" in m.text, "the loss reported")
    back = lambda: recv(gcs, "STATUSTEXT", 5, lambda m: "servo controller answering again" in m.text, "the return reported")
    try:
        # Hovering: a streamed target and the trajectory wait for the arm.
        inject(1)
        lost()
        gcs.mav.set_position_target_local_ned_send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
        recv(gcs, "STATUSTEXT", 5, lambda m: "target ignored: servo controller not answering" in m.text, "the target refused")
        # SERVO_OK goes once a second: the line's loss shows within two reports.
        recv(gcs, "NAMED_VALUE_INT", 5, lambda m: m.name == "SERVO_OK" and m.value == 0, "SERVO_OK 0")
        ack, texts = command(gcs, M.MAV_CMD_MISSION_START)
        assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED, (ack, texts)
        inject(0)
        back()
        ack, _ = command(gcs, M.MAV_CMD_MISSION_START)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        # Tracking: the track is held, the gripper and continuing wait.
        inject(1)
        t0 = time.monotonic()
        lost()
        detected = time.monotonic() - t0
        recv(gcs, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 191 and m.custom_mode == 4, "HOLDING")
        for cmd, params in [(M.MAV_CMD_DO_GRIPPER, (1, 1, 0, 0, 0, 0, 0)), (M.MAV_CMD_DO_PAUSE_CONTINUE, (1, 0, 0, 0, 0, 0, 0))]:
            ack, texts = command(gcs, cmd, params)
            assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED, (cmd, ack, texts)
        inject(0)
        t1 = time.monotonic()
        back()
        returned = time.monotonic() - t1
        ack, _ = command(gcs, M.MAV_CMD_DO_PAUSE_CONTINUE, (1, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_ACCEPTED
        recv(gcs, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 191 and m.custom_mode == 3, "TRACKING again")
        print(f"servo line dead while tracking: reported and held in {detected:.2f} s; back in {returned:.2f} s")
    finally:
        world.close()


def test_a_lost_ground_station_lands_the_vehicle_when_so_configured(rig_factory, tmp_path):
    cfg = vehicle_config(tmp_path, [("gcs_loss_action = 0", "gcs_loss_action = 2"),
                                    ("gcs_loss_timeout = 5.0", "gcs_loss_timeout = 2.0")])
    rig = rig_factory()
    rig.start_sitl()
    args = rig.daemon_args()
    rig.daemon = Proc([args[0], "--config", str(cfg)] + args[1:], rig.tmp / "daemon.log")
    gcs = rig.connect_gcs()
    alive = lambda: heartbeats(gcs)
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, tick=alive)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED,
         "hovering, the ground station talking", tick=alive)
    # Hovering with a talking ground station for 3 s (longer than the timeout): nothing happens.
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        alive()
        hb = recv(gcs, "HEARTBEAT", 2, lambda m: m.get_srcComponent() == 191, tick=alive)
        assert hb.custom_mode == 2, hb.custom_mode
    # The ground station goes quiet (it still listens): timed from its last heartbeat.
    quiet = gcs._last_hb
    text = recv(gcs, "STATUSTEXT", 10, lambda m: "ground station lost" in m.text, "the loss said")
    took = time.monotonic() - quiet
    assert "Land" in text.text, text.text
    recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191 and m.custom_mode == 5, "LANDING")
    assert 1.95 < took < 3.5, took
    print(f"ground station silent: landing {took:.2f} s after its last heartbeat (GCS_LOSS_T 2 s)")


def test_a_lossy_jittery_corrupting_fcu_link_still_hovers_without_a_failsafe(rig_factory, tmp_path):
    """5 % loss, 5–15 ms latency (reordering), 1 % duplicates and 1 %
    corrupted datagrams, both ways, seeded."""
    rig = rig_factory(lockstep=False)
    rig.start_sitl(extra=("--link-loss", "0.05", "--link-latency-ms", "5", "--link-jitter-ms", "10",
                          "--link-duplicate", "0.01", "--link-corrupt", "0.01", "--seed", "11"))
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    ack = recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result != M.MAV_RESULT_IN_PROGRESS,
               "the take-off's end")
    assert ack.result == M.MAV_RESULT_ACCEPTED, ack
    hovering_since = time.monotonic()
    errors = []
    while time.monotonic() - hovering_since < 8.0:
        m = recv(gcs, ["HEARTBEAT", "DEBUG_VECT"], 2, lambda m: m.get_srcComponent() == 191)
        if m.get_type() == "HEARTBEAT":
            assert m.custom_mode == 2, f"state {m.custom_mode} on a faulty link"
        elif m.name == "EE_ERR":
            errors.append(m.x ** 2 + m.y ** 2 + m.z ** 2)
    ee_rms = math.sqrt(sum(errors) / len(errors))
    bad = recv(gcs, "NAMED_VALUE_INT", 12, lambda m: m.name == "L0BAD" and m.value > 0, "corrupted frames counted")
    flown = rig.daemon.text()
    # (Stopping it in the air hands it to the FCU's hold: FAILSAFE then is the stop's.)
    assert rig.daemon.stop() == 0
    rig.sitl.stop()
    summary = json.loads((tmp_path / "sitl" / "summary.json").read_text())
    out, back = summary["link_faults"]
    assert out["lost"] > 0 and back["lost"] > 0 and out["corrupted"] > 0 and out["duplicated"] > 0, summary["link_faults"]
    assert "to=FAILSAFE" not in flown and "link lost" not in flown, flown[-2000:]
    # A clean link hovers at about 1 cm here.
    assert len(errors) > 25 and ee_rms < 0.03, (len(errors), ee_rms)  # EE_ERR at TEL_GCS_HZ, 5 Hz
    print(f"faulty FCU link (5% loss, 5-15 ms, 1% dup, 1% corrupt): hovering 8 s, EE error RMS {ee_rms * 100:.2f} cm "
          f"({len(errors)} EE_ERR); L0BAD {bad.value}; to the daemon {out}, from it {back}")


def test_sigterm_ends_the_daemon_cleanly(rig_factory, tmp_path):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, "the FCU, through the daemon")
    recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191)
    recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191, "a second companion heartbeat")
    assert rig.daemon.stop(signal.SIGTERM) == 0
    text = rig.daemon.text()
    assert "SIGTERM" in text and "control task stopped" in text, text[-2000:]
    log = (tmp_path / "daemon" / "daemon.csv").read_text()
    assert log.startswith("t,state") and log.endswith("\n") and len(log.splitlines()) > 5


def _open_raw(path):
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[6][termios.VMIN] = 0
    attrs[6][termios.VTIME] = 1  # 0.1 s reads
    termios.tcsetattr(fd, termios.TCSANOW, attrs)
    return fd


def _read(fd, n, timeout):
    end = time.monotonic() + timeout
    out = b""
    while len(out) < n and time.monotonic() < end:
        out += os.read(fd, n - len(out))
    return out


def test_ssc32_emulator_answers_like_the_board_and_ignores_garbage(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    fd = _open_raw(str(rig.servo))
    try:
        os.write(fd, b"VER\r")
        assert _read(fd, 15, 3) == b"SSC32-V2.50USB\r"
        os.write(fd, b"#0P1500#1P1200\r")
        os.write(fd, b"QP 0 1\r")
        assert list(_read(fd, 2, 3)) == [150, 120]
        os.write(fd, b"#0P2000T500\rQ\r")
        assert _read(fd, 1, 3) == b"+"
        wait_for(lambda: (os.write(fd, b"Q\r"), _read(fd, 1, 1))[1] == b".", 10, "the move to finish")
        # Garbage gets no answer, and the board still works afterwards.
        os.write(fd, b"hello\r\x01\x02junk\r#77P1500\r")
        assert _read(fd, 1, 0.5) == b""
        os.write(fd, b"ver\r")
        assert _read(fd, 15, 3) == b"SSC32-V2.50USB\r"
    finally:
        os.close(fd)
    rig.sitl.stop()
    summary = json.loads((rig.tmp / "sitl" / "summary.json").read_text())
    assert summary["ssc32_malformed"] == 3


def test_timed_events_from_the_sitl_config_reach_the_plant(rig_factory, tmp_path):
    cfg = (REPO / "config" / "sitl.toml").read_text()
    cfg += "\n[[events]]\nkind = \"pick\"\nat = 0.3\nmass = 0.15\n\n[[events]]\nkind = \"actuator_loss\"\nat = 0.6\nfactor = 0.8\n"
    path = tmp_path / "sitl.toml"
    path.write_text(cfg)
    rig = rig_factory()
    rig.start_sitl(extra=("--duration", "1.0"), config=path)
    assert rig.sitl.p.wait(20) == 0
    rows = list(csv.DictReader(open(tmp_path / "sitl" / "truth.csv")))
    at = lambda t: min(rows, key=lambda r: abs(float(r["t"]) - t))
    assert at(0.2)["payload"] == "0" and at(0.5)["payload"] == "0.15"
    assert at(0.5)["actuator_factor"] == "1" and at(0.9)["actuator_factor"] == "0.8"
    # A bad event is refused at start, naming it.
    path.write_text(cfg.replace("factor = 0.8", "factor = 1.5"))
    r = subprocess.run([str(BIN / "aeromanip-sitl"), "run", "--config", str(path), "--duration", "0.1"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "events[1]" in r.stderr, r.stderr


# The emulated FCU's estimate drifting as PX4's EKF on SIH does (sitl/src/fcu/
# estimate.rs): what made PX4 take-offs tip over before the ground phase.
PX4_LIKE_ESTIMATE = """
[fcu.estimate_drift]
position_std_m = [0.05, 0.05, 0.2]
velocity_bias_std = 0.1
time_constant_s = 5.0
"""


def test_take_offs_on_a_px4_like_drifting_estimate_stay_level_and_land(rig_factory, tmp_path):
    path = tmp_path / "sitl.toml"
    path.write_text((REPO / "config" / "sitl.toml").read_text() + PX4_LIKE_ESTIMATE)
    rig = rig_factory(lockstep=True)
    rig.start_sitl(config=path)
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    cycles = 3
    for cycle in range(cycles):
        wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30,
                 f"take-off {cycle} under way")
        final = recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF
                     and m.result != M.MAV_RESULT_IN_PROGRESS, f"take-off {cycle}'s result")
        assert final.result == M.MAV_RESULT_ACCEPTED, (cycle, final)
        ack, _ = command(gcs, M.MAV_CMD_NAV_LAND)
        assert ack.result == M.MAV_RESULT_IN_PROGRESS, (cycle, ack)
        final = recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_LAND
                     and m.result != M.MAV_RESULT_IN_PROGRESS, f"landing {cycle}: landed and disarmed")
        assert final.result == M.MAV_RESULT_ACCEPTED, (cycle, final)
    assert rig.daemon.stop() == 0
    rig.sitl.stop()
    rows = list(csv.DictReader(open(tmp_path / "sitl" / "truth.csv")))
    tilts, flights, armed = [], 0, False
    for r in rows:
        a = r["armed"] == "1"
        if a and not armed:
            flights += 1
            tilts.append(0.0)
        if a:
            tilt = math.degrees(math.acos(math.cos(float(r["theta"])) * math.cos(float(r["phi"]))))
            tilts[-1] = max(tilts[-1], tilt)
        armed = a
    print(f"drifting estimate: {flights} flights, worst tilt per flight {[round(t, 1) for t in tilts]} deg")
    assert flights == cycles, flights
    assert max(tilts) < 15.0, tilts


def test_strict_lockstep_waits_for_the_daemon_and_a_silent_one_ends_the_run(rig_factory, tmp_path):
    rig = rig_factory(lockstep=True)
    rig.start_sitl(extra=["--lockstep-timeout", "2"])
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    # The SITL holds t = 0 until the daemon's first answer; then the
    # clock runs (the FCU's telemetry, forwarded, says how far).
    recv(gcs, "ATTITUDE", 30, lambda m: m.get_srcComponent() == 1 and m.time_boot_ms > 1000, "the clock running")
    rig.daemon.stop(signal.SIGKILL)
    killed = time.monotonic()
    wait_for(lambda: rig.sitl.p.poll() is not None, 15, "the SITL's end after the daemon stopped answering")
    waited = time.monotonic() - killed
    assert rig.sitl.p.returncode != 0
    log = rig.sitl.text()
    assert "lockstep: no answer to the sample" in log and "within 2.0 s" in log, log[-2000:]
    summary = json.loads((tmp_path / "sitl" / "summary.json").read_text())
    assert summary["lockstep_timeouts"] == 1 and "daemon stopped answering" in summary["failure"], summary
    # Nothing advanced without an answer: every sample but the last got one.
    assert summary["answers"] >= summary["ticks"] - 2, summary
    assert 1.5 < waited < 10.0, waited
    print(f"strict lockstep: {summary['answers']} answers over {summary['ticks']} ticks; the silent daemon ended the run after {waited:.1f} s")


# Faults scripted in time, at the SITL's simulated time (real time here):
# (name, start, end, the SITL config's lines). The vehicle is hovering by
# FAULTS_FROM; between faults it recovers for 3 s.
FAULTS_FROM = 30.0
FAULT_SCRIPT = [
    ("servo line noise, 20 B/s", 0.0, 4.0,
     'kind = "garbage"\nbytes_per_s = 20.0'),
    ("servo replies lost, p 0.2", 7.0, 11.0,
     'kind = "drop_replies"\nprobability = 0.2'),
    ("servo line noise, 3000 B/s", 14.0, 18.0,
     'kind = "garbage"\nbytes_per_s = 3000.0'),
    ("servo line silent", 21.0, 25.0,
     'kind = "silent"'),
    ("servo line hung up (pty closed, linked again)", 28.0, 32.0,
     'kind = "hangup"'),
]
LINK_FAULT = ("FCU link: 5 % loss, 5-15 ms", 35.0, 39.0)
AFTER = 3.0


def _fault_config(tmp_path):
    cfg = (REPO / "config" / "sitl.toml").read_text()
    for _, start, end, lines in FAULT_SCRIPT:
        cfg += f"\n[[faults.servo]]\n{lines}\nat = {FAULTS_FROM + start}\nduration = {end - start}\n"
    _, start, end = LINK_FAULT
    cfg += (f"\n[faults.link]\nloss = 0.05\nlatency_ms = 5.0\njitter_ms = 10.0\nseed = 5\n"
            f"from = {FAULTS_FROM + start}\nuntil = {FAULTS_FROM + end}\n")
    path = tmp_path / "sitl-faults.toml"
    path.write_text(cfg)
    return path


def test_faults_scripted_in_time_are_reported_held_and_recovered_from(rig_factory, tmp_path):
    """Each fault in turn while hovering: the end-effector error during it and
    in the 3 s after, and what the daemon said; the table of docs/reliability.md."""
    rig = rig_factory(lockstep=False)
    rig.start_sitl(config=_fault_config(tmp_path))
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED, "hovering")
    sim_t = 0.0
    samples = []  # (sim t, EE error², SERVO_OK, state)
    servo_ok, state, counts, texts = 1, 2, {}, []
    end = FAULTS_FROM + LINK_FAULT[2] + AFTER
    while sim_t < end:
        m = gcs.recv_match(blocking=True, timeout=2)
        assert m is not None, f"silence at sim t {sim_t:.1f}"
        kind = m.get_type()
        if m.get_srcComponent() == 1 and kind == "ATTITUDE":
            sim_t = m.time_boot_ms / 1e3
        elif m.get_srcComponent() != 191:
            continue
        elif kind == "HEARTBEAT":
            state = m.custom_mode
            assert state == 2, f"state {state} at sim t {sim_t:.1f}"
        elif kind == "NAMED_VALUE_INT":
            counts[m.name] = m.value
            if m.name == "SERVO_OK":
                servo_ok = m.value
        elif kind == "STATUSTEXT":
            texts.append((sim_t, m.text))
        elif kind == "DEBUG_VECT" and m.name == "EE_ERR":
            samples.append((sim_t, m.x ** 2 + m.y ** 2 + m.z ** 2, servo_ok))
    assert sim_t > FAULTS_FROM, "no FCU time seen"
    log = rig.daemon.text()
    assert rig.daemon.stop() == 0
    rig.sitl.stop()

    def rms(a, b):
        e = [s[1] for s in samples if a <= s[0] < b]
        assert len(e) >= 5, (a, b, len(e))
        return math.sqrt(sum(e) / len(e)) * 100

    def ok_in(a, b):
        return [s[2] for s in samples if a <= s[0] < b]

    rows = [("hovering, no fault", FAULTS_FROM - 6, FAULTS_FROM, None)]
    rows += [(name, FAULTS_FROM + s, FAULTS_FROM + e, None) for name, s, e, _ in FAULT_SCRIPT]
    rows.append((LINK_FAULT[0], FAULTS_FROM + LINK_FAULT[1], FAULTS_FROM + LINK_FAULT[2], None))
    print("\n| fault | EE RMS during, cm | in the 3 s after, cm | SERVO_OK during |")
    print("|---|---|---|---|")
    for name, a, b, _ in rows:
        oks = ok_in(a, b)
        after = rms(b, b + AFTER) if name != rows[0][0] else float("nan")
        print(f"| {name} | {rms(a, b):.2f} | {after:.2f} | {min(oks)}–{max(oks)} |")
        assert rms(a, b) < 3.0, (name, rms(a, b))
    said = [t for _, t in texts]
    print("STATUSTEXT:", texts)
    print("counters:", {k: v for k, v in counts.items() if k.startswith("SERVO") or k.startswith("L0")})
    # Light noise and a few lost replies are counted, not taken for a dead board.
    assert counts["SERVO_BAD"] > 0 and counts["SERVO_MISS"] > 0, counts
    assert min(ok_in(FAULTS_FROM + 0.5, FAULTS_FROM + 4.0)) == 1, "20 B/s of noise is not a dead board"
    # Heavy noise and silence are: the arm degraded, said, and back.
    for name, s, e, _ in FAULT_SCRIPT[2:]:
        a, b = FAULTS_FROM + s, FAULTS_FROM + e
        # (The FCU time seen here is its forwarded ATTITUDE's, 10 Hz: up to 0.1 s old.)
        lost = [t for t, x in texts if "servo controller silent" in x and a - 0.2 <= t <= b + 0.5]
        back = [t for t, x in texts if "servo controller answering again" in x and b - 0.2 <= t <= b + AFTER]
        assert lost and back, (name, texts)
        print(f"{name}: reported {lost[0] - a:.2f} s after it began, back {back[0] - b:.2f} s after it ended")
    assert "to=FAILSAFE" not in log and "FCU link lost" not in log, log[-3000:]


def test_an_fcu_reboot_on_the_ground_is_seen_and_the_vehicle_flies_after_it(rig_factory, tmp_path):
    """The SITL's FCU reboots (silent 0.2 s, shorter than the link timeout,
    then as from power-on: default streams, sequence and time since boot
    from zero); the daemon sees its clock go back, says so, asks for its
    streams and checks the FCU's parameters again, and flies."""
    reboot_at = 20.0
    cfg = (REPO / "config" / "sitl.toml").read_text()
    cfg += f'\n[[faults.fcu]]\nkind = "reboot"\nat = {reboot_at}\nboot_s = 0.2\n'
    path = tmp_path / "sitl-reboot.toml"
    path.write_text(cfg)
    rig = rig_factory(lockstep=False)
    rig.start_sitl(config=path)
    rig.start_daemon()
    gcs = rig.connect_gcs()
    alive = lambda: heartbeats(gcs)
    fcu_ms = recv(gcs, "ATTITUDE", 20, lambda m: m.get_srcComponent() == 1, "the FCU's attitude", tick=alive).time_boot_ms
    assert fcu_ms < reboot_at * 1e3 - 2000, f"the FCU is {fcu_ms} ms up already: the reboot comes too soon"
    # The reboot: its clock starts again.
    before = fcu_ms
    while True:
        m = recv(gcs, "ATTITUDE", 15, lambda m: m.get_srcComponent() == 1, "the FCU's attitude", tick=alive)
        if m.time_boot_ms < before:
            t_back = time.monotonic()
            break
        before = m.time_boot_ms
    text = recv(gcs, "STATUSTEXT", 5, lambda m: "FCU rebooted" in m.text, "the reboot reported", tick=alive)
    print(f"said: {text.text!r}")
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    ack = recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result != M.MAV_RESULT_IN_PROGRESS,
               "the take-off's end", tick=alive)
    assert ack.result == M.MAV_RESULT_ACCEPTED, ack
    flying = time.monotonic() - t_back
    log = rig.daemon.text()
    assert log.count("FCU failsafe parameter text=FCU COM_OF_LOSS_T") >= 2, "the FCU's parameters were not read again"
    assert "FCU link lost" not in log, "0.2 s of silence is not a lost link: the clock told the reboot"
    after = log[log.index("FCU rebooted"):]
    assert "asking the FCU for the streams the loops need" in after, after[:2000]
    print(f"FCU reboot on the ground: hovering {flying:.1f} s after it came back")


def test_on_a_serial_fcu_link_setpoints_go_ahead_of_a_ground_station_flood(rig_factory, tmp_path):
    """The FCU on a serial line (a pty read at 460800 baud, 46 kB/s) shared
    with forwarded ground-station traffic: a loopback station floods the FCU
    with PARAM_REQUEST_READ (~2000 frames/s, more than the line carries). The
    companion's own frames have their own queue, ahead of forwarded ones, and
    the writer keeps to the line's rate: the setpoints keep their latency."""
    import threading
    rig = rig_factory(lockstep=False)
    line = tmp_path / "fcu-serial"
    rig.start_sitl(extra=("--fcu-serial", str(line), "--fcu-baud", "460800"))
    flood_port = free_port()
    args = rig.daemon_args(gcs=[f"udpout:127.0.0.1:{rig.gcs_port}", f"udpin:127.0.0.1:{flood_port}"])
    i = args.index("--fcu")
    args[i + 1] = f"serial:{line}:460800"
    rig.daemon = Proc(args, rig.tmp / "daemon.log")
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED, "hovering")

    def ee_rms(seconds):
        errors, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            m = recv(gcs, ["HEARTBEAT", "DEBUG_VECT"], 2, lambda m: m.get_srcComponent() == 191)
            if m.get_type() == "HEARTBEAT":
                assert m.custom_mode == 2, f"state {m.custom_mode}"
            elif m.name == "EE_ERR":
                errors.append(m.x ** 2 + m.y ** 2 + m.z ** 2)
        return math.sqrt(sum(errors) / len(errors)) * 100

    quiet = ee_rms(4.0)
    flooder = gcs_peer(flood_port, 254)
    stop, sent = threading.Event(), [0]

    def flood():
        while not stop.is_set():
            for _ in range(20):
                flooder.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
            sent[0] += 20
            time.sleep(0.01)

    t = threading.Thread(target=flood)
    t0 = time.monotonic()
    t.start()
    try:
        flooded = ee_rms(8.0)
    finally:
        stop.set()
        t.join()
    rate = sent[0] / (time.monotonic() - t0)
    # The line was full: forwarded frames refused; no setpoint left to go stale.
    drops = recv(gcs, "NAMED_VALUE_INT", 12, lambda m: m.name == "L0DROP" and m.value > 0, "forwarded frames dropped")
    stale = recv(gcs, "NAMED_VALUE_INT", 12, lambda m: m.name == "L0STALE", "the setpoints' count")
    log = rig.daemon.text()
    assert rig.daemon.stop() == 0
    rig.sitl.stop()
    summary = json.loads((tmp_path / "sitl" / "summary.json").read_text())
    print(f"serial FCU link at 460800 baud, {rate:.0f} forwarded frames/s for 8 s: EE error RMS {quiet:.2f} cm quiet, "
          f"{flooded:.2f} cm flooded; setpoint latency median {summary['latency_median_ms']:.2f} ms, "
          f"p99 {summary['latency_p99_ms']:.2f} ms over {summary['latency_samples']} samples; L0DROP {drops.value}, "
          f"L0STALE {stale.value}")
    # A setpoint goes stale only if the writer was descheduled a whole tick (4 ms).
    assert stale.value < 75, f"{stale.value} of ~7500 setpoints replaced before they went"
    assert "to=FAILSAFE" not in log, log[-3000:]
    assert flooded < 3.0, (quiet, flooded)
    # Before, one FIFO of 512 frames behind the flood: an impact landing 6 s in.
    assert summary["latency_p99_ms"] < 25.0, summary
