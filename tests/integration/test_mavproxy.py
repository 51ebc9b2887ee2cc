"""MAVProxy (from PyPI, unmodified, scripted through its console) as the
ground station against the daemon and the SITL: no link loss on a clean
link with the FCU's streams thinned, the companion's parameters listed
without waiting out an FTP timeout, read and set, and a command."""

import queue
import re
import subprocess
import sys
import threading
import time

import pytest
from conftest import REPO, free_port

# Installed by scripts/test (tests/requirements-nodeps.txt): a missing one fails the tests.
MAVPROXY = REPO / ".venv" / "bin" / "mavproxy.py"


class Console:
    """MAVProxy's console: lines in, output lines collected by a thread."""

    def __init__(self, args, cwd):
        self.p = subprocess.Popen([sys.executable, str(MAVPROXY)] + args, cwd=cwd, stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines = queue.Queue()
        self.seen = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, line):
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def wait(self, pattern, timeout):
        """The first output line matching `pattern` within `timeout` s."""
        end = time.monotonic() + timeout
        rx = re.compile(pattern)
        for line in self.seen:
            if rx.search(line):
                self.seen.remove(line)
                return line
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            if rx.search(line):
                return line
            self.seen.append(line)
        raise AssertionError(f"MAVProxy never printed /{pattern}/ within {timeout} s; last lines:\n"
                             + "\n".join(self.seen[-30:]))

    def close(self):
        if self.p.poll() is None:
            try:
                self.send("exit")
                self.p.wait(10)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.p.kill()
                self.p.wait(5)


def mavproxy(master, cwd):
    return Console([f"--master={master}", "--source-system=255", "--nowait", "--mav20"], cwd=cwd)


def mavproxy_on_the_default_endpoint(rig_factory, tmp_path):
    """The SITL, the daemon on its default udpout endpoint, MAVProxy listening there."""
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    return rig, mavproxy(f"udpin:127.0.0.1:{rig.gcs_port}", tmp_path)


def test_mavproxy_lists_sets_and_commands_the_companion_with_no_link_loss(rig_factory, tmp_path):
    rig, mp = mavproxy_on_the_default_endpoint(rig_factory, tmp_path)
    try:
        mp.wait(r"Detected vehicle 1:1 on link", 30)
        t0 = time.monotonic()
        mp.send("set target_component 191")
        mp.wait(r"Detected vehicle 1:191 on link", 30)
        # MAVProxy tries MAVLink FTP first (@PARAM/param.pck): refused at once, it
        # falls back to PARAM_REQUEST_LIST instead of timing out.
        got = mp.wait(r"Received \d+ parameters", 30)
        fetch_s = time.monotonic() - t0
        assert int(re.search(r"Received (\d+)", got).group(1)) >= 59, got
        assert fetch_s < 8.0, f"parameters after {fetch_s:.1f} s (an FTP timeout is ~11 s)"
        mp.send("param show FS_LINK_TO")
        mp.wait(r"FS_LINK_TO\s+0\.5", 10)
        mp.send("param set FS_LINK_TO 0.6")
        # The set is answered with the value in force; MAVProxy's table shows it.
        end = time.monotonic() + 10
        while time.monotonic() < end:
            mp.send("param show FS_LINK_TO")
            if re.search(r"0\.6", mp.wait(r"FS_LINK_TO\s+\d", 5)):
                break
        else:
            raise AssertionError("FS_LINK_TO never showed 0.6")
        # A command to the companion: USER_1 -1 lists the trajectories (STATUSTEXT), ACCEPTED.
        mp.send("long USER_1 -1")
        mp.wait(r"Got COMMAND_ACK: USER_1: ACCEPTED", 10)
        mp.wait(r"AP: .*helix", 10)
        # MAVProxy's own count of frames missing by sequence, once it has counted
        # a thousand frames (the FCU's streams thinned, the companion answering it alone).
        end = time.monotonic() + 30
        packets = 0
        while packets < 1000 and time.monotonic() < end:
            mp.send("link")
            line = mp.wait(r"link 1 (OK|DOWN)", 10)
            packets = int(re.search(r"\((\d+) packets", line).group(1))
        assert packets >= 1000, line
        assert " 0 lost" in line and "0.0% loss" in line, line
        print(f"MAVProxy: {got.strip()} {fetch_s:.1f} s after selecting 191; {line.strip()}")
    finally:
        mp.close()
    assert "0.6" in (rig.tmp / "state" / "aeromanip.params").read_text()


def test_mavproxy_changes_the_fcus_mode_and_arms_it_through_the_companion(rig_factory, tmp_path):
    rig, mp = mavproxy_on_the_default_endpoint(rig_factory, tmp_path)
    try:
        # The emulated PX4's mode as MAVProxy names it (from base_mode and custom_mode).
        mp.wait(r"Mode LOITER", 30)
        mp.wait(r"Detected vehicle 1:191", 30)
        # MAVProxy 1.8.75's `mode POSCTL` cannot set a PX4 mode (it hands
        # pymavlink's set_mode a tuple: "required argument is not a float", with
        # any PX4); DO_SET_MODE with the PX4 main mode is what works.
        for main, mode in ((3, "POSCTL"), (4, "LOITER")):
            sub = 3 if mode == "LOITER" else 0
            mp.send(f"long DO_SET_MODE 1 {main} {sub}")
            mp.wait(rf"Mode {mode}", 10)
        mp.send("arm throttle")
        mp.wait(r"ARMED", 10)
        mp.send("disarm")
        mp.wait(r"DISARMED", 10)
    finally:
        mp.close()


def test_mavproxy_with_the_signing_key_is_served_on_a_require_endpoint(rig_factory, tmp_path):
    import hashlib
    passphrase = "correct-horse-battery"
    kfile = tmp_path / "signing.key"
    kfile.write_text(hashlib.sha256(passphrase.encode()).hexdigest())
    rig = rig_factory()
    rig.start_sitl()
    port = free_port()
    rig.start_daemon(gcs=[f"udpin:127.0.0.1:{port}"], extra=("--signing-key-file", str(kfile), "--signing", "require"))
    mp = mavproxy(f"udpout:127.0.0.1:{port}", tmp_path)
    try:
        # Unsigned, it is not served: nothing of the vehicle is heard.
        with pytest.raises(AssertionError):
            mp.wait(r"Detected vehicle 1:", 4)
        # With the key (MAVProxy derives it from the passphrase as we do), everything.
        mp.send(f"signing key {passphrase}")
        mp.wait(r"Detected vehicle 1:191", 20)
        mp.send("set target_component 191")
        got = mp.wait(r"Received \d+ parameters", 30)
        assert int(re.search(r"Received (\d+)", got).group(1)) >= 59, got
    finally:
        mp.close()
