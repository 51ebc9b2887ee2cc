//! The companion's MAVLink parameters: every tunable of a [`Config`], by a
//! name of at most 16 characters, with its type, unit, range and whether it
//! may change in flight. Also the parameter file's format (checksummed, so
//! a damaged file is refused rather than half-read). Pure: no I/O here.

use crate::config::Config;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamType {
    Real32,
    Int32,
}

impl ParamType {
    pub fn name(self) -> &'static str {
        match self {
            ParamType::Real32 => "REAL32",
            ParamType::Int32 => "INT32",
        }
    }
}

/// When a change is allowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Settable {
    /// Any time; takes effect at the next tick.
    Always,
    /// Only on the ground (supervisor IDLE); used from the next take-off.
    OnGround,
    /// Not while a trajectory is being tracked or paused.
    NotTracking,
}

/// Where the vehicle is, for [`Settable`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightPhase {
    Ground,
    /// Flying, no trajectory in progress.
    Airborne,
    /// Tracking or holding a trajectory.
    Tracking,
}

type Getter = Box<dyn Fn(&Config) -> f64 + Send + Sync>;
type Setter = Box<dyn Fn(&mut Config, f64) + Send + Sync>;

pub struct ParamDef {
    pub id: String,
    pub ty: ParamType,
    pub unit: &'static str,
    pub min: f64,
    pub max: f64,
    pub settable: Settable,
    pub what: String,
    get: Getter,
    set: Setter,
}

impl std::fmt::Debug for ParamDef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ParamDef({})", self.id)
    }
}

impl ParamDef {
    pub fn get(&self, c: &Config) -> f64 {
        (self.get)(c)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("{id}: no such parameter")]
    Unknown { id: String },
    #[error("{id}={value}: outside [{min}, {max}]")]
    OutOfRange {
        id: String,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("{id}: is {expected}, was sent as {got}")]
    WrongType {
        id: String,
        expected: &'static str,
        got: String,
    },
    #[error("{id}={value}: must be a whole number")]
    NotInteger { id: String, value: f64 },
    #[error("{id}: only settable on the ground")]
    InFlight { id: String },
    #[error("{id}: not settable while a trajectory runs")]
    WhileTracking { id: String },
    #[error("{id}={value}: {why}")]
    Inconsistent { id: String, value: f64, why: String },
}

/// The ζ loops' axes and the observers', as parameter names end.
pub const AXES: [&str; 6] = ["X", "Y", "Z", "PSI", "THE", "PHI"];
pub const DOB_AXES: [&str; 8] = ["X", "Y", "Z", "PSI", "THE", "PHI", "TH1", "TH2"];
const DEG: f64 = std::f64::consts::PI / 180.0;

/// The parameter set of one configuration (fixed once built).
#[derive(Debug)]
pub struct ParamTable {
    defs: Vec<ParamDef>,
    index: BTreeMap<String, usize>,
}

impl ParamTable {
    /// `trajectories`: how many trajectories are loaded (TRAJ_INDEX's range).
    /// The order is the parameters' index order.
    pub fn new(trajectories: usize) -> Self {
        let mut b = Builder::default();
        loop_gains(&mut b);
        model(&mut b);
        limits(&mut b);
        failsafe(&mut b);
        servos(&mut b);
        fcu_model(&mut b);
        flight(&mut b, trajectories);
        let defs = b.defs;
        let index = defs
            .iter()
            .enumerate()
            .map(|(i, d)| (d.id.clone(), i))
            .collect();
        ParamTable { defs, index }
    }

    pub fn len(&self) -> usize {
        self.defs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.defs.is_empty()
    }
    pub fn defs(&self) -> &[ParamDef] {
        &self.defs
    }
    pub fn find(&self, id: &str) -> Option<usize> {
        self.index.get(id).copied()
    }
    /// The value as MAVLink carries it (f32).
    pub fn value(&self, i: usize, c: &Config) -> f32 {
        self.defs[i].get(c) as f32
    }

    /// Check a set against type, range, flight state and the other values;
    /// on success the change is applied to `c`.
    pub fn set(
        &self,
        c: &mut Config,
        id: &str,
        value: f32,
        sent_type: Option<ParamType>,
        phase: FlightPhase,
    ) -> Result<usize, Refusal> {
        let i = self
            .find(id)
            .ok_or_else(|| Refusal::Unknown { id: id.into() })?;
        let d = &self.defs[i];
        let v = f64::from(value);
        if let Some(t) = sent_type {
            // A whole number sent as REAL32 for an INT32 parameter is what
            // C-cast encoding (and MAVProxy's `param set`) produce.
            let c_cast = t == ParamType::Real32 && d.ty == ParamType::Int32;
            if t != d.ty && !c_cast {
                return Err(Refusal::WrongType {
                    id: id.into(),
                    expected: d.ty.name(),
                    got: t.name().into(),
                });
            }
        }
        if d.ty == ParamType::Int32 && v.fract() != 0.0 {
            return Err(Refusal::NotInteger {
                id: id.into(),
                value: v,
            });
        }
        if !v.is_finite() || v < d.min || v > d.max {
            return Err(Refusal::OutOfRange {
                id: id.into(),
                value: v,
                min: d.min,
                max: d.max,
            });
        }
        match (d.settable, phase) {
            (Settable::OnGround, p) if p != FlightPhase::Ground => {
                return Err(Refusal::InFlight { id: id.into() })
            }
            (Settable::NotTracking, FlightPhase::Tracking) => {
                return Err(Refusal::WhileTracking { id: id.into() })
            }
            _ => {}
        }
        let mut trial = c.clone();
        (d.set)(&mut trial, v);
        if let Some(why) = inconsistency(&trial) {
            return Err(Refusal::Inconsistent {
                id: id.into(),
                value: v,
                why,
            });
        }
        *c = trial;
        Ok(i)
    }

    /// Whether a parameter may take effect in `phase` (the same rule that
    /// accepts a set decides when an accepted set applies).
    pub fn applies(d: &ParamDef, phase: FlightPhase) -> bool {
        match d.settable {
            Settable::Always => true,
            Settable::NotTracking => phase != FlightPhase::Tracking,
            Settable::OnGround => phase == FlightPhase::Ground,
        }
    }

    /// Copy into `live` every parameter of `new` that may take effect in
    /// `phase`; the rest waits. Returns the ids that changed.
    pub fn apply(&self, live: &mut Config, new: &Config, phase: FlightPhase) -> Vec<&str> {
        let mut changed = Vec::new();
        for d in &self.defs {
            let v = d.get(new);
            if Self::applies(d, phase) && d.get(live) != v {
                (d.set)(live, v);
                changed.push(d.id.as_str());
            }
        }
        changed
    }
}

/// Collects the definitions in index order.
#[derive(Default)]
struct Builder {
    defs: Vec<ParamDef>,
}

impl Builder {
    #[allow(clippy::too_many_arguments)]
    fn add(
        &mut self,
        id: String,
        ty: ParamType,
        unit: &'static str,
        (min, max): (f64, f64),
        settable: Settable,
        what: String,
        get: Getter,
        set: Setter,
    ) {
        assert!(id.len() <= 16, "{id}: MAVLink ids hold 16 characters");
        self.defs.push(ParamDef {
            id,
            ty,
            unit,
            min,
            max,
            settable,
            what,
            get,
            set,
        });
    }
}

/// The parameters of the ζ and σ loops' gains and nominal inertias.
fn loop_gains(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    for (i, ax) in AXES.iter().enumerate() {
        b.add(
            format!("ZETA_KP_{ax}"),
            Real32,
            "1/s²",
            (0.0, 1e6),
            Always,
            format!("ζ loop proportional gain, {ax}"),
            Box::new(move |c| c.control.kp_zeta[i]),
            Box::new(move |c, v| c.control.kp_zeta[i] = v),
        );
        b.add(
            format!("ZETA_KD_{ax}"),
            Real32,
            "1/s",
            (0.0, 1e4),
            Always,
            format!("ζ loop derivative gain, {ax}"),
            Box::new(move |c| c.control.kd_zeta[i]),
            Box::new(move |c, v| c.control.kd_zeta[i] = v),
        );
        b.add(
            format!("ZETA_MN_{ax}"),
            Real32,
            if i < 3 { "kg" } else { "kg·m²" },
            (1e-5, 1e3),
            OnGround,
            format!("ζ loop nominal inertia Mn, {ax}"),
            Box::new(move |c| c.control.mn_zeta[i]),
            Box::new(move |c, v| c.control.mn_zeta[i] = v),
        );
    }
    for j in 0..2 {
        let n = j + 1;
        b.add(
            format!("SIG_KP_{n}"),
            Real32,
            "1/s²",
            (0.0, 1e7),
            Always,
            format!("σ loop proportional gain, joint {n}"),
            Box::new(move |c| c.control.kp_sigma[j]),
            Box::new(move |c, v| c.control.kp_sigma[j] = v),
        );
        b.add(
            format!("SIG_KD_{n}"),
            Real32,
            "1/s",
            (0.0, 1e5),
            Always,
            format!("σ loop derivative gain, joint {n}"),
            Box::new(move |c| c.control.kd_sigma[j]),
            Box::new(move |c, v| c.control.kd_sigma[j] = v),
        );
        b.add(
            format!("SIG_MN_{n}"),
            Real32,
            "kg·m²",
            (1e-7, 1e2),
            OnGround,
            format!("σ loop nominal inertia Mn, joint {n}"),
            Box::new(move |c| c.control.mn_sigma[j]),
            Box::new(move |c, v| c.control.mn_sigma[j] = v),
        );
    }
}

/// The parameters of the observers and the nominal model.
fn model(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    for (i, ax) in DOB_AXES.iter().enumerate() {
        b.add(
            format!("DOB_BW_{ax}"),
            Real32,
            "rad/s",
            (0.1, 1e4),
            OnGround,
            format!("disturbance observer bandwidth, {ax}"),
            Box::new(move |c| c.control.dob_bandwidth[i]),
            Box::new(move |c, v| c.control.dob_bandwidth[i] = v),
        );
    }
    b.add(
        "NOM_MASS".into(),
        Real32,
        "kg",
        (0.1, 50.0),
        OnGround,
        "body mass in the nominal model G(q)".into(),
        Box::new(|c| c.vehicle.mass),
        Box::new(|c, v| c.vehicle.mass = v),
    );
}

/// The parameters of joint and tilt limits.
fn limits(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    for (j, name) in ["TH1", "TH2"].iter().enumerate() {
        for (k, end) in ["MIN", "MAX"].iter().enumerate() {
            b.add(
                format!("LIM_{name}_{end}"),
                Real32,
                "deg",
                (-180.0, 180.0),
                OnGround,
                format!("joint {} {} angle", j + 1, end.to_lowercase()),
                Box::new(move |c| {
                    let r = if j == 0 {
                        c.limits.theta1
                    } else {
                        c.limits.theta2
                    };
                    r[k] / DEG
                }),
                Box::new(move |c, v| {
                    let r = if j == 0 {
                        &mut c.limits.theta1
                    } else {
                        &mut c.limits.theta2
                    };
                    r[k] = v * DEG;
                }),
            );
        }
    }
    b.add(
        "LIM_TILT".into(),
        Real32,
        "deg",
        (1.0, 89.0),
        OnGround,
        "largest body tilt the IK may ask for".into(),
        Box::new(|c| c.limits.max_tilt / DEG),
        Box::new(|c, v| c.limits.max_tilt = v * DEG),
    );
}

/// The parameters of the failsafe.
fn failsafe(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    b.add(
        "FS_LINK_TO".into(),
        Real32,
        "s",
        (0.05, 10.0),
        Always,
        "no FCU frame for this long is a lost link, ATTITUDE older than this a stale stream (FAILSAFE either way)".into(),
        Box::new(|c| c.daemon.link_timeout),
        Box::new(|c, v| c.daemon.link_timeout = v),
    );
    b.add(
        "FS_ACTION".into(),
        Int32,
        "",
        (0.0, 1.0),
        Always,
        "on FAILSAFE: 0 stop setpoints (the FCU's offboard-loss action), 1 also land".into(),
        Box::new(|c| f64::from(c.daemon.failsafe_action)),
        Box::new(|c, v| c.daemon.failsafe_action = v as u8),
    );
    b.add(
        "GCS_LOSS_ACT".into(),
        Int32,
        "",
        (0.0, 2.0),
        Always,
        "no ground station heard for GCS_LOSS_T while flying: 0 carry on, 1 hold, 2 land".into(),
        Box::new(|c| f64::from(c.daemon.gcs_loss_action)),
        Box::new(|c, v| c.daemon.gcs_loss_action = v as u8),
    );
    b.add(
        "GCS_LOSS_T".into(),
        Real32,
        "s",
        (1.0, 3600.0),
        Always,
        "ground-station silence that is a lost ground station".into(),
        Box::new(|c| c.daemon.gcs_loss_timeout),
        Box::new(|c, v| c.daemon.gcs_loss_timeout = v),
    );
}

/// The parameters of servo calibration and the gripper.
fn servos(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    for (j, n) in [1, 2].iter().enumerate() {
        let pick = move |c: &Config| {
            if j == 0 {
                c.servos.joint1.clone()
            } else {
                c.servos.joint2.clone()
            }
        };
        fn joint_mut(c: &mut Config, j: usize) -> &mut crate::config::ServoCalibration {
            if j == 0 {
                &mut c.servos.joint1
            } else {
                &mut c.servos.joint2
            }
        }
        b.add(
            format!("SRV{n}_ZERO_US"),
            Real32,
            "µs",
            (500.0, 2500.0),
            OnGround,
            format!("joint {n} servo pulse at 0 rad"),
            Box::new(move |c| pick(c).pulse_at_zero_us),
            Box::new(move |c, v| joint_mut(c, j).pulse_at_zero_us = v),
        );
        b.add(
            format!("SRV{n}_US_RAD"),
            Real32,
            "µs/rad",
            (100.0, 2000.0),
            OnGround,
            format!("joint {n} servo pulse per radian"),
            Box::new(move |c| pick(c).us_per_rad),
            Box::new(move |c, v| joint_mut(c, j).us_per_rad = v),
        );
        b.add(
            format!("SRV{n}_SPEED"),
            Real32,
            "deg/s",
            (1.0, 2000.0),
            OnGround,
            format!("joint {n} servo speed"),
            Box::new(move |c| pick(c).speed / DEG),
            Box::new(move |c, v| joint_mut(c, j).speed = v * DEG),
        );
    }
    b.add(
        "GRIP_OPEN_US".into(),
        Real32,
        "µs",
        (500.0, 2500.0),
        Always,
        "gripper pulse when open".into(),
        Box::new(|c| c.servos.gripper.open_us),
        Box::new(|c, v| c.servos.gripper.open_us = v),
    );
    b.add(
        "GRIP_CLOSE_US".into(),
        Real32,
        "µs",
        (500.0, 2500.0),
        Always,
        "gripper pulse when closed".into(),
        Box::new(|c| c.servos.gripper.closed_us),
        Box::new(|c, v| c.servos.gripper.closed_us = v),
    );
}

/// The parameters of the FCU as the daemon models it.
fn fcu_model(b: &mut Builder) {
    use ParamType::*;
    use Settable::*;
    b.add(
        "THR_MAX".into(),
        Real32,
        "N",
        (1.0, 200.0),
        OnGround,
        "thrust curve: collective thrust at full throttle".into(),
        Box::new(|c| c.daemon.thrust_max),
        Box::new(|c, v| c.daemon.thrust_max = v),
    );
    b.add(
        "THR_FACTOR".into(),
        Real32,
        "",
        (0.0, 1.0),
        OnGround,
        "thrust curve: 0 linear, 1 quadratic in throttle".into(),
        Box::new(|c| c.daemon.thrust_model_factor),
        Box::new(|c, v| c.daemon.thrust_model_factor = v),
    );
    b.add(
        "RATE_BW".into(),
        Real32,
        "rad/s",
        (1.0, 500.0),
        OnGround,
        "the FCU's rate-loop bandwidth, as modelled".into(),
        Box::new(|c| c.daemon.rate_bandwidth),
        Box::new(|c, v| c.daemon.rate_bandwidth = v),
    );
    b.add(
        "RATE_MAX".into(),
        Real32,
        "rad/s",
        (0.1, 20.0),
        OnGround,
        "largest body rate sent to the FCU".into(),
        Box::new(|c| c.daemon.max_body_rate),
        Box::new(|c, v| c.daemon.max_body_rate = v),
    );
}

/// The parameters of take-off, streamed targets, rates, the trajectory.
fn flight(b: &mut Builder, trajectories: usize) {
    use ParamType::*;
    use Settable::*;
    b.add(
        "TKOFF_SPEED".into(),
        Real32,
        "m/s",
        (0.05, 3.0),
        Always,
        "climb speed of the take-off".into(),
        Box::new(|c| c.daemon.takeoff_speed),
        Box::new(|c, v| c.daemon.takeoff_speed = v),
    );
    b.add(
        "TGT_SPEED".into(),
        Real32,
        "m/s",
        (0.01, 3.0),
        Always,
        "largest speed of a path to a streamed target".into(),
        Box::new(|c| c.daemon.target_speed),
        Box::new(|c, v| c.daemon.target_speed = v),
    );
    b.add(
        "TGT_ACCEL".into(),
        Real32,
        "m/s²",
        (0.01, 10.0),
        Always,
        "largest acceleration of a path to a streamed target".into(),
        Box::new(|c| c.daemon.target_accel),
        Box::new(|c, v| c.daemon.target_accel = v),
    );
    b.add(
        "LOOP_RATE_HZ".into(),
        Real32,
        "Hz",
        (50.0, 2000.0),
        OnGround,
        "control tick rate (timer ticks)".into(),
        Box::new(|c| c.daemon.rate_hz),
        Box::new(|c, v| c.daemon.rate_hz = v),
    );
    b.add(
        "TEL_FCU_HZ".into(),
        Real32,
        "Hz",
        (10.0, 1000.0),
        OnGround,
        "rate asked of the FCU's ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU".into(),
        Box::new(|c| c.daemon.telemetry_hz),
        Box::new(|c, v| c.daemon.telemetry_hz = v),
    );
    b.add(
        "TEL_GCS_HZ".into(),
        Real32,
        "Hz",
        (0.0, 100.0),
        Always,
        "companion telemetry rate to ground stations (0 off)".into(),
        Box::new(|c| c.daemon.gcs_telemetry_hz),
        Box::new(|c, v| c.daemon.gcs_telemetry_hz = v),
    );
    b.add(
        "TRAJ_INDEX".into(),
        Int32,
        "",
        (0.0, trajectories.saturating_sub(1) as f64),
        NotTracking,
        "which loaded trajectory MISSION_START flies (see MAV_CMD_USER_1)".into(),
        Box::new(|c| c.daemon.trajectory_index as f64),
        Box::new(|c, v| c.daemon.trajectory_index = v as usize),
    );
}

/// The parameter list as a Markdown table, defaults from `c` (what
/// `aeromanip params` prints and docs/mavlink.md holds).
pub fn markdown_table(t: &ParamTable, c: &Config) -> String {
    let mut s = String::from(
        "| index | id | type | unit | range | default | settable | meaning |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (i, d) in t.defs().iter().enumerate() {
        let when = match d.settable {
            Settable::Always => "always",
            Settable::OnGround => "on the ground",
            Settable::NotTracking => "not while tracking",
        };
        s.push_str(&format!(
            "| {i} | `{}` | {} | {} | {} … {} | {} | {when} | {} |\n",
            d.id,
            d.ty.name(),
            d.unit,
            d.min,
            d.max,
            t.value(i, c),
            d.what
        ));
    }
    s
}

/// Relations between parameters that a single range cannot express.
fn inconsistency(c: &Config) -> Option<String> {
    let l = &c.limits;
    if l.theta1[0] >= l.theta1[1] {
        return Some("LIM_TH1_MIN must stay below LIM_TH1_MAX".into());
    }
    if l.theta2[0] >= l.theta2[1] {
        return Some("LIM_TH2_MIN must stay below LIM_TH2_MAX".into());
    }
    let g = &c.servos.gripper;
    if g.open_us == g.closed_us {
        return Some("GRIP_OPEN_US and GRIP_CLOSE_US must differ".into());
    }
    None
}

/// A parameter file: the accepted changes, one `NAME VALUE` per line, and a
/// last line `# crc32 XXXXXXXX` over everything before it.
pub fn render_file(values: &BTreeMap<String, f32>) -> String {
    let mut body =
        String::from("# aeromanip parameters, written by the daemon on every accepted PARAM_SET\n");
    for (k, v) in values {
        // `{v:?}` prints the shortest text that reads back to the same f32.
        body.push_str(&format!("{k} {v:?}\n"));
    }
    let crc = crc32(body.as_bytes());
    body.push_str(&format!("# crc32 {crc:08x}\n"));
    body
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {why}")]
pub struct ParamFileError {
    pub line: usize,
    pub why: String,
}

/// Read a parameter file back; every line must parse, name a parameter of
/// `table`, hold an acceptable value, and the checksum must match.
pub fn parse_file(text: &str, table: &ParamTable) -> Result<BTreeMap<String, f32>, ParamFileError> {
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let n = lines.len();
    let last = lines.last().map(|l| l.trim_end()).unwrap_or("");
    let Some(hex) = last.strip_prefix("# crc32 ") else {
        return Err(ParamFileError {
            line: n.max(1),
            why: "no checksum line at the end (the file is cut short or was not written by the daemon)"
                .into(),
        });
    };
    let body: String = lines[..n - 1].concat();
    let want = u32::from_str_radix(hex.trim(), 16).map_err(|_| ParamFileError {
        line: n,
        why: format!("checksum {hex:?} is not hex"),
    })?;
    let got = crc32(body.as_bytes());
    if want != got {
        return Err(ParamFileError {
            line: n,
            why: format!("checksum mismatch (file says {want:08x}, contents give {got:08x})"),
        });
    }
    let mut out = BTreeMap::new();
    for (i, l) in lines[..n - 1].iter().enumerate() {
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let err = |why: String| ParamFileError { line: i + 1, why };
        let (k, v) = l
            .split_once(' ')
            .ok_or_else(|| err(format!("{l:?}: expected NAME VALUE")))?;
        let v: f32 = v
            .trim()
            .parse()
            .map_err(|_| err(format!("{k}: {v:?} is not a number")))?;
        let Some(idx) = table.find(k) else {
            return Err(err(format!("{k}: no such parameter")));
        };
        let d = &table.defs()[idx];
        let x = f64::from(v);
        if !(x >= d.min && x <= d.max) {
            return Err(err(format!("{k}={v}: outside [{}, {}]", d.min, d.max)));
        }
        out.insert(k.to_string(), v);
    }
    Ok(out)
}

/// CRC-32 (IEEE 802.3), bitwise: the file is small.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::embedded()
    }

    #[test]
    fn docs_mavlink_md_holds_the_current_parameter_table() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut c = cfg();
        let text = std::fs::read_to_string(root.join("config").join(&c.daemon.gains)).unwrap();
        let g = crate::config::GainsFile::from_toml_str(&text, &c.daemon.gains).unwrap();
        c.control = g.control;
        let t = ParamTable::new(1 + c.daemon.trajectories.len());
        let doc = std::fs::read_to_string(root.join("docs/mavlink.md")).unwrap();
        let want = format!(
            "<!-- params:begin -->\n{}<!-- params:end -->",
            markdown_table(&t, &c)
        );
        assert!(
            doc.contains(&want),
            "docs/mavlink.md is out of date: paste `aeromanip params` between the params markers"
        );
    }

    #[test]
    fn ids_are_unique_short_and_every_default_lies_in_range() {
        let t = ParamTable::new(3);
        let c = cfg();
        let mut seen = std::collections::HashSet::new();
        for (i, d) in t.defs().iter().enumerate() {
            assert!(d.id.len() <= 16 && seen.insert(d.id.clone()), "{}", d.id);
            let v = f64::from(t.value(i, &c));
            assert!(v >= d.min && v <= d.max, "{} = {v} not in range", d.id);
        }
        assert!(t.len() > 50);
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
    }

    #[test]
    fn a_set_is_checked_for_range_type_flight_and_consistency() {
        const G: FlightPhase = FlightPhase::Ground;
        let t = ParamTable::new(2);
        let mut c = cfg();
        let before = t.value(t.find("ZETA_KP_X").unwrap(), &c);
        t.set(
            &mut c,
            "ZETA_KP_X",
            7.5,
            Some(ParamType::Real32),
            FlightPhase::Tracking,
        )
        .unwrap();
        assert_eq!(c.control.kp_zeta[0], 7.5);
        assert_ne!(before, 7.5);
        let keep = c.clone();
        let e = t.set(&mut c, "ZETA_KP_X", -1.0, None, G).unwrap_err();
        assert!(matches!(e, Refusal::OutOfRange { .. }), "{e}");
        let e = t
            .set(&mut c, "ZETA_KP_X", 1.0, Some(ParamType::Int32), G)
            .unwrap_err();
        assert!(matches!(e, Refusal::WrongType { .. }), "{e}");
        let e = t
            .set(&mut c, "ZETA_MN_X", 1.0, None, FlightPhase::Airborne)
            .unwrap_err();
        assert_eq!(
            e,
            Refusal::InFlight {
                id: "ZETA_MN_X".into()
            }
        );
        let e = t
            .set(&mut c, "TRAJ_INDEX", 1.0, None, FlightPhase::Tracking)
            .unwrap_err();
        assert_eq!(
            e,
            Refusal::WhileTracking {
                id: "TRAJ_INDEX".into()
            }
        );
        t.set(&mut c, "TRAJ_INDEX", 1.0, None, FlightPhase::Airborne)
            .unwrap();
        assert_eq!(c.daemon.trajectory_index, 1);
        let e = t.set(&mut c, "TRAJ_INDEX", 0.5, None, G).unwrap_err();
        assert!(matches!(e, Refusal::NotInteger { .. }), "{e}");
        let e = t.set(&mut c, "TRAJ_INDEX", 2.0, None, G).unwrap_err();
        assert!(matches!(e, Refusal::OutOfRange { .. }), "{e}");
        let e = t.set(&mut c, "LIM_TH1_MIN", 179.0, None, G).unwrap_err();
        assert!(matches!(e, Refusal::Inconsistent { .. }), "{e}");
        assert!(matches!(
            t.set(&mut c, "NO_SUCH", 1.0, None, G),
            Err(Refusal::Unknown { .. })
        ));
        assert_eq!(format!("{:?}", c.control), format!("{:?}", keep.control));
        assert_eq!(c.limits.theta1, keep.limits.theta1);
        // Degrees at the interface, radians inside.
        t.set(&mut c, "LIM_TILT", 30.0, None, G).unwrap();
        assert!((c.limits.max_tilt - 30f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn the_file_round_trips_and_any_damage_is_refused_with_its_line() {
        let t = ParamTable::new(1);
        let mut v = BTreeMap::new();
        v.insert("ZETA_KP_X".to_string(), 0.1f32);
        v.insert("FS_LINK_TO".to_string(), 0.75f32);
        let text = render_file(&v);
        assert_eq!(parse_file(&text, &t).unwrap(), v);
        // Truncated anywhere: refused.
        for cut in 0..text.len() - 1 {
            assert!(parse_file(&text[..cut], &t).is_err(), "cut at {cut}");
        }
        // A changed value: checksum mismatch.
        let bad = text.replace("0.75", "0.85");
        let e = parse_file(&bad, &t).unwrap_err();
        assert!(e.why.contains("checksum"), "{e}");
        assert_eq!(e.line, 4);
        // A valid checksum over a bad line: that line is named.
        let body = "# x\nZETA_KP_X lots\n";
        let forged = format!("{body}# crc32 {:08x}\n", crc32(body.as_bytes()));
        assert_eq!(parse_file(&forged, &t).unwrap_err().line, 2);
        let body = "FS_LINK_TO 99\n";
        let forged = format!("{body}# crc32 {:08x}\n", crc32(body.as_bytes()));
        assert!(parse_file(&forged, &t).unwrap_err().why.contains("outside"));
    }
}
