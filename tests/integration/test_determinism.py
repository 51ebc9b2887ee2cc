"""Strict lockstep makes the live SITL and the daemon deterministic: two
demo flights (the same configuration, so the same seed) give the same
ground truth and the same daemon log, row for row."""

import subprocess
from concurrent.futures import ThreadPoolExecutor

from conftest import BIN, REPO, free_port


def _demo(out):
    r = subprocess.run([str(BIN / "aeromanip"), "demo", "--out", str(out), "--gcs", f"udpout:127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, cwd=REPO, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def _rows(path):
    return path.read_text().splitlines()


def test_two_lockstep_demo_flights_with_the_same_seed_are_identical(tmp_path):
    # Side by side: the wall-clock timing of each differs, the flights may not.
    with ThreadPoolExecutor(2) as pool:
        a, b = pool.map(_demo, [tmp_path / "a", tmp_path / "b"])
    truth_a, truth_b = _rows(a / "sitl" / "truth.csv"), _rows(b / "sitl" / "truth.csv")
    # The SITL is stopped on the wall clock after the flight: the runs may
    # end a row apart (and the last row is the stop's), never differ before.
    n = min(len(truth_a), len(truth_b)) - 1
    assert n > 7_000, n  # 76 s at 100 Hz: take-off, the helix, the landing
    first = next((i for i in range(n) if truth_a[i] != truth_b[i]), None)
    assert first is None, f"truth differs from row {first}:\n{truth_a[first]}\n{truth_b[first]}"
    assert truth_a[-1].split(",")[-3] == "0" == truth_b[-1].split(",")[-3], "both flights end disarmed"
    log_a, log_b = _rows(a / "daemon.csv"), _rows(b / "daemon.csv")
    assert log_a == log_b, next(i for i in range(min(len(log_a), len(log_b))) if log_a[i] != log_b[i])
    print(f"determinism: {n} truth rows and {len(log_a)} daemon rows identical over two demo flights")
