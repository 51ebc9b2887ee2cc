"""Issue 13's security defects, each shown against the running daemon with
pymavlink peers on real UDP sockets: the secure default, keygen, the
read-only rule for unsigned network peers, the policy while the companion
flies, SET_MESSAGE_INTERVAL guards, udpout's single peer, one persisted
replay table, peer admission under spoofing, and the paced parameter list."""

import hashlib
import io
import math
import re
import socket
import subprocess
import time

from conftest import BIN, command, free_port, heartbeats, key_file, mavutil, recv, signed_frame, wait_for
from pymavlink.dialects.v20 import common as mavlink2

M = mavutil.mavlink


def signed_peer(port, key, system=255, link_id=1):
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system, source_component=190)
    c.setup_signing(key, sign_outgoing=True, link_id=link_id, allow_unsigned_callback=lambda mav, msg_id: True)
    heartbeats(c, every=0)
    return c


def unsigned_peer(port, system=250):
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system, source_component=190)
    heartbeats(c, every=0)
    return c


def drained(conn):
    """A peer kept alive and read empty: a socket nobody reads fills up, and
    the kernel then drops the answer a test waits for."""
    heartbeats(conn)
    while conn.recv_match(blocking=False) is not None:
        pass


def keygen(tmp_path, passphrase=None):
    kfile = tmp_path / "signing.key"
    args = [str(BIN / "aeromanip"), "keygen", "--out", str(kfile)]
    if passphrase:
        args += ["--passphrase", passphrase]
    out = subprocess.run(args, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    phrase = re.search(r"^    (\S+)$", out.stdout, re.M).group(1)
    return kfile, phrase, out.stdout


def test_a_network_endpoint_needs_a_key_keygen_gives_one_and_insecure_is_said_aloud(rig_factory, tmp_path):
    rig = rig_factory()
    port = free_port()
    # No key, an endpoint on every interface: refused at start, saying how to fix it.
    p = subprocess.run(rig.daemon_args(gcs=[f"udpin:0.0.0.0:{port}"]), capture_output=True, text=True, timeout=30)
    assert p.returncode != 0
    assert "daemon.gcs[0]" in p.stderr and "0.0.0.0" in p.stderr, p.stderr
    assert "aeromanip keygen" in p.stderr and "insecure" in p.stderr, p.stderr
    # keygen: a private key file, and a passphrase a ground station signs with.
    kfile, phrase, printed = keygen(tmp_path)
    assert (kfile.stat().st_mode & 0o777) == 0o600
    assert f"signing key {phrase}" in printed, printed
    rig.start_daemon(gcs=[f"udpin:0.0.0.0:{port}"], extra=("--signing-key-file", str(kfile)))
    gcs = signed_peer(port, hashlib.sha256(phrase.encode()).digest())
    stranger = unsigned_peer(port)
    try:
        hb = recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "a signed heartbeat",
                  tick=lambda: (heartbeats(gcs), heartbeats(stranger)))
        assert hb.get_signed()
        ack, _ = command(gcs, M.MAV_CMD_REQUEST_MESSAGE, (148, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_ACCEPTED
        # The default policy there is `require`: the unsigned stranger hears nothing.
        assert stranger.recv_match(blocking=True, timeout=1.0) is None
    finally:
        gcs.close()
        stranger.close()
    assert rig.daemon.stop() == 0
    # insecure = true (here --insecure): it starts, and says so in the log and to each peer.
    port2 = free_port()
    rig.start_daemon(gcs=[f"udpin:0.0.0.0:{port2}"], extra=("--insecure",), log="insecure.log")
    peer = unsigned_peer(port2)
    try:
        recv(peer, "STATUSTEXT", 20, lambda m: "insecure, any peer commands" in m.text, "the insecure warning",
             tick=lambda: heartbeats(peer))
        # ... and there an unsigned peer does command (the trajectory list).
        ack, texts = command(peer, M.MAV_CMD_USER_1, (-1, 0, 0, 0, 0, 0, 0))
        assert ack.result == M.MAV_RESULT_ACCEPTED, (ack, texts)
    finally:
        peer.close()
    assert "insecure: anyone who reaches this endpoint commands the vehicle" in rig.daemon.text()


def _no_answer(conn, commands, within, tick):
    """Read for `within` s: no COMMAND_ACK for `commands` may come from
    anyone (the FCU would have answered one that reached it); returns the
    STATUSTEXTs seen."""
    texts = []
    end = time.monotonic() + within
    while time.monotonic() < end:
        tick()
        m = conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.1)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        else:
            assert m.command not in commands, f"answered: {m}"
    return texts


def _fcu_heartbeat(conn):
    return recv(conn, "HEARTBEAT", 5, lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1, "the FCU's heartbeat")


def test_unsigned_network_peers_only_read_and_nobody_changes_the_flight_while_the_companion_flies(rig_factory, tmp_path):
    key = bytes(range(3, 35))
    kfile = key_file(tmp_path, key)
    rig = rig_factory()
    rig.start_sitl()
    net = free_port()
    # The operator on loopback; a network endpoint whose unsigned peers are let in to watch.
    rig.start_daemon(gcs=[f"udpout:127.0.0.1:{rig.gcs_port}", f"udpin:0.0.0.0:{net}"],
                     extra=("--signing-key-file", str(kfile), "--signing", "accept_unsigned"))
    op = rig.connect_gcs()
    watcher = unsigned_peer(net)
    signed = signed_peer(net, key, system=240, link_id=5)
    alive = lambda: (drained(watcher), drained(signed))
    try:
        recv(op, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
        wait_for(lambda: command(op, M.MAV_CMD_NAV_TAKEOFF)[0].result == M.MAV_RESULT_IN_PROGRESS, 30, "takeoff under way")
        recv(op, "COMMAND_ACK", 60, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED,
             "hovering", tick=alive)
        # The watcher reads: heartbeats, parameters.
        keep = lambda: (heartbeats(watcher), drained(signed))
        drained(watcher)
        recv(watcher, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191, tick=keep)
        watcher.mav.param_request_read_send(1, 191, b"ZETA_KP_X", -1)
        recv(watcher, "PARAM_VALUE", 5, lambda m: m.param_id == "ZETA_KP_X", "a parameter read by the watcher", tick=keep)
        # ... but commands nothing. For the FCU: a forced disarm and a mode
        # change as COMMAND_LONG, COMMAND_INT, broadcast, MAVLink 1 and SET_MODE.
        # The FCU would answer them; nobody does (the companion answers no
        # command addressed to another component), and they are counted.
        from pymavlink.dialects.v10 import common as mavlink1
        v1 = io.BytesIO()
        mavlink1.MAVLink(v1, srcSystem=250, srcComponent=190).command_long_send(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        sends = [
            lambda: watcher.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
            lambda: watcher.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0),
            lambda: watcher.mav.command_int_send(1, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0, 1, 3, 0, 0, 0, 0, 0),
            lambda: watcher.mav.command_long_send(0, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
            lambda: watcher.port.sendto(v1.getvalue(), watcher.destination_addr),
            lambda: watcher.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16),
        ]
        drained(watcher)
        texts = []
        for send in sends:
            send()
            texts += _no_answer(watcher, [M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE], 0.7, keep)
        assert any("unsigned peer, read-only" in t for t in texts), texts
        # For the companion: a landing is answered DENIED; a parameter set changes nothing.
        ack, _ = command(watcher, M.MAV_CMD_NAV_LAND, target_component=191)
        assert ack.result == M.MAV_RESULT_DENIED, ack
        watcher.mav.param_set_send(1, 191, b"ZETA_KP_X", 1.0, M.MAV_PARAM_TYPE_REAL32)
        # A signed peer may command, but not change the flight under the companion.
        alive()
        signed.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
        texts = _no_answer(signed, [M.MAV_CMD_DO_SET_MODE], 1.0, lambda: (heartbeats(signed), drained(watcher)))
        assert any("companion flies" in t for t in texts), texts
        # Nobody slows the FCU's heartbeat or sends a message id that is not one.
        for p1, why in ((0, "message 0: the companion sets its rate"), (float("nan"), "is not an id")):
            drained(op)
            op.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, p1, -1, 0, 0, 0, 0, 0)
            texts = _no_answer(op, [M.MAV_CMD_SET_MESSAGE_INTERVAL], 1.0, alive)
            assert any(why in t for t in texts), (p1, texts)
        # Through all of it: still armed, in OFFBOARD, hovering.
        drained(op)
        hb = _fcu_heartbeat(op)
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and (hb.custom_mode >> 16) & 0xFF == 6, hb
        zeta = recv(op, "PARAM_VALUE", 5, lambda m: m.param_id == "ZETA_KP_X",
                    tick=lambda: op.mav.param_request_read_send(1, 191, b"ZETA_KP_X", -1))
        assert zeta.param_value != 1.0
        pol = recv(op, "NAMED_VALUE_INT", 12, lambda m: m.name == "L2POL" and m.value >= 8, "refusals counted", tick=alive)
        print(f"refused on the network endpoint: {pol.value}")
        # The signed peer lands it: the companion's own command is its to give.
        drained(signed)
        ack, _ = command(signed, M.MAV_CMD_NAV_LAND)
        assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), ack
    finally:
        for c in (watcher, signed):
            c.close()


def test_a_udpout_endpoint_hears_only_its_ground_station(rig_factory):
    rig = rig_factory()
    rig.start_daemon()
    gcs = rig.connect_gcs()
    try:
        recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
        daemon_addr = next(iter(gcs.clients))
        # Another socket writes to the daemon's sending port: not the ground station.
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        buf = io.BytesIO()
        mavlink2.MAVLink(buf, srcSystem=200, srcComponent=190).command_long_send(1, 191, M.MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
        for _ in range(5):
            stranger.sendto(buf.getvalue(), daemon_addr)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            assert m is None or m.command != M.MAV_CMD_USER_1, "a stranger's command was run"
        stranger.close()
        # The ground station itself is heard.
        ack, _ = command(gcs, M.MAV_CMD_USER_1)
        assert ack.command == M.MAV_CMD_USER_1
        # SETUP_SIGNING (MAVProxy's `signing setup`) is refused aloud, not
        # dropped in silence: keys are set on the companion's disk.
        gcs.mav.setup_signing_send(1, 191, bytes(32), 0)
        recv(gcs, "STATUSTEXT", 5, lambda m: "SETUP_SIGNING refused: use aeromanip keygen" in m.text, "the refusal said")
        wait_for(lambda: "reason=\"setup_signing\"" in rig.daemon.text() or "reason=setup_signing" in rig.daemon.text(), 5, "the refusal logged")
    finally:
        gcs.close()


def _user1(key, system, link_id, timestamp):
    """A signed USER_1 command for the companion (answered with an ACK)."""
    return signed_frame(key, system, link_id, timestamp,
                        lambda mav: mav.command_long_send(1, 191, M.MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0))


def _acks_user1(conn, within):
    end = time.monotonic() + within
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == M.MAV_CMD_USER_1:
            return True
    return False


def test_a_signed_frame_is_run_once_across_endpoints_and_restarts(rig_factory, tmp_path):
    key = bytes(range(9, 41))
    kfile = key_file(tmp_path, key)
    rig = rig_factory()
    a, b = free_port(), free_port()
    args = dict(gcs=[f"udpin:127.0.0.1:{a}", f"udpin:127.0.0.1:{b}"], extra=("--signing-key-file", str(kfile)))
    rig.start_daemon(**args)
    pa = mavutil.mavlink_connection(f"udpout:127.0.0.1:{a}", source_system=255, source_component=190)
    pb = mavutil.mavlink_connection(f"udpout:127.0.0.1:{b}", source_system=255, source_component=190)
    # Two links of one ground station: one link id each, as the spec asks.
    for c, link in ((pa, 1), (pb, 2)):
        c.setup_signing(key, sign_outgoing=True, link_id=link, allow_unsigned_callback=lambda mav, msg_id: True)
    ts = int((time.time() - 1420070400) * 1e5)
    frame = _user1(key, 255, 7, ts)
    try:
        wait_for(lambda: (heartbeats(pa, 0), heartbeats(pb, 0), pa.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2))[2],
                 20, "the daemon up")
        pa.port.sendto(frame, pa.destination_addr)
        assert _acks_user1(pa, 5), "the signed frame was not run the first time"
        # (Its ACKs go to system 255 on both endpoints: read them off pb first.)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            pb.recv_match(blocking=True, timeout=0.1)
        pb.port.sendto(frame, pb.destination_addr)
        assert not _acks_user1(pb, 1.5), "the frame replayed on the other endpoint was run"
    finally:
        pa.close()
        pb.close()
    assert rig.daemon.stop() == 0
    assert (rig.tmp / "state" / "signing.replay").exists()
    # A restart within the 60 s new-stream window: still a replay.
    rig.start_daemon(log="daemon2.log", **args)
    pa = mavutil.mavlink_connection(f"udpout:127.0.0.1:{a}", source_system=255, source_component=190)
    pa.setup_signing(key, sign_outgoing=True, link_id=1, allow_unsigned_callback=lambda mav, msg_id: True)
    try:
        wait_for(lambda: (heartbeats(pa, 0), pa.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2))[1], 20, "the daemon up again")
        pa.port.sendto(frame, pa.destination_addr)
        assert not _acks_user1(pa, 1.5), "the frame replayed after a restart was run"
        # The same stream, later: run (so the check above could have passed).
        pa.port.sendto(_user1(key, 255, 7, ts + 1000), pa.destination_addr)
        assert _acks_user1(pa, 5)
    finally:
        pa.close()
    assert "Replay" in rig.daemon.text()


def test_spoofed_peers_do_not_lock_out_a_signed_ground_station_and_a_flood_is_held_to_a_rate(rig_factory, tmp_path):
    key = bytes(range(20, 52))
    kfile = key_file(tmp_path, key)
    rig = rig_factory()
    port = free_port()
    # A network endpoint (loopback peers are this computer's and not rate-limited).
    rig.start_daemon(gcs=[f"udpin:0.0.0.0:{port}"], extra=("--signing-key-file", str(kfile), "--signing", "accept_unsigned"))
    spoofers = [unsigned_peer(port, system=100 + i) for i in range(40)]
    chatter = lambda: [heartbeats(s, every=0.2) for s in spoofers]
    gcs = None
    try:
        # Up once any spoofer is served: which 32 the table takes depends on
        # where in a round of heartbeats the daemon's socket opened.
        def anyone_served():
            chatter()
            time.sleep(0.05)
            return any(sp.recv_match(type="HEARTBEAT", blocking=False) is not None for sp in spoofers)
        wait_for(anyone_served, 20, "the daemon up")
        # The table is full: 32 spoofers are served, 8 are not.
        served = set()
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            chatter()
            for i, sp in enumerate(spoofers):
                while (m := sp.recv_match(blocking=False)) is not None:
                    if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191:
                        served.add(i)
            time.sleep(0.05)
        assert len(served) == 32, len(served)
        gcs = signed_peer(port, key)
        recv(gcs, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 191 and m.get_signed(), "the signed ground station served",
             tick=lambda: (chatter(), heartbeats(gcs)))
        # A served peer floods (20 frames a datagram, 4000 in a second): past
        # its burst it is held to its rate, counted. (Unsigned frames from
        # the station's own address: the endpoint accepts them.)
        buf = io.BytesIO()
        mav = mavlink2.MAVLink(buf, srcSystem=255, srcComponent=190)
        for _ in range(20):
            mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for i in range(200):
            gcs.port.sendto(buf.getvalue(), gcs.destination_addr)
            time.sleep(0.005)
        flood = recv(gcs, "NAMED_VALUE_INT", 12, lambda m: m.name == "L1FLOOD" and m.value > 1000, "the flood counted",
                     tick=lambda: heartbeats(gcs))
        print(f"spoofers 40, signed station served; flood frames dropped: {flood.value}")
    finally:
        for s in spoofers + ([gcs] if gcs else []):
            s.close()


def test_a_parameter_list_flood_neither_delays_a_set_nor_multiplies(rig_factory):
    rig = rig_factory()
    port = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port}"])
    flooder = unsigned_peer(port, system=251)
    gcs = unsigned_peer(port, system=255)
    try:
        recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, tick=lambda: heartbeats(gcs))
        start = time.monotonic()
        late = []
        value = 0.5
        while time.monotonic() - start < 4.0:
            flooder.mav.param_request_list_send(1, 191)
            if len(late) < 3 and time.monotonic() - start > 1.0 + len(late):
                value += 0.25
                sent = time.monotonic()
                gcs.mav.param_set_send(1, 191, b"ZETA_KP_X", value, M.MAV_PARAM_TYPE_REAL32)
                recv(gcs, "PARAM_VALUE", 5, lambda m: m.param_id == "ZETA_KP_X" and math.isclose(m.param_value, value, rel_tol=1e-6),
                     "the set answered during the flood")
                late.append(time.monotonic() - sent)
            time.sleep(0.04)
        print(f"PARAM_SET answered during a 25/s PARAM_REQUEST_LIST flood in {[round(x, 3) for x in late]} s")
        assert max(late) < 1.0, late
        log = rig.daemon.text()
        # One list per requester every 2 s: about 100 requests, 2 or 3 lists.
        lists = log.count("parameter list requested")
        print(f"lists sent for ~100 PARAM_REQUEST_LIST in 4 s: {lists}")
        assert 1 <= lists <= 3, lists
    finally:
        flooder.close()
        gcs.close()
