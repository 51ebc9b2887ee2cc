"""The SITL plant against an independent MuJoCo model (issue 15, item 5).

`aeromanip-sitl open-loop` integrates the plant under a table of inputs;
tests/integration/mujoco_model/pelican_arm.py builds the same vehicle in MuJoCo
from config/pelican.toml, with the four rotors as real bodies spinning on
hinges, and runs the same table. The rotors' gyroscopic torque is then
MuJoCo's, not a formula: the paper's (15)-(16) and the yaw row of its N (21)
disagree on which way the rotors turn, and only the spins N implies
(rotors 1 and 3 about -zb) reproduce the plant. The other choice must be
measurably different, or the test could not tell them apart: with Table I's
unequal KFs the rotors' net momentum Ir*Omega is not zero at hover.
"""

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from conftest import BIN, REPO

sys.path.insert(0, str(Path(__file__).resolve().parent / "mujoco_model"))
import pelican_arm as pa  # noqa: E402


T_END = 3.0
ROW_DT = 0.02          # s between input rows (a multiple of the output step)
OUT_DT = 1e-3          # the plant's step and the comparison's sampling
STEP = 1e-4            # both integrators: RK4 at this step
Q0 = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, math.radians(60.0), math.radians(20.0)]


def _inputs(p):
    """Hover at Q0 plus a deterministic mix of sines: four different rotor
    forces, and both joint torques varying, so that every axis moves."""
    hover = pa.Model(p).hover_inputs(np.array(Q0))
    rows = []
    for i in range(round(T_END / ROW_DT) + 1):
        t = round(i * ROW_DT, 9)
        u = hover.copy()
        for j in range(4):
            u[j] += 0.03 * math.sin(2 * math.pi * (0.7 + 0.45 * j) * t + 1.3 * j)
        u[4] += 0.010 * math.sin(2 * math.pi * 1.1 * t)
        u[5] += 0.004 * math.sin(2 * math.pi * 1.9 * t + 0.5)
        rows.append((t, [float(x) for x in u]))
    # Inside the actuators' limits throughout, so no clamp takes part.
    for _, u in rows:
        assert all(0.0 < f < p.max_thrust for f in u[:4]), u
        assert abs(u[4]) < p.joint_torque[0] and abs(u[5]) < p.joint_torque[1], u
    return hover, rows


def _plant(tmp, rows):
    inputs, out = tmp / "inputs.csv", tmp / "plant.csv"
    with open(inputs, "w") as f:
        f.write("t,F1,F2,F3,F4,tau1,tau2\n")
        for t, u in rows:
            f.write(",".join(repr(x) for x in [t, *u]) + "\n")
    r = subprocess.run([str(BIN / "aeromanip-sitl"), "open-loop", "--inputs", str(inputs), "--out", str(out),
                        "--dt", repr(OUT_DT), "--substeps", str(round(OUT_DT / STEP)),
                        "--q0", ",".join(repr(x) for x in Q0)],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    return data[:, 0], data[:, 1:9], data[:, 9:17]


def _errors(plant, mj, until):
    """Largest differences up to t = `until`: position (m, norm), body
    angles (rad), joint angles (rad), all 8 rates."""
    (tp, qp, qdp), (tm, qm, qdm) = plant, mj
    assert tp.shape == tm.shape and np.allclose(tp, tm, atol=1e-9)
    k = tp <= until + 1e-9
    dq = qm[k] - qp[k]
    dq[:, 3:6] = (dq[:, 3:6] + math.pi) % (2 * math.pi) - math.pi  # psi may wrap
    return {"pos": np.linalg.norm(dq[:, 0:3], axis=1).max(), "ang": np.abs(dq[:, 3:6]).max(),
            "joint": np.abs(dq[:, 6:8]).max(), "rate": np.abs(qdm[k] - qdp[k]).max()}


def _fmt(e):
    return (f"position {e['pos']:.2e} m, body angles {e['ang']:.2e} rad, "
            f"joints {e['joint']:.2e} rad, rates {e['rate']:.2e}")


def test_plant_matches_mujoco_with_spinning_rotors_and_only_with_the_spins_of_n(tmp_path):
    start = time.monotonic()
    p = pa.load()
    hover, rows = _inputs(p)
    omega = np.sqrt(hover[:4] / np.array(p.kf))
    net = omega[0] - omega[1] + omega[2] - omega[3]
    t0 = time.monotonic()
    plant = _plant(tmp_path, rows)
    t_plant = time.monotonic() - t0
    q0 = np.array(Q0)
    runs = {
        "spins of N's yaw row (1, 3 about -zb; the plant's)": dict(spin=pa.SPIN_N),
        "spins of (15)-(16) as printed, N's yaw row kept": dict(spin=pa.SPIN_PRINTED, yaw=(1, -1, 1, -1)),
        "spins of (15)-(16), drag against them (N's yaw row negated)": dict(spin=pa.SPIN_PRINTED),
    }
    err = {}
    t0 = time.monotonic()
    for name, kw in runs.items():
        mj = pa.simulate(p, rows, q0, T_END, timestep=STEP, out_dt=OUT_DT, **kw)
        err[name] = (_errors(plant, mj, 2.0), _errors(plant, mj, T_END))
    t_mj = time.monotonic() - t0
    print(f"\nMuJoCo {pa.mujoco.__version__}, RK4 at {STEP} s on both sides; hover at q0 {hover.round(4).tolist()},"
          f" rotor speeds {omega.round(1).tolist()} rad/s, Omega = {net:.1f} rad/s, Ir*Omega = {p.ir * net:.2e} N m s")
    plant_q = plant[1]
    print("plant's range over the run: q min", plant_q.min(0).round(2).tolist(), "max", plant_q.max(0).round(2).tolist())
    for name, (e2, e3) in err.items():
        print(f"{name}:\n  to 2 s: {_fmt(e2)}\n  to {T_END:g} s: {_fmt(e3)}")
    print(f"time: plant {t_plant:.1f} s, MuJoCo {t_mj:.1f} s ({len(runs)} runs), total {time.monotonic() - start:.1f} s")

    (same2, same), (printed2, _), _ = err.values()
    # The plant's choice: the same trajectory to rounding (measured: about
    # 3e-11 m, 3e-10 rad and 3e-9 in the rates over 3 s).
    assert same["pos"] < 1e-8 and same["ang"] < 1e-8 and same["joint"] < 1e-8, _fmt(same)
    assert same["rate"] < 1e-6, _fmt(same)
    # The printed (15)-(16): the gyroscopic term alone moves the vehicle
    # (measured: 0.85 m and 0.23 rad by 2 s, 4.3 m and 0.67 rad by 3 s).
    assert printed2["pos"] > 0.1 and printed2["ang"] > 0.1, _fmt(printed2)
