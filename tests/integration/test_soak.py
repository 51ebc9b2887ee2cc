"""A few minutes of issue 13's soak (scripts/soak.py): five ground stations,
5 % loss and 5-15 ms on the FCU link, a servo-line drop, .tlogs bounded
small enough to rotate and delete. The 30-minute run is the documented
command in docs/reliability.md."""

import json
import subprocess
import sys

from conftest import BIN, REPO


def test_a_short_soak_with_five_stations_and_faults_stays_hovering_with_bounded_memory_and_logs(tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "soak.py"), "80", "--gcs", "5", "--faults",
                        "--servo-drop-every", "30", "--tlog-max-mb", "0.5", "--tlog-keep-mb", "1.5",
                        "--bin", str(BIN), "--json", str(out)],
                       capture_output=True, text=True, cwd=REPO, timeout=400)
    print(r.stdout, r.stderr[-3000:])
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    f = json.loads(out.read_text())
    assert f["problems"] == [] and f["stations"] == 5 and f["duration_s"] >= 80, f
    assert f["servo_lost_reports"] >= 1, "the servo drop was not injected or not seen"
    assert f["rss_growth_percent"] < 5.0, f
    assert f["worst_heartbeat_gap_s"] < 3.0, f
    # The FCU's .tlog went past its kept total, so rotation and deletion ran.
    assert f["tlogs_deleted"] >= 1 and max(f["tlog_mb"].values()) <= f["tlog_bound_mb"], f
