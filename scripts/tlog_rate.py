#!/usr/bin/env python3
"""The FCU .tlog's growth with the SITL's streams at 1 kHz, idle on the
ground, for one `tlog_fcu_max_hz` (docs/mavlink.md, docs/reliability.md):

    cargo build --workspace --locked --bins
    AEROMANIP_BIN_DIR=$PWD/target/debug .venv/bin/python scripts/tlog_rate.py 0     # every frame
    AEROMANIP_BIN_DIR=$PWD/target/debug .venv/bin/python scripts/tlog_rate.py 50    # 50 Hz a stream
"""

import glob
import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests" / "integration"))
from conftest import Proc, Rig, recv, vehicle_config  # noqa: E402

tmp = pathlib.Path(tempfile.mkdtemp())
hz = float(sys.argv[1]) if len(sys.argv) > 1 else 0.0
cfg = vehicle_config(tmp, [("tlog_fcu_max_hz = 0.0", f"tlog_fcu_max_hz = {hz}")])
rig = Rig(tmp, False)
try:
    rig.start_sitl()
    args = rig.daemon_args(extra=("--telemetry-hz", "1000"))
    rig.daemon = Proc([args[0], "--config", str(cfg)] + args[1:], tmp / "daemon.log")
    gcs = rig.connect_gcs()
    recv(gcs, "HEARTBEAT", 20, lambda m: m.get_srcComponent() == 191)
    size = lambda: sum(os.path.getsize(f) for f in glob.glob(str(tmp / "daemon" / "fcu-*.tlog")))
    # The streams settle, then 30 s are measured (the tlog is flushed each second).
    end = time.monotonic() + 5
    while time.monotonic() < end:
        gcs.recv_match(blocking=True, timeout=0.5)
    s0, t0 = size(), time.monotonic()
    while time.monotonic() - t0 < 30:
        gcs.recv_match(blocking=True, timeout=0.5)
    s1, t1 = size(), time.monotonic()
finally:
    rig.close()
print(f"tlog_fcu_max_hz {hz:g}: FCU tlog {(s1 - s0) / (t1 - t0) * 60 / 1e6:.2f} MB/min")
