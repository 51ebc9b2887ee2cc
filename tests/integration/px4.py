"""The real PX4 autopilot (SITL with its SIH simulator) as the FCU.

Where PX4 comes from: PX4_SITL_DIR (a `make px4_sitl_default` build, e.g.
<PX4-Autopilot>/build/px4_sitl_default), else ../shared/peers/px4-sitl beside
the checkout. Neither: the tests that need it are skipped, saying so.

A build whose module links (bin/px4-param, ...) were stored as plain files
is made runnable in a private copy (the links rebuilt), once per test
session. Each PX4 runs on its own instance number (ports 14540+N and
14580+N, /tmp/px4-sock-N), held by a lock file so that parallel runs never
share one, in its own working directory.
"""

import fcntl
import os
import shutil
import subprocess
import time
from pathlib import Path

from conftest import REPO, Proc, free_port, wait_for

# The Pelican's body (config/pelican.toml: 1.0 kg quadrotor plus the 0.197 kg
# arm, Table I inertias, 0.2235 m arms, 6 N rotors) for PX4's SIH vehicle.
# SIH has no arm on it: the arm's reaction on the body is absent.
PELICAN_SIH = {
    "SIH_MASS": "1.197",
    "SIH_IXX": "0.013215",
    "SIH_IYY": "0.012522",
    "SIH_IZZ": "0.023527",
    "SIH_L_ROLL": "0.158",   # 0.2235 m arm at 45° in the X frame
    "SIH_L_PITCH": "0.158",
    "SIH_T_MAX": "6.0",
}

# The offboard-loss behaviour docs/usage.md asks a user to set: PX4 flies the
# last setpoint for COM_OF_LOSS_T, then COM_OBL_RC_ACT's mode (5: Hold).
SAFE_OFFBOARD_LOSS = {"COM_OF_LOSS_T": "0.3", "COM_OBL_RC_ACT": "5"}


def px4_build():
    """The PX4 SITL build to run, or None."""
    env = os.environ.get("PX4_SITL_DIR")
    for d in ([Path(env)] if env else []) + [REPO.parent / "shared" / "peers" / "px4-sitl"]:
        if (d / "bin" / "px4").is_file():
            return d
    return None


def skip_reason():
    return ("no PX4 SITL build: set PX4_SITL_DIR to <PX4-Autopilot>/build/px4_sitl_default "
            "(or place ../shared/peers/px4-sitl beside the checkout)")


def runnable(build: Path, cache: Path) -> Path:
    """`build`, or a copy of it with its module links rebuilt."""
    bins = [p for p in (build / "bin").iterdir() if p.name.startswith("px4-") and not p.name.endswith(".sh")]
    if all(p.is_symlink() or os.access(p, os.X_OK) for p in bins):
        return build
    dst = cache / "px4-sitl"
    if (dst / "bin" / "px4").exists():
        return dst
    tmp = cache / "px4-sitl.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(build, tmp, symlinks=True)
    for p in tmp.rglob("*"):
        if not p.is_symlink():
            p.chmod(p.stat().st_mode | 0o200)
    for p in bins:
        link = tmp / "bin" / p.name
        if not link.is_symlink() and link.stat().st_size < 16:
            link.unlink()
            link.symlink_to("px4")
    tmp.rename(dst)
    return dst


class Instance:
    """A free PX4 instance number, held until released."""

    def __init__(self):
        for n in range(10):
            f = open(f"/tmp/aeromanip-px4-instance-{n}.lock", "w")
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.close()
                continue
            self.n, self._f = n, f
            return
        raise RuntimeError("all 10 PX4 instance numbers are in use")

    def release(self):
        self._f.close()


class Px4:
    """One PX4 SITL process. Its onboard link sends to 14540+N (the daemon
    listens there); its ground-station link to `gcs_port` (the test's own
    view of what PX4 does, independent of the daemon)."""

    def __init__(self, sitl_dir: Path, work: Path, params=None):
        self.sitl_dir = sitl_dir
        self.work = work
        # AEROMANIP_PX4_PARAMS="NAME=value,..." adds PX4 parameters (experiments).
        extra = dict(kv.split("=", 1) for kv in os.environ.get("AEROMANIP_PX4_PARAMS", "").split(",") if kv)
        self.params = {**PELICAN_SIH, **SAFE_OFFBOARD_LOSS, **extra, **(params or {})}
        self.instance = Instance()
        self.n = self.instance.n
        self.onboard_port = 14540 + self.n
        self.gcs_port = free_port()
        self.proc = None

    def rootfs(self) -> Path:
        root = self.work / "rootfs"
        if not root.exists():
            shutil.copytree(self.sitl_dir / "etc", root, symlinks=False)
            rc = root / "init.d-posix" / "px4-rc.mavlink"
            text = rc.read_text()
            line = "mavlink start -x -u $udp_gcs_port_local -r 4000000 -f"
            assert line + "\n" in text, f"{rc}: the ground-station link line has changed"
            rc.write_text(text.replace(line + "\n", f"{line} -o {self.gcs_port}\n"))
        return root

    def start(self, timeout=60.0):
        self.work.mkdir(parents=True, exist_ok=True)
        root = self.rootfs()
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="quadx")
        for k, v in self.params.items():
            env[f"PX4_PARAM_{k}"] = v
        (self.work / "etc").unlink(missing_ok=True)
        log = self.work / f"px4-{int(time.monotonic() * 1000)}.out"
        # Its own session: PX4's start-up shell and module clients go with it.
        self.proc = Proc([str(self.sitl_dir / "bin" / "px4"), "-d", "-i", str(self.n), "-w", str(self.work), str(root)],
                         log, cwd=self.work, env=env, new_session=True)
        wait_for(lambda: "Ready for takeoff" in self.proc.text() or self.proc.p.poll() is not None,
                 timeout, "PX4 'Ready for takeoff'")
        assert self.proc.p.poll() is None, f"PX4 exited:\n{self.proc.text()[-2000:]}"
        return self

    def kill(self):
        if self.proc is not None:
            self.proc.stop(sig=9, group=True)

    def stop(self):
        if self.proc is not None:
            self.proc.stop(group=True)
            self.proc = None

    def close(self):
        self.stop()
        self.instance.release()


def start_ssc32(tmp: Path, bin_dir: Path) -> (Proc, Path):
    """The emulated SSC-32 alone on a pty (the daemon's servo line)."""
    link = tmp / "ssc32"
    p = Proc([str(bin_dir / "aeromanip-sitl"), "ssc32", "--link", str(link)], tmp / "ssc32.log")
    wait_for(lambda: link.exists(), 20, "the SSC-32's pty")
    return p, link
