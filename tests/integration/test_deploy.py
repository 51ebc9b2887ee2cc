"""On the companion board: `aeromanip check` against a live FCU and servo
controller (the SITL's), and the installed package's systemd unit starting
the daemon from a temporary root."""

import json
import shlex
import shutil
import signal
import subprocess

from conftest import BIN, REPO, Proc, recv


def test_check_finds_the_fcu_and_the_servo_controller_without_flying(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    r = subprocess.run([str(BIN / "aeromanip"), "check", "--fcu", f"udpin:127.0.0.1:{rig.fcu_port}",
                        "--servo-port", str(rig.servo), "--timeout", "15"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    checks = {c["check"]: c for c in map(json.loads, r.stdout.splitlines())}
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert checks["fcu"]["autopilot"] == "MAV_AUTOPILOT_PX4" and checks["fcu"]["system_id"] == 1
    assert checks["fcu"]["armed"] is False
    # The SITL streams ATTITUDE (30) by default.
    assert checks["fcu"]["rates_hz_by_message_id"].get("30", 0) > 10, checks["fcu"]
    assert checks["servo"]["version"], checks["servo"]


def unit_fields(text):
    """A systemd unit's key=value lines (the last of a repeated key wins)."""
    out = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def test_the_installed_unit_starts_the_daemon_from_a_temporary_root(rig_factory, tmp_path):
    rig = rig_factory()
    root = tmp_path / "root"
    r = subprocess.run([str(REPO / "scripts" / "install"), "--bin", str(BIN / "aeromanip"), "--destdir", str(root)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    unit_path = root / "usr" / "lib" / "systemd" / "system" / "aeromanip.service"
    unit = unit_fields(unit_path.read_text())
    assert unit["Restart"] == "on-failure" and unit["StateDirectory"] == "aeromanip"
    assert unit["LogsDirectory"] == "aeromanip" and "dialout" in unit["SupplementaryGroups"]
    cfg = (root / "etc" / "aeromanip" / "aeromanip.toml").read_text()
    for want in ('state_dir = "/var/lib/aeromanip"', 'log_dir = "/var/log/aeromanip"', 'servo_port = "/dev/ttyUSB0"'):
        assert want in cfg, want
    assert (root / "usr" / "lib" / "sysusers.d" / "aeromanip.conf").read_text().count("dialout") == 1
    # Installing again keeps the vehicle's edited configuration.
    (root / "etc" / "aeromanip" / "aeromanip.toml").write_text(cfg + "\n# edited on the vehicle\n")
    r = subprocess.run([str(REPO / "scripts" / "install"), "--bin", str(BIN / "aeromanip"), "--destdir", str(root)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0 and "edited on the vehicle" in (root / "etc" / "aeromanip" / "aeromanip.toml").read_text()
    # systemd's own check of the unit (where systemd-analyze exists), the binary
    # path pointed into the staging root.
    if shutil.which("systemd-analyze"):
        copy = tmp_path / "aeromanip.service"
        copy.write_text(unit_path.read_text().replace("/usr/bin/aeromanip", f"{root}/usr/bin/aeromanip"))
        v = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0 and not v.stderr.strip() and not v.stdout.strip(), (v.stdout, v.stderr)
    else:
        print("systemd-analyze not found: the unit's syntax is not checked by systemd here")
    # The unit's own command, re-rooted, with the directories systemd would make
    # (StateDirectory, LogsDirectory) and the SITL's ports: the daemon comes up.
    argv = [a.replace("/usr/bin/", f"{root}/usr/bin/").replace("/etc/aeromanip/", f"{root}/etc/aeromanip/")
            for a in shlex.split(unit["ExecStart"])]
    assert argv[1:3] == ["run", "--config"], argv
    rig.start_sitl()
    argv += ["--fcu", f"udpin:127.0.0.1:{rig.fcu_port}", "--servo-port", str(rig.servo),
             "--state-dir", str(tmp_path / "var-lib"), "--log-dir", str(tmp_path / "var-log"),
             "--gcs", f"udpout:127.0.0.1:{rig.gcs_port}"]
    daemon = Proc(argv, tmp_path / "unit.log", cwd=tmp_path)
    try:
        gcs = rig.connect_gcs()
        recv(gcs, "HEARTBEAT", 30, lambda m: m.get_srcComponent() == 191, "the installed daemon's heartbeat")
        recv(gcs, "HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1, "the FCU through it")
    finally:
        # `systemctl stop` sends KillSignal (SIGTERM) and waits TimeoutStopSec.
        code = daemon.stop(signal.SIGTERM, timeout=float(unit["TimeoutStopSec"]))
    assert code == 0, daemon.text()[-2000:]
    assert any((tmp_path / "var-log").glob("*.tlog"))
