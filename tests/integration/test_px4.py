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

    def start(self, daemon_extra=()):
        self.px4.start()
        self.ssc32, self.servo = px4mod.start_ssc32(self.tmp, BIN)
        self.witness = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.px4.gcs_port}", source_system=254)
        self.start_daemon(daemon_extra)
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255,
                                              source_component=190)
        self.sys = self.px4.n + 1
        recv(self.gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191 and m.get_srcSystem() == self.sys,
             "the companion's heartbeat with PX4's system id")
        return self

    def start_daemon(self, extra=()):
        self.daemons += 1
        args = [str(BIN / "aeromanip"), "run", "--fcu", f"udpin:127.0.0.1:{self.px4.onboard_port}",
                "--gcs", f"udpout:127.0.0.1:{self.gcs_port}", "--servo-port", str(self.servo),
                "--log-dir", str(self.tmp / f"daemon{self.daemons}"), "--state-dir", str(self.tmp / "state")]
        self.daemon = Proc(args + list(extra), self.tmp / f"daemon{self.daemons}.log")
        return self.daemon

    def command(self, cmd, params=(0,) * 7, **kw):
        return command(self.gcs, cmd, params, target_system=self.sys, **kw)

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
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = m.landed_state
            elif t == "LOCAL_POSITION_NED":
                self.z = -m.z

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


def takeoff_and_hover(rig, w, hover_for=3.0):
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
    end = time.monotonic() + 40
    while time.monotonic() < end:
        w.pump(0.2)
        s = rig.state(1.0)
        assert s in (STATES["TAKING_OFF"], STATES["HOVERING"]), f"take-off ended in state {s}"
        if s == STATES["HOVERING"]:
            break
    else:
        raise AssertionError("no HOVERING within 40 s")
    w.pump(hover_for)


def land(rig, w):
    ack, texts = rig.command(M.MAV_CMD_NAV_LAND)
    assert ack.result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS), (ack, texts)
    w.until(lambda w: w.armed is False, 40, "PX4 landed and disarmed")
    rig.wait_state("IDLE", 10)


def test_takeoff_hover_land_cycles_arm_into_offboard_and_stay_level(px4_rig):
    rig = px4_rig().start()
    w = Witness(rig.witness)
    tilts = []
    for cycle in range(3):
        takeoff_and_hover(rig, w)
        tilts.append(w.max_tilt)
        assert w.max_tilt < 15.0, f"cycle {cycle}: tilt {w.max_tilt:.1f}°"
        land(rig, w)
    rms, n = ee_rms(rig.tmp / "daemon1" / "daemon.csv")
    print(f"PX4 cycles: tilts {[round(t, 1) for t in tilts]} deg; hover EE RMS {rms * 100:.2f} cm over {n} rows")
