#!/usr/bin/env python3
"""Fit the FCU's rate loop from a daemon.csv (rate mode): the delay and the
first-order lag from the commanded body rates (p_cmd, q_cmd) to the
measured Euler rates (phi_d, theta_d), over the rows in HOVERING or
TRACKING. Prints delay (ms), lag (s), gain and the residual variance share.

    .venv/bin/python scripts/fcu_rate_fit.py <log-dir>/daemon.csv

Against PX4 SITL (SIH) on 2026-12-22: delay 36–40 ms, lag 0.03–0.04 s,
gain 1.03–1.10 (docs/control.md); the daemon models it as a lag of
1/daemon.rate_bandwidth = 0.04 s and no delay.
"""

import csv
import sys

import numpy as np


def fit(t, u, y, step=0.002):
    tu = np.arange(t[0], t[-1], step)
    u = np.interp(tu, t, u)
    y = np.interp(tu, t, y)
    best = None
    for delay in range(0, 40):
        ud = np.concatenate([np.full(delay, u[0]), u[:len(u) - delay]])
        for tau in (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.13):
            a = step / tau
            x = np.empty_like(ud)
            s = ud[0]
            for i, v in enumerate(ud):
                s += a * (v - s)
                x[i] = s
            g = float(np.dot(x, y) / np.dot(x, x))
            r = float(np.mean((y - g * x) ** 2) / np.var(y))
            if best is None or r < best[0]:
                best = (r, delay * step * 1e3, tau, g)
    return best


def main(path):
    rows = [r for r in csv.DictReader(open(path))
            if r["state"] in ("HOVERING", "TRACKING") and r["p_cmd"] not in ("", "NaN")]
    if len(rows) < 200:
        sys.exit(f"{path}: {len(rows)} rows in flight, too few to fit")
    t = np.array([float(r["t"]) for r in rows])
    for cmd, meas in (("p_cmd", "phi_d"), ("q_cmd", "theta_d")):
        u = np.array([float(r[cmd]) for r in rows])
        y = np.array([float(r[meas]) for r in rows])
        r, delay, tau, g = fit(t, u, y)
        print(f"{cmd} -> {meas}: delay {delay:.0f} ms, lag {tau:.3f} s, gain {g:.3f}, residual {r:.3f}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
