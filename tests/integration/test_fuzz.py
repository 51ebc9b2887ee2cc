"""A hostile peer against the running daemon (issue 13): random datagrams,
valid frames with hostile contents for every message the daemon handles,
MAVLink 1 and 2, from an unsigned peer of a network endpoint and, with
values that are not numbers or out of range, from a trusted loopback peer.
Nothing may change: no panic, the state, the parameters, a continuous
heartbeat, bounded memory. Seeded."""

import math
import random
import time

from conftest import command, free_port, heartbeats, key_file, mavutil, recv, wait_for
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

M = mavutil.mavlink


class Sink:
    """A file-like the pymavlink encoders write one frame into."""

    def __init__(self):
        self.frames = []

    def write(self, b):
        self.frames.append(bytes(b))


def rss_kb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def all_params(conn, timeout=15):
    conn.mav.param_request_list_send(1, 191)
    got, count = {}, None
    end = time.monotonic() + timeout
    while time.monotonic() < end and (count is None or len(got) < count):
        heartbeats(conn)
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.3)
        if m is not None and m.get_srcComponent() == 191:
            count = m.param_count
            got[m.param_id] = m.param_value
    assert count is not None and len(got) == count, (count, len(got))
    return got


# Not numbers, or beyond every range: what a trusted peer may send here
# without rightly changing anything. The watcher adds plausible values.
NOT_NUMBERS = [float("nan"), float("inf"), float("-inf"), 1e38, -1e38, 3.4e38]
PLAUSIBLE = NOT_NUMBERS + [-1.0, 0.0, -0.0, 0.5, 1.0, 2.0, 1500.0, 65535.0]
# Commands whose parameters matter; NAV_TAKEOFF/LAND/MISSION_START ignore
# theirs, so from a trusted peer they would rightly act.
PARAMETRISED = [M.MAV_CMD_DO_GRIPPER, M.MAV_CMD_DO_PAUSE_CONTINUE, M.MAV_CMD_DO_SET_SERVO,
                M.MAV_CMD_USER_1, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_SET_MESSAGE_INTERVAL]


def hostile_frames(rng, mav, names, any_command):
    """One burst of frames with hostile contents, through encoder `mav`."""
    values = PLAUSIBLE if any_command else NOT_NUMBERS
    w = lambda: rng.choice(values)
    cmd = rng.randrange(0, 65536) if any_command else rng.choice(PARAMETRISED)
    target = rng.choice([(1, 191), (1, 1), (0, 0), (1, 0), (0, 191)])
    mav.command_long_send(*target, cmd, rng.randrange(256), *[w() for _ in range(7)])
    if hasattr(mav, "command_int_send"):
        mav.command_int_send(*target, rng.randrange(256), cmd, 0, 0, w(), w(), w(), w(),
                             rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), w())
    name = rng.choice(names).encode()
    mav.param_set_send(1, rng.choice([191, 0, 1]), name, w(), rng.choice([M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT32, 7, 0, 255]))
    mav.param_request_read_send(1, 191, name, rng.randrange(-32768, 32768))
    if hasattr(mav, "set_attitude_target_send"):
        mav.set_attitude_target_send(0, 1, 191, rng.randrange(256), [w(), w(), w(), w()], w(), w(), w(), w())
    mav.set_position_target_local_ned_send(0, 1, 191, rng.randrange(256), rng.randrange(65536), w(), w(), w(), w(), w(), w(), w(), w(), w(), w(), w())
    mav.heartbeat_send(rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.randrange(2**32), rng.randrange(256))
    if hasattr(mav, "setup_signing_send"):
        mav.setup_signing_send(1, rng.choice([191, 1, 0]), bytes(rng.randrange(256) for _ in range(32)), rng.randrange(2**48))


def test_a_hostile_peer_changes_nothing_and_the_heartbeat_goes_on(rig_factory, tmp_path):
    key = bytes(range(40, 72))
    kfile = key_file(tmp_path, key)
    rig = rig_factory()
    rig.start_sitl()
    net, local = free_port(), free_port()
    rig.start_daemon(gcs=[f"udpout:127.0.0.1:{rig.gcs_port}", f"udpin:0.0.0.0:{net}", f"udpin:127.0.0.1:{local}"],
                     extra=("--signing-key-file", str(kfile), "--signing", "accept_unsigned"))
    op = rig.connect_gcs()
    recv(op, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    wait_for(lambda: command(op, M.MAV_CMD_NAV_LAND)[0].result == M.MAV_RESULT_DENIED, 20, "the FCU heard, on the ground")
    before = all_params(op)
    rss0 = rss_kb(rig.daemon.p.pid)
    rng = random.Random(13)
    names = list(before) + ["", "X" * 16, "ZETA_KP_X\x00junk"]
    sinks = {}
    for who, port in (("watcher", net), ("local", local)):
        s = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=rng.randrange(2, 250), source_component=190)
        sinks[who] = s
    encoders = []
    for version in (mavlink1, mavlink2):
        sink = Sink()
        encoders.append((sink, version.MAVLink(sink, srcSystem=77, srcComponent=190)))
    sent = {"watcher": 0, "local": 0, "random": 0}
    gaps, last_hb = [], time.monotonic()
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        for who, sock in sinks.items():
            sink, mav = rng.choice(encoders)
            sink.frames.clear()
            # The watcher may send anything; the trusted peer only values
            # that are not numbers or out of range.
            hostile_frames(rng, mav, names, any_command=(who == "watcher"))
            for f in sink.frames:
                sock.port.sendto(f, sock.destination_addr)
                sent[who] += 1
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            if rng.random() < 0.5 and sink.frames:
                # A valid frame with flipped bytes, or glued to garbage.
                f = bytearray(rng.choice(sink.frames))
                f[rng.randrange(len(f))] ^= 1 + rng.randrange(255)
                junk = junk[: rng.randrange(len(junk) + 1)] + bytes(f)
            sock.port.sendto(junk, sock.destination_addr)
            sent["random"] += 1
        while (m := op.recv_match(blocking=False)) is not None:
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191:
                now = time.monotonic()
                gaps.append(now - last_hb)
                last_hb = now
                assert m.custom_mode == 0, f"state {m.custom_mode} under fuzz"
        # About 250 frames/s a peer: under a network peer's 300/s, so the
        # hostile frames reach the handlers rather than the flood limit.
        time.sleep(0.03)
    assert rig.daemon.p.poll() is None, "the daemon died"
    hb = recv(op, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 191)
    assert hb.custom_mode == 0
    after = all_params(op)
    changed = {k: (before[k], after.get(k)) for k in before
               if not (after.get(k) == before[k] or (math.isnan(before[k]) and math.isnan(after.get(k, 0))))}
    assert not changed, changed
    fcu = recv(op, "HEARTBEAT", 3, lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1)
    assert not fcu.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "the FCU was armed"
    rss1 = rss_kb(rig.daemon.p.pid)
    worst_gap = max(gaps) if gaps else float("inf")
    print(f"fuzz 10 s: {sent} sent; companion heartbeat worst gap {worst_gap:.2f} s; RSS {rss0} -> {rss1} kB")
    assert worst_gap < 2.0, gaps
    assert rss1 < rss0 * 1.5 + 2048, (rss0, rss1)
    for s in sinks.values():
        s.close()
