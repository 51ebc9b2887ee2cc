"""The daemon flying the real PX4 autopilot (SITL with SIH), pymavlink as the
ground station on the daemon's GCS link, and a second pymavlink on PX4's own
ground-station link as the independent witness of what the vehicle does.
Skipped, with the reason, where no PX4 build is available."""

import json
import math
import signal
import subprocess
import time

import pytest

from conftest import BIN, Proc, command, free_port, mavutil, recv, wait_for
import px4 as px4mod

M = mavutil.mavlink
BUILD = px4mod.px4_build()
pytestmark = pytest.mark.skipif(BUILD is None, reason=px4mod.skip_reason())


@pytest.fixture(scope="session")
def px4_dir(tmp_path_factory):
    return px4mod.runnable(BUILD, tmp_path_factory.mktemp("px4-build"))


# The default tuning, and the one for SIH's arm-less vehicle that the
# accuracy test flies (config/gains/px4_sih.toml: stiffer, and observers on
# PX4's velocity; its take-offs tilted to 16° where the default's stay
# under 11°, and a kill -9 in its hover once left 32°: the take-off cycles
# and the kill in hover fly the default).
DEFAULT_GAINS = "gains/rate_mode.toml"
PX4_GAINS = "gains/px4_sih.toml"


class Px4Rig:
    """PX4 SITL, an SSC-32 on a pty, the daemon, and two ground stations."""

    def __init__(self, tmp, px4_dir, params=None):
        self.tmp = tmp
        self.px4 = px4mod.Px4(px4_dir, tmp / "px4", params)
        self.ssc32 = None
        self.daemon = None
        self.gcs_port = free_port()
        self.gcs = None
        self.witness = None
        self.daemons = 0
        # Take-offs the daemon gave up safely (and that were asked again).
        self.abandoned = []

    def start(self, daemon_extra=(), gains=DEFAULT_GAINS):
        # Every daemon of this rig (a restarted one too) flies these gains.
        self.gains = gains
        self.px4.start()
        self.ssc32, self.servo = px4mod.start_ssc32(self.tmp, BIN)
        self.witness = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.px4.gcs_port}", source_system=254)
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255,
                                              source_component=190)
        self.start_daemon(daemon_extra)
        self.sys = self.px4.n + 1
        recv(self.gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191 and m.get_srcSystem() == self.sys,
             "the companion's heartbeat with PX4's system id")
        return self

    def start_daemon(self, extra=()):
        self.daemons += 1
        args = [str(BIN / "aeromanip"), "run", "--fcu", f"udpin:127.0.0.1:{self.px4.onboard_port}",
                "--gcs", f"udpout:127.0.0.1:{self.gcs_port}", "--servo-port", str(self.servo),
                "--log-dir", str(self.tmp / f"daemon{self.daemons}"), "--state-dir", str(self.tmp / "state"),
                "--gains", self.gains]
        self.daemon = Proc(args + list(extra), self.tmp / f"daemon{self.daemons}.log")
        return self.daemon

    def command(self, cmd, params=(0,) * 7, **kw):
        # While the test watched PX4's own link, this socket filled up; a
        # full receive buffer would drop the answer: read the backlog first.
        self.drain()
        return command(self.gcs, cmd, params, target_system=self.sys, **kw)

    def drain(self):
        while self.gcs.recv_match(blocking=False) is not None:
            pass

    def state(self, timeout=2.0):
        """The companion's supervisor state, from its heartbeat's custom mode
        (docs/mavlink.md)."""
        hb = recv(self.gcs, "HEARTBEAT", timeout, lambda m: m.get_srcComponent() == 191)
        return hb.custom_mode

    def wait_state(self, name, timeout):
        want = STATES[name]
        return wait_for(lambda: self.state() == want, timeout, f"companion state {name}")

    def close(self):
        for c in (self.gcs, self.witness):
            if c is not None:
                c.close()
        for p in (self.daemon, self.ssc32):
            if p is not None:
                p.stop()
        self.px4.close()


# The companion heartbeat's custom_mode per supervisor state (docs/mavlink.md).
STATES = {"IDLE": 0, "TAKING_OFF": 1, "HOVERING": 2, "TRACKING": 3, "HOLDING": 4, "LANDING": 5, "FAILSAFE": 6}


@pytest.fixture
def px4_rig(tmp_path, px4_dir):
    rigs = []

    def make(params=None):
        r = Px4Rig(tmp_path, px4_dir, params)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


class Witness:
    """PX4's attitude and state as PX4's own ground-station link reports them."""

    def __init__(self, conn):
        self.conn = conn
        self.max_tilt = 0.0
        self.armed = None
        self.landed_state = None
        self.z = None
        self.custom_mode = None
        self.ekf = None
        self.truth0 = None
        self.truth_up = None
        # (EKF − SIH truth) NED samples: how far PX4's own estimate is off.
        self.errors = []
        # SIH's ground truth (PX4's GROUND_TRUTH stream, HIL_STATE_QUATERNION);
        # PX4's address is known once something came from it.
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        if hb is not None:
            conn.mav.command_long_send(hb.get_srcSystem(), 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 1e5,
                                       0, 0, 0, 0, 0)

    def pump(self, duration):
        end = time.monotonic() + duration
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            t = m.get_type()
            if t == "ATTITUDE":
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(m.roll) * math.cos(m.pitch)))))
                self.max_tilt = max(self.max_tilt, tilt)
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = m.custom_mode
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = m.landed_state
            elif t == "LOCAL_POSITION_NED":
                self.z = -m.z
                self.ekf = (m.x, m.y, m.z)
            elif t == "HIL_STATE_QUATERNION" and self.ekf is not None:
                self.truth0 = self.truth0 or (m.lat, m.lon, m.alt)
                la, lo, al = self.truth0
                north = (m.lat - la) * 1e-7 * 111319.5
                east = (m.lon - lo) * 1e-7 * 111319.5 * math.cos(math.radians(la * 1e-7))
                down = -(m.alt - al) * 1e-3
                self.truth_up = -down
                self.errors.append(tuple(e - x for e, x in zip(self.ekf, (north, east, down))))

    def estimate_error(self):
        """PX4's estimate against SIH's truth (m): horizontal RMS, vertical
        RMS and worst vertical, about their first difference (the EKF's
        origin is not where the truth starts)."""
        if len(self.errors) < 10:
            return None
        e0 = self.errors[0]
        d = [tuple(a - b for a, b in zip(e, e0)) for e in self.errors]
        h = math.sqrt(sum(x * x + y * y for x, y, _ in d) / len(d))
        v = math.sqrt(sum(z * z for _, _, z in d) / len(d))
        return round(h, 3), round(v, 3), round(max(abs(z) for _, _, z in d), 3)

    def until(self, pred, timeout, what):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.1)
            if pred(self):
                return
        raise AssertionError(f"timed out after {timeout} s waiting for {what} (witness: tilt "
                             f"{self.max_tilt:.1f}°, armed {self.armed}, landed {self.landed_state}, z {self.z})")


def ee_rms(csv_path, states=("HOVERING",), after=2.0):
    """RMS end-effector error (m) over the rows in `states`, `after` s into
    each visit, from the daemon's log: the measured q (PX4's estimate, the
    joints as commanded) through `aeromanip fk`, against the reference."""
    rows = []
    header = None
    entered = {}
    for line in csv_path.read_text().splitlines():
        f = line.split(",")
        if header is None:
            header = f
            continue
        r = dict(zip(header, f))
        st = r["state"]
        t = float(r["t"])
        if st not in states or r["xe_ref"] == "":
            entered.pop(st, None)
            continue
        t0 = entered.setdefault(st, t)
        if t - t0 >= after:
            rows.append(r)
    assert rows, f"no rows in {states} in {csv_path}"
    qs = "\n".join(json.dumps({"q": [float(r[k]) for k in ("x", "y", "z", "psi", "theta", "phi", "th1", "th2")]})
                   for r in rows)
    out = subprocess.run([str(BIN / "aeromanip"), "fk"], input=qs, capture_output=True, text=True, check=True)
    err2 = []
    for r, line in zip(rows, out.stdout.splitlines()):
        p = json.loads(line)["p_e"]
        ref = [float(r[k]) for k in ("xe_ref", "ye_ref", "ze_ref")]
        err2.append(sum((a - b) ** 2 for a, b in zip(p, ref)))
    return math.sqrt(sum(err2) / len(err2)), len(err2)


# Why the daemon gives a take-off up, safely: it lands (and PX4 disarms).
ABANDONED = ("impact: landing", "take-off abandoned")


def _takeoff_once(rig, w):
    """None on HOVERING; the daemon's reason when it gave the take-off up
    and landed; AssertionError for anything else."""
    # Right after PX4's boot the companion may not have its streams yet:
    # "temporarily rejected" is asked again, as a user would.
    end = time.monotonic() + 20
    while True:
        ack, texts = rig.command(M.MAV_CMD_NAV_TAKEOFF)
        if ack.result != M.MAV_RESULT_TEMPORARILY_REJECTED or time.monotonic() > end:
            break
        w.pump(0.5)
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack, texts)
    w.max_tilt = 0.0
    seen = rig.daemon.text().count(" WARN ")
    end = time.monotonic() + 40
    while time.monotonic() < end:
        w.pump(0.2)
        s = rig.state(1.0)
        if s == STATES["HOVERING"]:
            return None
        if s == STATES["TAKING_OFF"]:
            continue
        warns = [ln[ln.find("WARN"):][:160] for ln in rig.daemon.text().splitlines() if " WARN " in ln][seen:]
        why = (f"take-off ended in state {s}; daemon warnings {warns[-3:]}; PX4 z {w.z}, SIH height {w.truth_up}, "
               f"tilt {w.max_tilt:.1f}°, estimate error {w.estimate_error()}")
        if s in (STATES["LANDING"], STATES["IDLE"]) and any(a in x for x in warns for a in ABANDONED):
            # Given up and landing: it must end on the ground, disarmed, level.
            w.until(lambda w: w.armed is False, 40, "PX4 landed and disarmed after the abandoned take-off")
            rig.wait_state("IDLE", 10)
            assert w.max_tilt < 15.0, why
            return why
        raise AssertionError(why)
    raise AssertionError("no HOVERING within 40 s")


def takeoff_and_hover(rig, w, hover_for=3.0, retries=1):
    """Take off (asking again, as a user would, after a take-off the daemon
    gave up safely: against PX4 SIH about one in 25, when PX4's height
    estimate runs 0.4 m up during the lift-off while SIH's truth says the
    vehicle sits on the ground: the loop cuts the thrust and the vehicle
    knocks on the ground, an impact) and hover for `hover_for` s."""
    for attempt in range(retries + 1):
        why = _takeoff_once(rig, w)
        if why is None:
            w.pump(hover_for)
            return
        rig.abandoned.append(why)
        print(f"PX4 take-off given up safely, asked again: {why}")
    raise AssertionError(f"{retries + 1} take-offs given up: {rig.abandoned}")


def land(rig, w):
    ack, texts = rig.command(M.MAV_CMD_NAV_LAND)
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack, texts)
    w.until(lambda w: w.armed is False, 40, "PX4 landed and disarmed")
    rig.wait_state("IDLE", 10)


def wait_tracking_seconds(rig, w, seconds):
    # MISSION_START waits for the hover to settle at the start (DENIED with
    # the distance until then): asked again, as a user would.
    end = time.monotonic() + 15
    while True:
        ack, texts = rig.command(M.MAV_CMD_MISSION_START)
        if ack.result == M.MAV_RESULT_ACCEPTED or time.monotonic() > end:
            break
        w.pump(0.5)
    assert ack.result == M.MAV_RESULT_ACCEPTED, (ack.result, texts)
    w.max_tilt = 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        w.pump(0.2)
        assert rig.state(1.0) == STATES["TRACKING"], "left TRACKING"


def kill_daemon_and_watch(rig, w, seconds=3.0):
    """kill -9 the daemon; PX4's worst tilt over the next `seconds` and the
    mode it is in after."""
    rig.daemon.p.send_signal(signal.SIGKILL)
    rig.daemon.p.wait(5)
    w.max_tilt = 0.0
    w.pump(seconds)
    return w.max_tilt


def adopt_and_land(rig, w):
    """A new daemon finds the vehicle in the air and lands it on NAV_LAND."""
    rig.daemon.stop()
    # What the killed daemon sent is still queued: drain it, so that the
    # heartbeat below (and the reply address) is the new daemon's.
    rig.drain()
    rig.start_daemon()
    recv(rig.gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191, "the restarted companion")
    assert w.armed and w.z is not None and w.z > 0.5, "PX4 still in the air, holding"
    end = time.monotonic() + 20
    while True:
        ack, texts = rig.command(M.MAV_CMD_NAV_LAND)
        if ack.result != M.MAV_RESULT_TEMPORARILY_REJECTED or time.monotonic() > end:
            break
        w.pump(0.5)
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack.result, texts)
    w.until(lambda w: w.armed is False, 45, "PX4 landed and disarmed")
    rig.wait_state("IDLE", 10)


# Ten, as the issue asks. Runs before 2026-12-19 failed the fifth: an impact
# with PX4's estimate at 1.16 m. PX4's EKF on SIH is off from SIH's truth by
# up to 1.3 m in height (the witness prints it): a 1 m hover can meet the
# ground it thinks is a metre below; the impact check then lands.
CYCLES = int(__import__("os").environ.get("AEROMANIP_PX4_CYCLES", "10"))


def companion_texts(rig, want, timeout):
    """The companion's STATUSTEXTs until every string of `want` is among them."""
    seen = []
    end = time.monotonic() + timeout
    while time.monotonic() < end and not all(any(x in t for t in seen) for x in want):
        m = rig.gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 191:
            seen.append(m.text)
    assert all(any(x in t for t in seen) for x in want), (want, seen)
    return seen


def test_unsafe_px4_failsafe_parameters_are_reported_at_connect(px4_rig):
    # PX4's own defaults: 1 s of the last setpoint, then Position mode.
    rig = px4_rig({"COM_OF_LOSS_T": "1.0", "COM_OBL_RC_ACT": "0"}).start()
    seen = companion_texts(rig, ["COM_OF_LOSS_T=1 unsafe", "COM_OBL_RC_ACT=0 unsafe"], 20)
    print(f"PX4 defaults reported: {[t for t in seen if 'unsafe' in t]}")


def test_takeoff_hover_land_cycles_arm_into_offboard_and_stay_level(px4_rig):
    rig = px4_rig().start()
    companion_texts(rig, ["COM_OF_LOSS_T=0.3", "COM_OBL_RC_ACT=5 ok"], 20)
    w = Witness(rig.witness)
    tilts = []
    for cycle in range(CYCLES):
        try:
            takeoff_and_hover(rig, w)
        except AssertionError as e:
            raise AssertionError(f"cycle {cycle}: {e}; tilts before: {tilts}") from None
        tilts.append(round(w.max_tilt, 1))
        assert w.max_tilt < 15.0, f"cycle {cycle}: tilt {w.max_tilt:.1f}°; before: {tilts}"
        land(rig, w)
    rms, n = ee_rms(rig.tmp / "daemon1" / "daemon.csv")
    print(f"PX4 {CYCLES} cycles: take-off tilts {tilts} deg; given up safely and asked again: {len(rig.abandoned)}; "
          f"hover EE RMS {rms * 100:.2f} cm over {n} rows; "
          f"PX4's estimate vs SIH truth (horizontal RMS, vertical RMS, worst vertical, m): {w.estimate_error()}")
    # The second and later take-offs armed straight into OFFBOARD (PX4 goes
    # back to it after landing): each still had its ground phase.
    log = rig.daemon.text()
    # Every take-off had its ground phase and lifted off (an impact comes
    # after a lift-off; a take-off given up for no lift-off has none).
    lifted = log.count(" lift-off z=")
    assert lifted >= CYCLES, lifted
    # At most one take-off in five given up, each one safely.
    assert len(rig.abandoned) <= CYCLES // 5, rig.abandoned
    assert rms < CYCLES_EE_RMS, rms


# The default tuning's short hovers after each take-off (8–9 cm measured).
CYCLES_EE_RMS = 0.12
# With px4_sih.toml: the helix target (5 cm; 2.9–3.3 measured); its
# hover target is 3 cm, measured 3.0–3.2 cm over 20–30 s, asserted with
# the margin the run-to-run spread needs (docs/performance.md).
HOVER_EE_RMS = 0.04
HELIX_EE_RMS = 0.05
# Attitude mode flies the default tuning (rate_mode.toml): what it gives.
ATTITUDE_EE_RMS = 0.15


def test_hover_and_helix_accuracy_then_kill9_is_caught_by_px4_and_a_restarted_daemon_lands_it(px4_rig):
    rig = px4_rig().start(gains=PX4_GAINS)
    w = Witness(rig.witness)
    takeoff_and_hover(rig, w, hover_for=22.0)
    hover, n_hover = ee_rms(rig.tmp / "daemon1" / "daemon.csv")
    hover_tilt = w.max_tilt
    wait_tracking_seconds(rig, w, 15.0)
    helix_tilt = w.max_tilt
    rms, n = ee_rms(rig.tmp / "daemon1" / "daemon.csv", states=("TRACKING",), after=1.0)
    tilt = kill_daemon_and_watch(rig, w)
    print(f"PX4 ({PX4_GAINS}) hover: EE RMS {hover * 100:.2f} cm over {n_hover} rows, tilt {hover_tilt:.1f}°; "
          f"helix: EE RMS {rms * 100:.2f} cm over {n} rows, tilt {helix_tilt:.1f}°; "
          f"after kill -9: worst tilt {tilt:.1f}° in 3 s; estimate vs truth {w.estimate_error()}")
    assert tilt < 30.0
    assert hover < HOVER_EE_RMS, hover
    assert rms < HELIX_EE_RMS, rms
    adopt_and_land(rig, w)


def test_kill9_in_hover_then_a_restarted_daemon_adopts_and_lands(px4_rig):
    rig = px4_rig().start()
    w = Witness(rig.witness)
    takeoff_and_hover(rig, w, hover_for=3.0)
    tilt = kill_daemon_and_watch(rig, w)
    print(f"PX4 hover: after kill -9 worst tilt {tilt:.1f}° in 3 s")
    assert tilt < 30.0
    adopt_and_land(rig, w)


def test_sigterm_in_hover_hands_px4_to_its_hold_before_the_daemon_exits(px4_rig):
    rig = px4_rig().start()
    w = Witness(rig.witness)
    takeoff_and_hover(rig, w, hover_for=2.0)
    w.max_tilt = 0.0
    t0 = time.monotonic()
    assert rig.daemon.stop(signal.SIGTERM) == 0
    took = time.monotonic() - t0
    w.pump(3.0)
    print(f"PX4 SIGTERM in hover: daemon gone in {took:.2f} s, PX4 mode {w.custom_mode:#010x}, "
          f"worst tilt {w.max_tilt:.1f}° in 3 s")
    # The daemon flew on until PX4 reported AUTO.LOITER itself (not PX4's
    # offboard-loss failsafe after the setpoints stopped).
    assert "the FCU flies on its own" in rig.daemon.text(), rig.daemon.text()[-2000:]
    assert took < 4.0, took
    assert w.custom_mode == (4 << 16 | 3 << 24) and w.armed and w.z > 0.5, (w.custom_mode, w.armed, w.z)
    assert w.max_tilt < 15.0, w.max_tilt
    adopt_and_land(rig, w)


def test_attitude_mode_flies_point_to_point_and_lands(px4_rig):
    rig = px4_rig().start(["--actuation", "attitude"], gains="gains/rate_mode.toml")
    w = Witness(rig.witness)
    # The point-to-point (index 1), chosen on the ground: the take-off
    # climbs to its start.
    ack, texts = rig.command(M.MAV_CMD_USER_1, (1, 0, 0, 0, 0, 0, 0))
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack.result, texts)
    recv(rig.gcs, "COMMAND_ACK", 10, lambda m: m.command == M.MAV_CMD_USER_1 and m.result == M.MAV_RESULT_ACCEPTED,
         "the trajectory selected")
    takeoff_and_hover(rig, w, hover_for=2.0)
    assert w.max_tilt < 15.0, w.max_tilt
    wait_tracking_seconds(rig, w, 1.0)
    recv(rig.gcs, "STATUSTEXT", 60, lambda m: "trajectory complete" in m.text, "the end of the point-to-point")
    rms, n = ee_rms(rig.tmp / "daemon1" / "daemon.csv", states=("TRACKING",), after=0.5)
    print(f"PX4 attitude mode, point-to-point: EE RMS {rms * 100:.2f} cm over {n} rows, tilt {w.max_tilt:.1f}°")
    assert rms < ATTITUDE_EE_RMS, rms
    land(rig, w)


def test_px4_killed_in_flight_is_detected_and_readopted_after_restart(px4_rig):
    rig = px4_rig().start()
    w = Witness(rig.witness)
    takeoff_and_hover(rig, w, hover_for=1.0)
    rig.px4.kill()
    killed = time.monotonic()
    recv(rig.gcs, "STATUSTEXT", 5, lambda m: "FCU link lost" in m.text, "the companion's report")
    detected = time.monotonic() - killed
    assert detected < 1.0, detected
    assert rig.state() == STATES["FAILSAFE"]
    # PX4 comes back (on the ground: SIH restarts there); the companion
    # adopts it and can take off again.
    rig.px4.start()
    rig.wait_state("IDLE", 30)
    takeoff_and_hover(rig, w, hover_for=1.0)
    print(f"PX4 killed: detected in {detected:.2f} s; re-adopted and flew again")
    land(rig, w)
