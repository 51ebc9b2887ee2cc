"""Real processes on free ports: the SITL and the daemon, with pymavlink as
the ground station. Every wait has a timeout; nothing sleeps blindly."""

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("AEROMANIP_BIN_DIR", REPO / "target" / "debug"))


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Proc:
    def __init__(self, args, log: Path, cwd=REPO, env=None, new_session=False):
        self.log_path = log
        self.log = open(log, "wb")
        self.p = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, cwd=cwd, env=env,
                                  start_new_session=new_session)

    def stop(self, sig=signal.SIGTERM, timeout=10.0, group=False):
        """`group`: the whole process group (a process started in its own session)."""
        def send(s):
            try:
                os.killpg(self.p.pid, s) if group else self.p.send_signal(s)
            except ProcessLookupError:
                pass
        if self.p.poll() is None or group:
            send(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                send(signal.SIGKILL)
                self.p.wait(5)
        if not self.log.closed:
            self.log.close()
        return self.p.returncode

    def text(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(errors="replace")


class Rig:
    """One SITL, one daemon and a ground station, all on their own ports."""

    def __init__(self, tmp: Path, lockstep: bool):
        self.tmp = tmp
        self.fcu_port = free_port()
        self.gcs_port = free_port()
        self.servo = tmp / "ssc32"
        self.lockstep = lockstep
        self.sitl = None
        self.daemon = None
        self.gcs = None

    def start_sitl(self, extra=(), config=None):
        config = config or REPO / "config" / "sitl.toml"
        args = [str(BIN / "aeromanip-sitl"), "run", "--config", str(config),
                "--fcu-address", f"127.0.0.1:{self.fcu_port}", "--servo-link", str(self.servo),
                "--out", str(self.tmp / "sitl")]
        if self.lockstep:
            args += ["--lockstep"]
        self.sitl = Proc(args + list(extra), self.tmp / "sitl.log")
        wait_for(lambda: self.servo.exists(), 20, "the SITL's pty link")

    def daemon_args(self, gcs=None, extra=()):
        gcs = gcs or [f"udpout:127.0.0.1:{self.gcs_port}"]
        args = [str(BIN / "aeromanip"), "run", "--fcu", f"udpin:127.0.0.1:{self.fcu_port}",
                "--servo-port", str(self.servo), "--log-dir", str(self.tmp / "daemon"),
                "--state-dir", str(self.tmp / "state")]
        for g in gcs:
            args += ["--gcs", g]
        if self.lockstep:
            args += ["--tick-on-telemetry", "--telemetry-hz", "1000"]
        return args + list(extra)

    def start_daemon(self, gcs=None, extra=(), log="daemon.log"):
        self.daemon = Proc(self.daemon_args(gcs, extra), self.tmp / log)
        return self.daemon

    def connect_gcs(self):
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255, source_component=190)
        return self.gcs

    def close(self):
        if self.gcs is not None:
            self.gcs.close()
        for p in (self.daemon, self.sitl):
            if p is not None:
                p.stop()


def vehicle_config(tmp, edits):
    """config/pelican.toml with its files' paths made absolute and each
    (old, new) text edit applied; returns the new file's path."""
    text = (REPO / "config" / "pelican.toml").read_text()
    for rel in ("gains/rate_mode.toml", "trajectories/helix_fixed.toml", "trajectories/point_to_point.toml"):
        text = text.replace(f'"{rel}"', f'"{REPO / "config" / rel}"')
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp / "vehicle.toml"
    path.write_text(text)
    return path


def param_number(m):
    """A PARAM_VALUE's value as a number: the companion of a PX4 vehicle
    sends INT32 parameters bytewise, as PX4 does (AUTOPILOT_VERSION says
    so); an ArduPilot one casts them."""
    import struct
    if m.param_type == M.MAV_PARAM_TYPE_INT32:
        v = m.param_value
        if v != v or (v != 0 and abs(v) < 1.1754943508222875e-38):
            return float(struct.unpack("<i", struct.pack("<f", v))[0])
    return m.param_value


def score(tmp):
    """`aeromanip-sitl score` of a rig's run in `tmp` (truth against the
    daemon's log, no events): its metrics.json."""
    import json
    out = tmp / "score"
    r = subprocess.run([str(BIN / "aeromanip-sitl"), "score", "--no-events", "--truth", str(tmp / "sitl" / "truth.csv"),
                        "--daemon-log", str(tmp / "daemon" / "daemon.csv"), "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads((out / "metrics.json").read_text())


def wait_for(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def recv(conn, types, timeout, cond=lambda m: True, what=None, tick=None):
    """The first message of `types` satisfying `cond` within `timeout`;
    `tick` (e.g. a peer's heartbeat) is called between reads."""
    stash = getattr(conn, "_stash", [])
    kinds = [types] if isinstance(types, str) else list(types)
    for m in list(stash):
        if m.get_type() in kinds and cond(m):
            stash.remove(m)
            return m
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if tick is not None:
            tick()
        wait = max(0.01, end - time.monotonic())
        m = conn.recv_match(type=types, blocking=True, timeout=min(wait, 0.2) if tick else wait)
        if m is not None and cond(m):
            return m
    raise AssertionError(f"timed out after {timeout} s waiting for {what or types}")


# What a command may be answered with after its ACK.
REPLIES = {"COMMAND_ACK", "AUTOPILOT_VERSION"}


def command(conn, cmd, params=(0,) * 7, target_component=191, target_system=1, timeout=10.0,
            confirmation=0, after_ack=0.2):
    """Send COMMAND_LONG and return its first COMMAND_ACK and the STATUSTEXTs
    seen before it and up to `after_ack` s after it (the reason for a refusal
    follows the ACK)."""
    conn.mav.command_long_send(target_system, target_component, cmd, confirmation, *params)
    texts = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        elif m.command == cmd:
            until = time.monotonic() + after_ack
            while time.monotonic() < until:
                t = conn.recv_match(blocking=True, timeout=max(0.01, until - time.monotonic()))
                if t is None:
                    continue
                if t.get_type() == "STATUSTEXT":
                    texts.append(t.text)
                elif t.get_type() in REPLIES:
                    # A later ACK (a long command's result) or a requested
                    # message is kept for recv(); streams come again anyway.
                    conn._stash = getattr(conn, "_stash", []) + [t]
            return m, texts
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def gcs_peer(port, system, component=190, **kw):
    """A ground station that writes to the daemon's udpin endpoint and says hello."""
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system, source_component=component, **kw)
    c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return c


def key_file(tmp, key: bytes):
    """A signing key file (64 hex digits) in `tmp`."""
    path = tmp / "signing.key"
    path.write_text(key.hex())
    return path


def signed_frame(key, system, link_id, timestamp, build):
    """Bytes of one frame signed with `key` (pymavlink's own signing);
    `build(mav)` sends the message."""
    import io
    from pymavlink.dialects.v20 import common as mavlink2
    buf = io.BytesIO()
    mav = mavlink2.MAVLink(buf, srcSystem=system, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    mav.signing.sign_outgoing = True
    build(mav)
    return buf.getvalue()


def heartbeats(conn, every=0.5):
    """Keep a peer alive while waiting: call often, sends at most every `every` s."""
    now = time.monotonic()
    if now - getattr(conn, "_last_hb", 0) > every:
        conn._last_hb = now
        conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)


M = mavutil.mavlink


@pytest.fixture
def rig_factory(tmp_path):
    rigs = []

    def make(lockstep=False):
        r = Rig(tmp_path, lockstep)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()
