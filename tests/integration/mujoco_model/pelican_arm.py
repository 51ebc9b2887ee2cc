"""An independent MuJoCo model of the Pelican carrying the 2-link arm, built
from config/pelican.toml, to check the SITL plant (sitl/src/plant/) against.

Nothing here comes from the plant's code: the vehicle is MuJoCo's own
multibody (its recursive Newton-Euler and composite-rigid-body algorithms),
and the rotors are real bodies on hinge joints, spinning. Their gyroscopic
torque is not written down anywhere: it comes out of the rotors' angular
momentum being turned by the body, so the test decides the sign of (15)-(16).

The bodies (frames: world NWU, body FLU, z up):

- base: a free joint at the quadrotor's centre; its mass and inertia are
  Table I's less the four rotors' share, so that base + rotors is Table I's
  vehicle exactly (the rotors are axisymmetric and spin about their axes, so
  the locked assembly is rigid);
- the joint-1 bracket m0, welded at [0, 0, -L0];
- link 1 on joint 1 (hinge at [0, 0, -L0], axis +xb), a rod along -y1 with
  its centre at fraction c1 of L1; link 2 on joint 2 (hinge at the end of
  link 1, axis +z1), a rod along -y2 (docs/kinematics.md);
- rotors 1..4 at +xb, -yb, -xb, +yb (N (21)), each on a hinge about +zb.

A rotor is held at the speed its force implies, Omega_j = sqrt(F_j / KF_j),
about +zb or -zb as `spin` says. "Held" means an ideal speed loop: the hinge
has a huge armature, so no torque changes its speed, while the body still
feels the rotor's full inertia (its yaw inertia and its gyroscopic moment).
When an input row changes the speed, the hinge's velocity is set at once,
with no reaction on the body: the plant has no spin-up torque either
(docs/control.md, "Not modelled").

Forces (site actuators, so each RK4 stage sees the body's own attitude):
the thrust F_j along the rotor's axis at its centre; the air's drag moment
on the rotor, KM_j Omega_j^2 against its spin; and the motor torque across
the hinge, which balances the drag (so the drag reaches the body through the
motor, as on the vehicle). With a rotor spinning about -zb the body gets
+KM_j Omega_j^2 about zb: N's yaw row (+g1 -g2 +g3 -g4) is rotors 1 and 3
about -zb. `yaw` overrides the drag's sign, to build the paper's printed
combination (spins of (15)-(16), yaw row of N), which no real vehicle has.
"""

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[3]
CONFIG = REPO / "config" / "pelican.toml"

# Spin of each rotor about +zb (+1) or -zb (-1).
SPIN_N = (-1, +1, -1, +1)      # what N's yaw row (21) implies; the plant's choice
SPIN_PRINTED = (+1, -1, +1, -1)  # what (15)-(16)'s Ir*Omega*(-q, p, 0) implies

ROTOR_DIRS = ((1.0, 0.0), (0.0, -1.0), (-1.0, 0.0), (0.0, 1.0))  # +xb, -yb, -xb, +yb

# Assumed rotor body (prop and motor bell): only its placement in the model
# depends on these, since base + rotors add up to Table I either way.
ROTOR_MASS = 0.02        # kg
ROTOR_TRANSVERSE = 0.6   # transverse inertia per Ir (a thin disc would be 0.5)
# The speed loop's stiffness: the armature of the rotor hinges, kg m^2.
ARMATURE = 1e9
AXIAL_MIN = 1e-14        # kg m^2, a thin rod's moment about its own axis


@dataclass(frozen=True)
class Vehicle:
    gravity: float
    mass: float
    inertia: tuple
    d: float
    ir: float
    kf: tuple
    km: tuple
    max_thrust: float
    l0: float
    l1: float
    l2: float
    m0: float
    m1: float
    m2: float
    c1: float
    c2: float
    link1_inertia: tuple  # [along, across, across] about the link's centre
    link2_inertia: tuple
    joint_torque: tuple


def load(path=CONFIG) -> Vehicle:
    c = tomllib.loads(Path(path).read_text())
    v, a = c["vehicle"], c["arm"]
    return Vehicle(
        gravity=c["environment"]["gravity"], mass=v["mass"], inertia=tuple(v["inertia"]),
        d=v["arm_length"], ir=v["rotor_inertia"], kf=tuple(v["kf"]), km=tuple(v["km"]),
        max_thrust=v["max_rotor_thrust"], l0=a["l0"], l1=a["l1"], l2=a["l2"],
        m0=a["m0"], m1=a["m1"], m2=a["m2"], c1=a["link1_com_fraction"], c2=a["link2_com_fraction"],
        link1_inertia=tuple(a["link1_inertia"]), link2_inertia=tuple(a["link2_inertia"]),
        joint_torque=tuple(c["limits"]["joint_torque"]))


def _f(x) -> str:
    return repr(float(x))


def _v(*xs) -> str:
    return " ".join(_f(x) for x in xs)


def mjcf(p: Vehicle, spin=SPIN_N, yaw=None, timestep=1e-4, rotor_mass=ROTOR_MASS,
         armature=ARMATURE) -> str:
    """The model as MJCF text. `spin`: each rotor's spin about +zb (+-1);
    `yaw`: the sign of each rotor's drag moment on the body about zb
    (default: the physical one, against the spin)."""
    yaw = tuple(-s for s in spin) if yaw is None else tuple(yaw)
    ix, iy, iz = p.inertia
    it, ia = ROTOR_TRANSVERSE * p.ir, p.ir
    md2 = rotor_mass * p.d ** 2
    # Four rotors add 2 m d^2 + 4 It about xb and yb, 4 m d^2 + 4 Ir about zb.
    base_i = (ix - 2 * md2 - 4 * it, iy - 2 * md2 - 4 * it, iz - 4 * md2 - 4 * ia)
    assert min(base_i) > 0
    # Rods along -y of their frames: [along, across, across] -> (x, y, z);
    # MuJoCo refuses a zero moment about the rod's axis, so it gets 1e-14
    # (a part in 1e12 of the body's).
    rod = lambda i: (i[1], max(i[0], AXIAL_MIN), i[2])  # noqa: E731
    rotors = "".join(f"""
      <body name="rotor{j + 1}" pos="{_v(p.d * dx, p.d * dy, 0)}">
        <joint name="rotor{j + 1}" type="hinge" axis="0 0 1" armature="{_f(armature)}"/>
        <inertial pos="0 0 0" mass="{_f(rotor_mass)}" diaginertia="{_v(it, it, ia)}"/>
        <site name="rotor{j + 1}" pos="0 0 0"/>
      </body>""" for j, (dx, dy) in enumerate(ROTOR_DIRS))
    actuators = "".join(f"""
    <motor name="thrust{j + 1}" site="rotor{j + 1}" gear="0 0 1 0 0 0"/>
    <motor name="drag{j + 1}" site="rotor{j + 1}" gear="0 0 0 0 0 {_f(yaw[j])}"/>
    <motor name="motor{j + 1}" joint="rotor{j + 1}" gear="{_f(-yaw[j])}"/>""" for j in range(4))
    return f"""<mujoco model="pelican_arm">
  <compiler angle="radian"/>
  <option timestep="{_f(timestep)}" integrator="RK4" gravity="0 0 {_f(-p.gravity)}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="base">
      <freejoint name="base"/>
      <inertial pos="0 0 0" mass="{_f(p.mass - 4 * rotor_mass)}" diaginertia="{_v(*base_i)}"/>
      <body name="bracket" pos="{_v(0, 0, -p.l0)}">
        <inertial pos="0 0 0" mass="{_f(p.m0)}" diaginertia="{_v(AXIAL_MIN, AXIAL_MIN, AXIAL_MIN)}"/>
      </body>{rotors}
      <body name="link1" pos="{_v(0, 0, -p.l0)}">
        <joint name="th1" type="hinge" axis="1 0 0"/>
        <inertial pos="{_v(0, -p.c1 * p.l1, 0)}" mass="{_f(p.m1)}" diaginertia="{_v(*rod(p.link1_inertia))}"/>
        <body name="link2" pos="{_v(0, -p.l1, 0)}">
          <joint name="th2" type="hinge" axis="0 0 1"/>
          <inertial pos="{_v(0, -p.c2 * p.l2, 0)}" mass="{_f(p.m2)}" diaginertia="{_v(*rod(p.link2_inertia))}"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>{actuators}
    <motor name="tau1" joint="th1"/>
    <motor name="tau2" joint="th2"/>
  </actuator>
</mujoco>
"""


def euler_zyx_to_quat(psi, theta, phi):
    """[w, x, y, z] of R = Rz(psi) Ry(theta) Rx(phi)."""
    cz, sz = math.cos(psi / 2), math.sin(psi / 2)
    cy, sy = math.cos(theta / 2), math.sin(theta / 2)
    cx, sx = math.cos(phi / 2), math.sin(phi / 2)
    return np.array([cz * cy * cx + sz * sy * sx, cz * cy * sx - sz * sy * cx,
                     cz * sy * cx + sz * cy * sx, sz * cy * cx - cz * sy * sx])


def quat_to_matrix(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_euler_zyx(r):
    """[psi, theta, phi] with theta in [-pi/2, pi/2] (away from gimbal lock)."""
    return np.array([math.atan2(r[1, 0], r[0, 0]), math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0])),
                     math.atan2(r[2, 1], r[2, 2])])


def euler_rates(theta, phi, w):
    """[psi', theta', phi'] from body rates w = [p, q, r] (ZYX)."""
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    k = w[1] * sp + w[2] * cp
    return np.array([k / ct, w[1] * cp - w[2] * sp, w[0] + k * st / ct])


class Model:
    """The compiled model and the addresses the plant's q, q' map to."""

    def __init__(self, p: Vehicle, spin=SPIN_N, yaw=None, timestep=1e-4, **kw):
        self.p = p
        self.spin = tuple(spin)
        self.xml = mjcf(p, spin, yaw, timestep, **kw)
        self.m = mujoco.MjModel.from_xml_string(self.xml)
        self.d = mujoco.MjData(self.m)
        jid = lambda n: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        aid = lambda n: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
        self.qa_base = self.m.jnt_qposadr[jid("base")]
        self.va_base = self.m.jnt_dofadr[jid("base")]
        self.qa_th = [self.m.jnt_qposadr[jid(n)] for n in ("th1", "th2")]
        self.va_th = [self.m.jnt_dofadr[jid(n)] for n in ("th1", "th2")]
        self.va_rotor = [self.m.jnt_dofadr[jid(f"rotor{j + 1}")] for j in range(4)]
        self.a_thrust = [aid(f"thrust{j + 1}") for j in range(4)]
        self.a_drag = [aid(f"drag{j + 1}") for j in range(4)]
        self.a_motor = [aid(f"motor{j + 1}") for j in range(4)]
        self.a_tau = [aid("tau1"), aid("tau2")]

    def reset(self, q0):
        """At rest at q0 = [x, y, z, psi, theta, phi, th1, th2]."""
        mujoco.mj_resetData(self.m, self.d)
        b = self.qa_base
        self.d.qpos[b:b + 3] = q0[0:3]
        self.d.qpos[b + 3:b + 7] = euler_zyx_to_quat(q0[3], q0[4], q0[5])
        self.d.qpos[self.qa_th] = q0[6:8]

    def set_inputs(self, u, spin_up=False):
        """u = [F1..F4, tau1, tau2], saturated as the vehicle's actuators are.
        The rotors jump to their new speeds: with no reaction on the body
        (the plant's model), or, with `spin_up`, with the motors' reaction
        impulse (every generalised momentum but the rotors' kept)."""
        p = self.p
        f = np.clip(np.asarray(u[:4], float), 0.0, p.max_thrust)
        om = np.sqrt(f / np.array(p.kf))
        drag = np.array(p.km) * om ** 2
        self.d.ctrl[self.a_thrust] = f
        self.d.ctrl[self.a_drag] = drag
        self.d.ctrl[self.a_motor] = drag
        self.d.ctrl[self.a_tau] = np.clip(u[4:6], -np.array(p.joint_torque), np.array(p.joint_torque))
        if not spin_up:
            self.d.qvel[self.va_rotor] = np.array(self.spin) * om
            return
        mujoco.mj_forward(self.m, self.d)
        mm = np.zeros((self.m.nv, self.m.nv))
        mujoco.mj_fullM(self.m, self.d, mm)
        rest = [i for i in range(self.m.nv) if i not in self.va_rotor]
        momentum = mm[rest] @ self.d.qvel
        self.d.qvel[self.va_rotor] = np.array(self.spin) * om
        rhs = momentum - mm[np.ix_(rest, self.va_rotor)] @ self.d.qvel[self.va_rotor]
        self.d.qvel[rest] = np.linalg.solve(mm[np.ix_(rest, rest)], rhs)

    def state(self):
        """The plant's q (8) and q' (8): ZYX Euler angles and their rates."""
        b, v = self.qa_base, self.va_base
        r = quat_to_matrix(self.d.qpos[b + 3:b + 7])
        e = matrix_to_euler_zyx(r)
        w = self.d.qvel[v + 3:v + 6]  # free joint: body-frame angular velocity
        q = np.concatenate([self.d.qpos[b:b + 3], e, self.d.qpos[self.qa_th]])
        qd = np.concatenate([self.d.qvel[v:v + 3], euler_rates(e[1], e[2], w), self.d.qvel[self.va_th]])
        return q, qd

    def hover_inputs(self, q0):
        """Inputs holding the vehicle still at q0 (level): z, the body rates
        and the joints unaccelerated."""
        def acc(u):
            self.reset(q0)
            self.set_inputs(u)
            mujoco.mj_forward(self.m, self.d)
            v = self.va_base
            return np.concatenate([self.d.qacc[v + 2:v + 6], self.d.qacc[self.va_th]])
        # Affine in u (F through Omega^2 is linear in F too); solve about a
        # point inside the clamps.
        u0 = np.array([3.0, 3.0, 3.0, 3.0, 0.0, 0.0])
        a0 = acc(u0)
        cols = []
        for k in range(6):
            du = np.zeros(6)
            du[k] = 0.1
            cols.append((acc(u0 + du) - a0) / 0.1)
        u = u0 + np.linalg.solve(np.array(cols).T, -a0)
        self.reset(q0)
        return u


def simulate(p: Vehicle, rows, q0, t_end, spin=SPIN_N, yaw=None, timestep=1e-4, out_dt=1e-3,
             spin_up=False, **kw):
    """Run the rows [(t, [F1..F4, tau1, tau2])], each held until the next,
    from rest at q0; sample every out_dt: (t (n), q (n, 8), q' (n, 8))."""
    model = Model(p, spin, yaw, timestep, **kw)
    model.reset(q0)
    per = round(out_dt / timestep)
    assert abs(per * timestep - out_dt) < 1e-12
    n = round(t_end / out_dt)
    ts, qs, qds = [0.0], [], []
    q, qd = model.state()
    qs.append(q)
    qds.append(qd)
    row = -1
    for k in range(n):
        t = k * out_dt
        new = row
        while new + 1 < len(rows) and rows[new + 1][0] <= t + 1e-12:
            new += 1
        if new != row:
            row = new
            model.set_inputs(rows[row][1], spin_up and row > 0)
        mujoco.mj_step(model.m, model.d, nstep=per)
        q, qd = model.state()
        ts.append((k + 1) * out_dt)
        qs.append(q)
        qds.append(qd)
    return np.array(ts), np.array(qs), np.array(qds)
