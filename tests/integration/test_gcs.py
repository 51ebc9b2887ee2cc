"""The ground-station side: parameters, routing between many peers,
commands, streamed targets, signing and flight logs. Real processes,
pymavlink as every ground station."""

import io
import math
import signal
import socket
import struct
import subprocess
import time

from conftest import (BIN, REPO, command, free_port, gcs_peer, heartbeats, mavutil, param_number, recv,
                      signed_frame, vehicle_config, wait_for)
from pymavlink.dialects.v20 import common as mavlink2

M = mavutil.mavlink


def params_of(conn, timeout=10):
    """Every PARAM_VALUE of the companion after one PARAM_REQUEST_LIST."""
    conn.mav.param_request_list_send(1, 191)
    got = {}
    count = None
    end = time.monotonic() + timeout
    while time.monotonic() < end and (count is None or len(got) < count):
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 191:
            count = m.param_count
            got[m.param_index] = m
    assert count is not None and len(got) == count, (count, len(got))
    return got


def read_param(conn, name=None, index=-1, timeout=5):
    conn.mav.param_request_read_send(1, 191, (name or "").encode(), index)
    return recv(conn, "PARAM_VALUE", timeout,
                lambda m: m.get_srcComponent() == 191 and (m.param_id == name if name else m.param_index == index),
                f"PARAM_VALUE {name or index}")


def set_param(conn, name, value, ptype=M.MAV_PARAM_TYPE_REAL32, timeout=5):
    """PARAM_SET; returns the PARAM_VALUE answer and the STATUSTEXTs seen meanwhile."""
    conn.mav.param_set_send(1, 191, name.encode(), value, ptype)
    texts = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        elif m.param_id == name and m.get_srcComponent() == 191:
            return m, texts
    raise AssertionError(f"no PARAM_VALUE answer to setting {name}")


def test_parameters_list_read_set_refuse_and_survive_restarts_and_sigkill(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    values = params_of(gcs)
    ids = {m.param_id: m for m in values.values()}
    assert len(ids) == len(values) > 50
    assert all(len(i) <= 16 for i in ids)
    assert ids["TRAJ_INDEX"].param_type == M.MAV_PARAM_TYPE_INT32
    assert ids["ZETA_KP_X"].param_type == M.MAV_PARAM_TYPE_REAL32
    # By name and by index.
    kp = read_param(gcs, "ZETA_KP_X")
    assert kp.param_value == ids["ZETA_KP_X"].param_value
    by_index = read_param(gcs, index=kp.param_index)
    assert by_index.param_id == "ZETA_KP_X"
    # Set and read back.
    new = kp.param_value + 1.5
    ans, _ = set_param(gcs, "ZETA_KP_X", new)
    assert math.isclose(ans.param_value, new, rel_tol=1e-6)
    assert math.isclose(read_param(gcs, "ZETA_KP_X").param_value, new, rel_tol=1e-6)
    # Refused: out of range, wrong type. The answer carries the value in force.
    ans, texts = set_param(gcs, "ZETA_KP_X", -3.0)
    assert math.isclose(ans.param_value, new, rel_tol=1e-6)
    if not any("outside" in t for t in texts):
        recv(gcs, "STATUSTEXT", 3, lambda m: "outside" in m.text, "the reason")
    # An INT32 for a REAL32 parameter: refused. (A whole REAL32 for an INT32
    # one is taken, as MAVProxy sends it.)
    ans, texts = set_param(gcs, "ZETA_KP_X", 9, ptype=M.MAV_PARAM_TYPE_INT32)
    assert ans.param_type == M.MAV_PARAM_TYPE_REAL32 and math.isclose(ans.param_value, new, rel_tol=1e-6)
    ans, _ = set_param(gcs, "FS_ACTION", 1, ptype=M.MAV_PARAM_TYPE_REAL32)
    assert ans.param_type == M.MAV_PARAM_TYPE_INT32 and param_number(ans) == 1
    # The PX4 profile answers an integer bytewise, as PX4 (and QGroundControl
    # and MAVSDK with it) encode them.
    assert struct.pack("<f", ans.param_value) == struct.pack("<i", 1)
    ans, _ = set_param(gcs, "FS_ACTION", 0.5, ptype=M.MAV_PARAM_TYPE_REAL32)
    assert param_number(ans) == 1
    # A bytewise write, as MAVSDK's set_param_int sends it, is read as such.
    zero_bytes = struct.unpack("<f", struct.pack("<i", 0))[0]
    ans, _ = set_param(gcs, "FS_ACTION", zero_bytes, ptype=M.MAV_PARAM_TYPE_INT32)
    assert param_number(ans) == 0
    ans, _ = set_param(gcs, "FS_ACTION", struct.unpack("<f", struct.pack("<i", 1))[0], ptype=M.MAV_PARAM_TYPE_INT32)
    assert param_number(ans) == 1
    # AUTOPILOT_VERSION says which encoding (REQUEST_MESSAGE and the older
    # REQUEST_AUTOPILOT_CAPABILITIES both ask for it).
    for cmd, p in ((M.MAV_CMD_REQUEST_MESSAGE, (148, 0, 0, 0, 0, 0, 0)), (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1, 0, 0, 0, 0, 0, 0))):
        ack, _ = command(gcs, cmd, p)
        assert ack.result == M.MAV_RESULT_ACCEPTED, cmd
        v = recv(gcs, "AUTOPILOT_VERSION", 5, lambda m: m.get_srcComponent() == 191)
        # PARAM_ENCODE_BYTEWISE (16, "PARAM_UNION" in this pymavlink), not
        # PARAM_ENCODE_C_CAST (4096).
        assert v.capabilities & 16 and not v.capabilities & 4096, v.capabilities
    # A clean restart keeps the value.
    assert rig.daemon.stop() == 0
    rig.start_daemon(log="daemon2.log")
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    assert math.isclose(read_param(gcs, "ZETA_KP_X").param_value, new, rel_tol=1e-6)
    # SIGKILL right after an answered set: nothing lost, file intact.
    ans, _ = set_param(gcs, "FS_LINK_TO", 0.75)
    assert math.isclose(ans.param_value, 0.75)
    rig.daemon.p.send_signal(signal.SIGKILL)
    rig.daemon.p.wait(5)
    rig.start_daemon(log="daemon3.log")
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    assert math.isclose(read_param(gcs, "FS_LINK_TO").param_value, 0.75)
    assert math.isclose(read_param(gcs, "ZETA_KP_X").param_value, new, rel_tol=1e-6)
    rig.daemon.stop()
    # A damaged file refuses the start, naming the file and line.
    pfile = rig.tmp / "state" / "aeromanip.params"
    text = pfile.read_text()
    pfile.write_text(text.replace("0.75", "0.95"))
    r = subprocess.run(rig.daemon_args(), capture_output=True, text=True, cwd=REPO, timeout=20)
    assert r.returncode != 0
    assert str(pfile) in r.stderr and "checksum" in r.stderr, r.stderr


def drain(conn):
    """Empty a socket a test left unread, so its receive buffer (small
    datagrams cost ~1 kB each in the kernel) has room for the answer."""
    while conn.recv_match(blocking=False) is not None:
        pass


def test_routing_serves_every_peer_and_addresses_only_the_target(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    port_in = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port_in}", f"udpout:127.0.0.1:{rig.gcs_port}"])
    listener = rig.connect_gcs()  # on the udpout endpoint, never writes
    recv(listener, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "the daemon up")
    a = gcs_peer(port_in, 255)
    b = gcs_peer(port_in, 254)
    alive = lambda: (heartbeats(a), heartbeats(b))
    try:
        for peer in (a, b, listener):
            # Everyone sees the FCU through the daemon, and the companion's telemetry.
            recv(peer, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, "the FCU's heartbeat", tick=alive)
            recv(peer, "DEBUG_FLOAT_ARRAY", 10, lambda m: m.get_srcComponent() == 191 and m.name == "EE_STATE", "the end-effector state", tick=alive)
        # A's heartbeat reaches B and the listener, never A itself.
        recv(b, "HEARTBEAT", 5, lambda m: m.get_srcSystem() == 255, "peer A's heartbeat at B", tick=alive)
        recv(listener, "HEARTBEAT", 5, lambda m: m.get_srcSystem() == 255, "peer A's heartbeat at the listener", tick=alive)
        end = time.monotonic() + 2
        while time.monotonic() < end:
            alive()
            m = a.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            assert m is None or m.get_srcSystem() != 255, "a peer's own message came back"
        # A command for the FCU from A: the FCU answers, only A hears it.
        drain(a)
        a.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = recv(a, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM, tick=alive)
        assert ack.result == M.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == 1 and ack.target_system == 255
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            heartbeats(b)
            m = b.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            assert m is None or m.command != M.MAV_CMD_COMPONENT_ARM_DISARM, "B got A's answer"
        # Slowing a stream the control loop runs on is refused by the companion,
        # not forwarded; the FCU was asked, so only the reason comes back (the
        # companion answers no command addressed to another component).
        drain(a)
        a.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, 1e6, 0, 0, 0, 0, 0)
        why = recv(a, ["COMMAND_ACK", "STATUSTEXT"], 5,
                   lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL
                   or m.get_type() == "STATUSTEXT" and "message 30" in m.text, tick=alive)
        assert why.get_type() == "STATUSTEXT" and why.get_srcComponent() == 191, why
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            m = a.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            assert m is None or m.command != M.MAV_CMD_SET_MESSAGE_INTERVAL, m
        # The companion's own answers go to who asked.
        drain(b)
        b.mav.command_long_send(1, 191, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        v = recv(b, "AUTOPILOT_VERSION", 5, lambda m: m.get_srcComponent() == 191, tick=alive)
        assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        # A ground station claiming to be the vehicle (or a loop bringing its
        # frames back) is dropped, not forwarded: B never sees it.
        spoof = gcs_peer(port_in, 1, component=1)
        for _ in range(5):
            spoof.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            alive()
            m = b.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            assert m is None or m.type != M.MAV_TYPE_GCS or m.get_srcSystem() != 1, "a spoofed vehicle frame was forwarded"
        spoof.close()
        # Link statistics: frames in and out on the FCU link (L0).
        rx = recv(listener, "NAMED_VALUE_INT", 12, lambda m: m.name == "L0RX" and m.value > 0, "L0RX")
        assert rx.value > 0
    finally:
        a.close()
        b.close()
    rig.daemon.stop()
    # With forwarding off the companion serves only itself.
    rig.start_daemon(extra=("--no-forward",), log="daemon-noforward.log")
    recv(listener, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "the companion")
    end = time.monotonic() + 3
    while time.monotonic() < end:
        m = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3)
        assert m is None or m.get_srcComponent() == 191, "an FCU message was forwarded"


def count_by_sender(peers, seconds, tick):
    """Messages each peer receives in `seconds`, by (component, type, name),
    with pymavlink's loss count (mav_loss) started afresh."""
    for peer in peers:
        drain(peer)
        peer.mav_loss = peer.mav_count = 0
    seen = {p: {} for p in peers}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        tick()
        for peer in peers:
            m = peer.recv_match(blocking=True, timeout=0.005)
            while m is not None:
                key = (m.get_srcComponent(), m.get_type(), getattr(m, "name", ""))
                seen[peer][key] = seen[peer].get(key, 0) + 1
                m = peer.recv_match(blocking=False)
    return seen


def test_two_ground_stations_see_no_link_loss_on_thinned_streams_and_private_replies(rig_factory):
    """Ground stations count loss from sequence numbers (pymavlink's mav_loss is
    MAVProxy's "link loss"). The FCU's control-rate streams are thinned toward
    them and the companion answers one peer at a time: neither may open gaps."""
    rig = rig_factory()
    rig.start_sitl()
    port_in = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port_in}"])
    a, b = gcs_peer(port_in, 255), gcs_peer(port_in, 254)
    alive = lambda: (heartbeats(a), heartbeats(b))
    try:
        for peer in (a, b):
            recv(peer, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, "the FCU's heartbeat", tick=alive)
            recv(peer, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "the companion's heartbeat", tick=alive)
        asked = [0]

        def tick():
            alive()
            if asked[0] < 40:
                # Answers for A alone: B must not see them as gaps in 191's sequence.
                a.mav.command_long_send(1, 191, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
                asked[0] += 1

        seen = count_by_sender((a, b), 6, tick)
        for peer, name in ((a, "A"), (b, "B")):
            counts = seen[peer]
            # The FCU sends ATTITUDE at 250 Hz; a ground station gets it thinned.
            att = counts.get((1, "ATTITUDE", ""), 0)
            assert 20 < att < 6 * 60, (name, att)
            assert counts.get((191, "DEBUG_FLOAT_ARRAY", "EE_STATE"), 0) > 20, (name, counts)
            assert peer.mav_count > 250 and peer.mav_loss == 0, (name, peer.mav_loss, peer.mav_count)
        assert seen[a].get((191, "COMMAND_ACK", ""), 0) >= 30 and seen[b].get((191, "COMMAND_ACK", ""), 0) == 0
    finally:
        a.close()
        b.close()


def test_each_peer_sets_its_own_rates_with_set_message_interval_to_the_companion(rig_factory):
    """SET_MESSAGE_INTERVAL addressed to 191 sets the asking peer's rate for a
    message, the FCU's or the companion's; the other peer is unaffected, and
    neither sees a gap in the sequence."""
    rig = rig_factory()
    rig.start_sitl()
    port_in = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port_in}"])
    a, b = gcs_peer(port_in, 255), gcs_peer(port_in, 254)
    alive = lambda: (heartbeats(a), heartbeats(b))
    try:
        for peer in (a, b):
            recv(peer, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, "the FCU's heartbeat", tick=alive)
        # A: ATTITUDE at 2 Hz, the end-effector state at 1 Hz, LOCAL_POSITION_NED off.
        for msg_id, interval_us in ((30, 5e5), (350, 1e6), (32, -1)):
            ack, texts = command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us, 0, 0, 0, 0, 0))
            assert ack.result == M.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == 191, (msg_id, ack, texts)
        ack, texts = command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, (float("nan"), 1e6, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_DENIED and any("no message id" in t for t in texts), (ack, texts)
        seen = count_by_sender((a, b), 5, alive)
        att = lambda p: seen[p].get((1, "ATTITUDE", ""), 0)
        ee = lambda p: seen[p].get((191, "DEBUG_FLOAT_ARRAY", "EE_STATE"), 0)
        pos = lambda p: seen[p].get((1, "LOCAL_POSITION_NED", ""), 0)
        assert 7 <= att(a) <= 12 and att(b) >= 40, (att(a), att(b))
        assert 3 <= ee(a) <= 6 and ee(b) >= 20, (ee(a), ee(b))
        assert pos(a) == 0 and pos(b) >= 40, (pos(a), pos(b))
        for peer in (a, b):
            assert peer.mav_loss == 0, peer.mav_loss
        # 0 gives A its default back.
        ack, _ = command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, (32, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_ACCEPTED
        recv(a, "LOCAL_POSITION_NED", 5, what="LOCAL_POSITION_NED again", tick=alive)
    finally:
        a.close()
        b.close()


def test_pymavlinks_set_mode_reaches_the_px4_whenever_it_is_called(rig_factory):
    """pymavlink's set_mode(name) picks PX4 or ArduPilot from the latest
    HEARTBEAT of the vehicle's system, any component: the companion's own
    heartbeat goes just ahead of the FCU's, in the same datagram, so that it
    is never the latest once the script has read what arrived."""
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1)
    for i in range(8):
        # At different points between the heartbeats.
        end = time.monotonic() + 0.13 * (i + 1)
        while time.monotonic() < end:
            gcs.recv_match(blocking=True, timeout=0.02)
        while gcs.recv_match(blocking=False) is not None:
            pass
        want = "POSCTL" if i % 2 == 0 else "LOITER"
        assert gcs.field("HEARTBEAT", "autopilot") == M.MAV_AUTOPILOT_PX4, i
        gcs.set_mode(want)
        recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1 and mavutil.mode_string_v10(m) == want, f"mode {want}")
    # Ours is never left the latest: each is followed at once by the FCU's
    # (CI once read ours, ended its wait and found ours the latest).
    beats = []
    end = time.monotonic() + 6
    while time.monotonic() < end:
        m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == 1:
            beats.append((time.monotonic(), m.get_srcComponent()))
    ours = [i for i, (_, c) in enumerate(beats) if c == 191]
    assert len(ours) >= 4, beats
    for i in ours[:-1] if ours[-1] == len(beats) - 1 else ours:
        assert beats[i + 1][1] == 1, (i, beats)


RADIO_57600 = 57600 / 10  # bytes/s a 57600-baud 8N1 telemetry radio carries


def traffic(conn, seconds, tick=None):
    """Bytes per second at one ground station, by sender and message."""
    by = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if tick is not None:
            tick()
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is None or m.get_type() == "BAD_DATA":
            continue
        key = f"{m.get_srcSystem()}:{m.get_srcComponent()} {m.get_type()}"
        if m.get_type() in ("DEBUG_VECT", "NAMED_VALUE_INT", "DEBUG_FLOAT_ARRAY"):
            key += f" {m.name}"
        by[key] = by.get(key, 0) + len(m.get_msgbuf())
    return {k: v / seconds for k, v in by.items()}


def print_traffic(phase, rates):
    total = sum(rates.values())
    print(f"\n{phase}: {total:.0f} B/s = {100 * total / RADIO_57600:.0f} % of 57600 baud, "
          f"{100 * total / (2 * RADIO_57600):.0f} % of 115200")
    for k, v in sorted(rates.items(), key=lambda kv: -kv[1]):
        print(f"  {v:8.1f} B/s  {k}")
    return total


def test_the_default_ground_station_stream_fits_a_57600_baud_radio_with_40_percent_headroom(rig_factory):
    """The bandwidth bench: bytes/s by message at the GCS port, idle and
    flying a trajectory (run with -s to see the table)."""
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    alive = lambda: heartbeats(gcs)
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, tick=alive)
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1, tick=alive)
    idle = print_traffic("idle", traffic(gcs, 10, alive))
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED, "hovering", tick=alive)
    ack, _ = command(gcs, M.MAV_CMD_MISSION_START)
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), ack
    flying = traffic(gcs, 10, alive)
    assert any("EE_REF" in k for k in flying), sorted(flying)
    flight = print_traffic("tracking", flying)
    for phase, total in (("idle", idle), ("tracking", flight)):
        assert total < 0.6 * RADIO_57600, f"{phase}: {total:.0f} B/s, over 60 % of a 57600-baud radio"
    # The instrument panel still moves: attitude and position at 10 Hz, the end-effector at 5 Hz.
    assert flying["1:1 ATTITUDE"] > 40 * 8 and flying["1:1 LOCAL_POSITION_NED"] > 40 * 8
    assert flying["1:191 DEBUG_FLOAT_ARRAY EE_STATE"] > 84 * 4


FTP_ACK, FTP_NAK = 128, 129
FTP_NAK_EOF, FTP_NAK_NOT_FOUND, FTP_NAK_PROTECTED = 6, 10, 9


class Ftp:
    """A MAVLink FTP client over pymavlink (mavlink.io/en/services/ftp.html)."""

    def __init__(self, conn):
        self.conn, self.seq = conn, 0

    def __call__(self, opcode, path=b"", session=0, offset=0, data=None, size=None, timeout=5):
        body = path if data is None else data
        head = struct.pack("<HBBBBBBI", self.seq, session, opcode, len(body) if size is None else size, 0, 0, 0, offset)
        self.conn.mav.file_transfer_protocol_send(0, 1, 191, list((head + body).ljust(251, b"\0")))
        want = (self.seq + 1) & 0xFFFF
        self.seq = (self.seq + 2) & 0xFFFF
        m = recv(self.conn, "FILE_TRANSFER_PROTOCOL", timeout,
                 lambda m: m.get_srcComponent() == 191 and struct.unpack_from("<H", bytes(m.payload))[0] == want,
                 f"the FTP answer to opcode {opcode}")
        raw = bytes(m.payload)
        seq, sess, op, n, req, burst, _, off = struct.unpack_from("<HBBBBBBI", raw)
        return op, sess, off, raw[12:12 + n]

    def download(self, path):
        op, session, _, data = self(4, path)  # OpenFileRO
        assert op == FTP_ACK, (path, data)
        size = struct.unpack("<I", data[:4])[0]
        got = b""
        while True:
            op, _, off, data = self(5, session=session, offset=len(got), size=239)  # ReadFile
            if op == FTP_NAK:
                assert data[0] == FTP_NAK_EOF, data
                break
            assert off == len(got)
            got += data
        self(1, session=session)  # TerminateSession
        return size, got

    def upload(self, path, content):
        op, session, _, data = self(6, path)  # CreateFile
        assert op == FTP_ACK, (path, data)
        for at in range(0, len(content), 200):
            op, _, _, data = self(7, session=session, offset=at, data=content[at:at + 200])  # WriteFile
            assert op == FTP_ACK, data
        assert self(1, session=session)[0] == FTP_ACK


def test_mavlink_ftp_lists_downloads_a_tlog_uploads_a_trajectory_and_stays_in_its_directories(rig_factory):
    import zlib
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    # The FCU's tlog has been flushed a few times (once a second).
    wait_for(lambda: any(p.stat().st_size > 20_000 for p in (rig.tmp / "daemon").glob("fcu-*.tlog")), 20, "an FCU tlog")
    ftp = Ftp(gcs)
    # What QGroundControl and MAVProxy ask first is refused at once: they fall back to the
    # parameter protocol without their ~11 s wait.
    t0 = time.monotonic()
    op, _, _, data = ftp(4, b"@PARAM/param.pck")
    assert (op, data[0]) == (FTP_NAK, FTP_NAK_NOT_FOUND) and time.monotonic() - t0 < 1.0
    op, _, _, data = ftp(3, b"/")  # ListDirectory
    assert op == FTP_ACK and data.split(b"\0")[:3] == [b"Dlogs", b"Dparams", b"Dtrajectories"], data
    op, _, _, data = ftp(3, b"/logs")
    logs = [e[1:].split(b"\t")[0].decode() for e in data.split(b"\0") if e.startswith(b"F")]
    tlog = next(n for n in logs if n.startswith("fcu-") and n.endswith(".tlog"))
    size, got = ftp.download(f"/logs/{tlog}".encode())
    on_disk = (rig.tmp / "daemon" / tlog).read_bytes()
    # The tlog grows while it is read: what came is its beginning, byte for byte.
    assert len(got) >= size > 0 and on_disk[:len(got)] == got
    set_param(gcs, "ZETA_KP_X", 5.5)  # the parameter file exists once a value is set
    size, got = ftp.download(b"/params/aeromanip.params")
    assert got == (rig.tmp / "state" / "aeromanip.params").read_bytes()
    # A trajectory up, checked by the server's CRC32 and on disk.
    content = (REPO / "config" / "trajectories" / "helix.toml").read_bytes().replace(b'name = "helix"', b'name = "uploaded"')
    assert b'name = "uploaded"' in content
    ftp.upload(b"/trajectories/uploaded.toml", content)
    ftp.upload(b"/trajectories/broken.toml", b"this is = not [a trajectory\n")
    assert (rig.tmp / "state" / "trajectories" / "uploaded.toml").read_bytes() == content
    op, _, _, data = ftp(14, b"/trajectories/uploaded.toml")  # CalcFileCRC32
    assert op == FTP_ACK and struct.unpack("<I", data[:4])[0] == zlib.crc32(content)
    # Nothing outside: no escape, no write where only reading is allowed.
    for path in (b"/logs/../state/signing.replay", b"/params/signing.replay", b"/../etc/passwd"):
        op, _, _, data = ftp(4, path)
        assert (op, data[0]) == (FTP_NAK, FTP_NAK_NOT_FOUND), path
    op, _, _, data = ftp(6, f"/logs/{tlog}".encode())
    assert (op, data[0]) == (FTP_NAK, FTP_NAK_PROTECTED)
    assert (rig.tmp / "daemon" / tlog).stat().st_size > 0
    # At the next start the upload is offered after the configured trajectories (USER_1
    # lists and selects it); the broken one is left out, said so, and stops nothing.
    rig.daemon.stop()
    rig.start_daemon(log="daemon-uploads.log")
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "the daemon again")
    assert "uploaded trajectory left out" in rig.daemon.text() and "broken.toml" in rig.daemon.text()
    ack, texts = command(gcs, M.MAV_CMD_USER_1, (-1, 0, 0, 0, 0, 0, 0), after_ack=1.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert any("traj 2: uploaded" in t for t in texts), texts
    ack, texts = command(gcs, M.MAV_CMD_USER_1, (2, 0, 0, 0, 0, 0, 0))
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack, texts)
    ack, _ = command(gcs, M.MAV_CMD_USER_1, (3, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED


def test_commands_set_servo_select_trajectory_request_message_and_retries(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 1)
    # Manual joint pulse on the ground: channel 0 (joint 1) to 1600 µs.
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_SERVO, (0, 1600, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    angle = (1600 - 500.0) / 636.62
    est = recv(gcs, "DEBUG_VECT", 10, lambda m: m.name == "JOINT_EST" and abs(m.x - angle) < 1e-3, "joint 1 at the pulse")
    assert abs(est.x - angle) < 1e-3
    ack, texts = command(gcs, M.MAV_CMD_DO_SET_SERVO, (0, 3000, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_SERVO, (9, 1500, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_SERVO, (2, 1500, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    # USER_1: list, then a retry of the list is answered but not run again.
    gcs.mav.command_long_send(1, 191, M.MAV_CMD_USER_1, 0, -1, 0, 0, 0, 0, 0, 0)
    gcs.mav.command_long_send(1, 191, M.MAV_CMD_USER_1, 1, -1, 0, 0, 0, 0, 0, 0)
    acks, listed = [], []
    end = time.monotonic() + 3
    while time.monotonic() < end:
        m = gcs.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.3)
        if m is None:
            continue
        if m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_USER_1:
            acks.append(m.result)
        elif m.get_type() == "STATUSTEXT" and "traj 0:" in m.text:
            listed.append(m.text)
    assert acks == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_ACCEPTED], acks
    assert len(listed) == 1, listed
    # Select trajectory 1: it is the TRAJ_INDEX parameter.
    # Select trajectory 1: it is the TRAJ_INDEX parameter, answered once saved.
    ack, _ = command(gcs, M.MAV_CMD_USER_1, (1, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_IN_PROGRESS
    final = recv(gcs, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_USER_1 and m.result != M.MAV_RESULT_IN_PROGRESS)
    assert final.result == M.MAV_RESULT_ACCEPTED
    assert param_number(read_param(gcs, "TRAJ_INDEX")) == 1
    assert "TRAJ_INDEX 1" in (rig.tmp / "state" / "aeromanip.params").read_text()
    ack, _ = command(gcs, M.MAV_CMD_USER_1, (7, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED
    # REQUEST_MESSAGE: AUTOPILOT_VERSION and the end-effector state; unknown ones denied, and so
    # is ODOMETRY, which the companion never sends (clients would take it for the vehicle's).
    ack, _ = command(gcs, M.MAV_CMD_REQUEST_MESSAGE, (148, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    recv(gcs, "AUTOPILOT_VERSION", 5, lambda m: m.get_srcComponent() == 191)
    ack, _ = command(gcs, M.MAV_CMD_REQUEST_MESSAGE, (350, 0, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    for absent in (42, 331):
        ack, _ = command(gcs, M.MAV_CMD_REQUEST_MESSAGE, (absent, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_DENIED, absent
    assert "not run again" in rig.daemon.text()


def _euler(q):
    """(roll, pitch, yaw) of a [w, x, y, z] quaternion, ZYX."""
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _quat(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def _ee_array(gcs, name, cond=lambda d: True, timeout=5, what=None):
    """The data of the companion's next DEBUG_FLOAT_ARRAY `name` (EE_STATE, EE_REF) with cond(data)."""
    m = recv(gcs, "DEBUG_FLOAT_ARRAY", timeout, lambda m: m.get_srcComponent() == 191 and m.name == name and cond(m.data), what)
    return m.data


def _ee_ned(gcs):
    return tuple(_ee_array(gcs, "EE_STATE")[0:3])


def test_streamed_targets_move_the_end_effector_and_unreachable_ones_are_refused(rig_factory):
    rig = rig_factory(lockstep=True)
    rig.start_sitl()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(gcs, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
    recv(gcs, "COMMAND_ACK", 120, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED, "hovering")
    # The telemetry runs on the wall clock and this SITL at ~16x: at the default
    # 5 Hz a 1.5 s move would be one or two samples. At 100 Hz it is dozens.
    assert math.isclose(set_param(gcs, "TEL_GCS_HZ", 100.0)[0].param_value, 100.0)
    x0, y0, z0 = _ee_ned(gcs)
    goal = (x0 + 0.3, y0 - 0.2, z0 - 0.15)  # north, west, up
    mask = 0b0000_1111_1111_1000  # position only
    end = time.monotonic() + 60
    reached = None
    speeds = []
    sent = 0.0
    while time.monotonic() < end:
        if time.monotonic() - sent > 0.1:
            gcs.mav.set_position_target_local_ned_send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, mask, *goal, 0, 0, 0, 0, 0, 0, 0, 0)
            sent = time.monotonic()
        m = recv(gcs, "DEBUG_FLOAT_ARRAY", 5, lambda m: m.get_srcComponent() == 191)
        if m.name == "EE_REF":
            speeds.append(math.sqrt(m.data[7] ** 2 + m.data[8] ** 2 + m.data[9] ** 2))
        elif m.name == "EE_STATE" and math.dist(m.data[0:3], goal) < 0.03:
            reached = tuple(m.data[0:3])
            break
    assert reached is not None, f"end-effector did not reach {goal}"
    # The path was smooth: the reference never moved faster than TGT_SPEED (0.3 m/s).
    assert speeds and max(speeds) <= 0.3 * 1.01 and max(speeds) > 0.05, max(speeds or [0])
    _ee_array(gcs, "EE_REF", lambda d: math.dist(d[0:3], goal) < 1e-3, 20, "the reference at the goal")
    # Stream stops: the last target is held.
    recv(gcs, "STATUSTEXT", 20, lambda m: "target stream stopped" in m.text, "the hold")
    for _ in range(20):
        assert math.dist(_ee_ned(gcs), goal) < 0.05
    # An orientation target: the end-effector turns 10° in yaw (NED/FRD quaternion in).
    roll, pitch, yaw = _euler(_ee_array(gcs, "EE_STATE")[3:7])
    want = _quat(roll, pitch, yaw + math.radians(10))
    turned = None
    end = time.monotonic() + 60
    while time.monotonic() < end:
        gcs.mav.set_attitude_target_send(0, 1, 191, 0b0000_0111, want, 0, 0, 0, 0.5)
        y = _euler(_ee_array(gcs, "EE_STATE")[3:7])[2]
        if abs(math.remainder(y - (yaw + math.radians(10)), 2 * math.pi)) < math.radians(1):
            turned = y
            break
    assert turned is not None, "the end-effector did not turn to the streamed orientation"
    assert math.dist(_ee_ned(gcs), goal) < 0.05, "the position target was kept"
    # Underground: refused, and the vehicle stays.
    gcs.mav.set_position_target_local_ned_send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, mask, x0, y0, 2.0, 0, 0, 0, 0, 0, 0, 0, 0)
    recv(gcs, "STATUSTEXT", 10, lambda m: "target refused" in m.text, "the refusal")
    assert math.dist(_ee_ned(gcs), goal) < 0.05
    # Away from the trajectory's start, MISSION_START would jump: denied. The arm is the σ loop's.
    ack, texts = command(gcs, M.MAV_CMD_MISSION_START)
    assert ack.result == M.MAV_RESULT_DENIED
    ack, _ = command(gcs, M.MAV_CMD_DO_SET_SERVO, (0, 1600, 0, 0, 0, 0, 0))
    assert ack.result == M.MAV_RESULT_DENIED
    # A nominal inertia is the observers' model: not changed in the air. The
    # answer is the value in force, and the reason is told.
    mn = read_param(gcs, "ZETA_MN_X").param_value
    ans, texts = set_param(gcs, "ZETA_MN_X", mn * 1.5)
    assert math.isclose(ans.param_value, mn, rel_tol=1e-6), (ans.param_value, mn)
    if not any("ground" in t for t in texts):
        recv(gcs, "STATUSTEXT", 3, lambda m: "ground" in m.text, "the in-flight refusal's reason")
    assert math.isclose(read_param(gcs, "ZETA_MN_X").param_value, mn, rel_tol=1e-6)
    ack, _ = command(gcs, M.MAV_CMD_NAV_LAND)
    assert ack.result == M.MAV_RESULT_IN_PROGRESS


def test_signing_accepts_signed_drops_unsigned_wrong_and_replayed(rig_factory, tmp_path):
    key = bytes(range(1, 33))
    kfile = tmp_path / "signing.key"
    kfile.write_text(key.hex() + "\n")
    rig = rig_factory()
    rig.start_sitl()
    port = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port}"], extra=("--signing-key-file", str(kfile), "--signing", "require"))
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    gcs.setup_signing(key, sign_outgoing=True, link_id=1)
    try:
        # The daemon signs what it sends: pymavlink (which now drops unsigned frames) hears it.
        hb = recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "a signed companion heartbeat", tick=lambda: heartbeats(gcs))
        assert hb.get_signed()
        ack, _ = command(gcs, M.MAV_CMD_REQUEST_MESSAGE, (148, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_ACCEPTED
        # Raw frames from the ground station's own socket (so answers come back to it).
        send_raw = lambda b: gcs.port.sendto(b, gcs.destination_addr)
        ask = lambda mav: mav.command_long_send(1, 191, M.MAV_CMD_USER_1, 0, -1, 0, 0, 0, 0, 0, 0)
        # Unsigned and wrongly signed commands: ignored (no ACK).
        unsigned = io.BytesIO()
        mavlink2.MAVLink(unsigned, srcSystem=255, srcComponent=190).command_long_send(1, 191, M.MAV_CMD_USER_1, 0, -1, 0, 0, 0, 0, 0, 0)
        send_raw(unsigned.getvalue())
        ts = int((time.time() - 1420070400) * 1e5)
        send_raw(signed_frame(bytes(32), 255, 2, ts, ask))
        end = time.monotonic() + 2
        while time.monotonic() < end:
            m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            assert m is None or m.command != M.MAV_CMD_USER_1, "an unsigned or badly signed command was run"
        # A correctly signed frame is run once; the same bytes again are a replay.
        good = signed_frame(key, 255, 3, ts + 100, ask)
        send_raw(good)
        recv(gcs, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_USER_1, "the signed command's ACK")
        send_raw(good)
        # The same bytes from another address are still a replay.
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other.sendto(good, gcs.destination_addr)
        other.close()
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            assert m is None or m.command != M.MAV_CMD_USER_1, "a replayed frame was run"
        sig = recv(gcs, "NAMED_VALUE_INT", 12, lambda m: m.name == "L1SIG" and m.value >= 4, "4 rejections counted on the GCS link")
        assert sig.value >= 4
    finally:
        gcs.close()
    before_stop = int((time.time() - 1420070400) * 1e5)
    assert rig.daemon.stop() == 0
    saved = int((rig.tmp / "state" / "signing.timestamp").read_text())
    assert saved >= before_stop


def test_the_demo_tlogs_read_back_with_the_setpoints_and_telemetry(tmp_path):
    out = tmp_path / "demo"
    gcs_port = free_port()
    r = subprocess.run([str(BIN / "aeromanip"), "demo", "--out", str(out), "--gcs", f"udpout:127.0.0.1:{gcs_port}"],
                       capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    fcu_logs = sorted(out.glob("fcu-*.tlog"))
    gcs_logs = sorted(out.glob("gcs0-*.tlog"))
    assert fcu_logs and gcs_logs
    seen = {}
    for f in fcu_logs:
        log = mavutil.mavlink_connection(str(f))
        while True:
            m = log.recv_match()
            if m is None:
                break
            seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    assert seen.get("SET_ATTITUDE_TARGET", 0) > 10_000, seen
    assert seen.get("HIGHRES_IMU", 0) > 10_000 and seen.get("ATTITUDE", 0) > 10_000
    log = mavutil.mavlink_connection(str(gcs_logs[0]))
    ee = log.recv_match(type="DEBUG_FLOAT_ARRAY")
    assert ee is not None and ee.get_srcComponent() == 191
    # And the stock tool reads it.
    dump = subprocess.run([str(REPO / ".venv" / "bin" / "mavlogdump.py"), "--types", "SET_ATTITUDE_TARGET", str(fcu_logs[0])],
                          capture_output=True, text=True, timeout=300)
    assert dump.returncode == 0 and "SET_ATTITUDE_TARGET" in dump.stdout[:5000]


def test_signing_policy_per_endpoint_passphrase_allow_list_and_no_laundering(rig_factory, tmp_path):
    """From a config file: a passphrase key, a `require` endpoint, an
    `accept_unsigned` one, and an allow-list."""
    import hashlib
    strict, lax = free_port(), free_port()
    cfg = vehicle_config(tmp_path, [
        ('gcs = ["udpout:127.0.0.1:14550"]',
         f'gcs = ["udpin:127.0.0.1:{strict}", {{ address = "udpin:127.0.0.1:{lax}", signing = "accept_unsigned" }}]'),
        ('# passphrase = "…"', 'passphrase = "correct-horse-battery"'),
        ("allowed_systems = []", "allowed_systems = [255, 250]"),
    ])
    rig = rig_factory()
    rig.start_sitl()
    args = rig.daemon_args(gcs=[])
    # --gcs from daemon_args would replace the file's endpoints: drop them.
    i = args.index("--gcs")
    del args[i:i + 2]
    from conftest import Proc
    rig.daemon = Proc([args[0], "--config", str(cfg)] + args[1:], rig.tmp / "daemon.log")
    key = hashlib.sha256(b"correct-horse-battery").digest()
    s = mavutil.mavlink_connection(f"udpout:127.0.0.1:{strict}", source_system=255, source_component=190)
    s.setup_signing(key, sign_outgoing=True, link_id=1)
    u = mavutil.mavlink_connection(f"udpout:127.0.0.1:{lax}", source_system=250, source_component=190)
    x = mavutil.mavlink_connection(f"udpout:127.0.0.1:{strict}", source_system=254, source_component=190)
    x.setup_signing(key, sign_outgoing=True, link_id=2)
    alive = lambda: (heartbeats(s), heartbeats(u), heartbeats(x))
    try:
        # The passphrase key (SHA-256, as pymavlink and MAVProxy derive it) works.
        recv(s, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191 and m.get_signed(), "a signed heartbeat on the strict endpoint", tick=alive)
        # The lax endpoint serves an unsigned peer.
        recv(u, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 191, "the companion on the lax endpoint", tick=alive)
        # System 254 is not on the allow-list: it is never admitted, so hears nothing.
        end = time.monotonic() + 2
        while time.monotonic() < end:
            alive()
            assert x.recv_match(blocking=True, timeout=0.2) is None, "a system off the allow-list was served"
        # The unsigned peer's broadcasts reach the FCU (its link is off) but are
        # not signed into the strict endpoint.
        end = time.monotonic() + 2
        while time.monotonic() < end:
            alive()
            m = s.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            assert m is None or m.get_srcSystem() != 250, "an unsigned frame was laundered into a require link"
        drop = recv(s, "NAMED_VALUE_INT", 12, lambda m: m.name == "L1DROP" and m.value > 0, "allow-list drops counted", tick=alive)
        assert drop.value > 0
    finally:
        for c in (s, u, x):
            c.close()


def test_a_ground_station_behind_the_fcu_is_served_there_by_the_ground_station_rules(rig_factory, tmp_path):
    """PX4 forwarding a telemetry radio to its companion port: the ground
    station's frames reach the daemon on the FCU link, and meet the same
    signing rules as on a ground-station endpoint."""
    key = bytes(range(7, 39))
    kfile = tmp_path / "signing.key"
    kfile.write_text(key.hex())
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{free_port()}"], extra=("--signing-key-file", str(kfile), "--signing", "require"))
    radio = mavutil.mavlink_connection(f"udpout:127.0.0.1:{rig.fcu_port}", source_system=245, source_component=190)
    try:
        alive = lambda: heartbeats(radio)
        # Give the daemon time to learn the vehicle on the FCU link.
        recv(radio, "HEARTBEAT", 20, lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1, "the FCU's heartbeat", tick=alive)
        # Unsigned from behind the FCU: the ground-station policy (require) drops it.
        end = time.monotonic() + 2
        while time.monotonic() < end:
            alive()
            radio.mav.param_request_read_send(1, 191, b"ZETA_KP_X", -1)
            m = radio.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.3)
            assert m is None, "an unsigned request from behind the FCU was served"
        assert "frame from behind the FCU dropped" in rig.daemon.text()
        # Answers come back under the FCU link's own policy (off here): unsigned.
        radio.setup_signing(key, sign_outgoing=True, link_id=3, allow_unsigned_callback=lambda mav, msg_id: True)
        radio.mav.param_request_read_send(1, 191, b"ZETA_KP_X", -1)
        pv = recv(radio, "PARAM_VALUE", 5, lambda m: m.param_id == "ZETA_KP_X", "PARAM_VALUE through the FCU link",
                  tick=lambda: (alive(), radio.mav.param_request_read_send(1, 191, b"ZETA_KP_X", -1)))
        assert pv.get_srcComponent() == 191
        radio.mav.command_long_send(1, 191, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        ack = recv(radio, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE, tick=alive)
        assert ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == 245
        recv(radio, "AUTOPILOT_VERSION", 5, lambda m: m.get_srcComponent() == 191, tick=alive)
        # Its telemetry is not sent this way, so asking for it is denied, with the reason.
        radio.mav.command_long_send(1, 191, M.MAV_CMD_REQUEST_MESSAGE, 0, 350, 0, 0, 0, 0, 0, 0)
        ack = recv(radio, "COMMAND_ACK", 5, lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE, tick=alive)
        assert ack.result == M.MAV_RESULT_DENIED and ack.target_system == 245
        recv(radio, "STATUSTEXT", 5, lambda m: "message 350" in m.text, "the reason", tick=alive)
        # The companion's telemetry still never goes to the FCU.
        end = time.monotonic() + 2
        while time.monotonic() < end:
            alive()
            m = radio.recv_match(type=["DEBUG_FLOAT_ARRAY", "ODOMETRY", "DEBUG_VECT", "NAMED_VALUE_INT"], blocking=True, timeout=0.2)
            assert m is None, f"telemetry reached the FCU link: {m}"
    finally:
        radio.close()
