//! Vehicle, arm, limits, gains and servo calibration, loaded from TOML.
//!
//! Angles in the file carry a `_deg` suffix and are converted to radians on
//! load; everything else is SI. Unknown keys, missing keys, non-finite and
//! physically impossible values are refused with the file, line, key and value.

use crate::kinematics::ArmGeometry;
use serde::Deserialize;
use std::fmt;

/// The configuration shipped with the binary (`config/pelican.toml`).
pub const EMBEDDED_PELICAN: &str = include_str!("../config/pelican.toml");

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub environment: Environment,
    pub vehicle: Vehicle,
    pub arm: Arm,
    pub limits: Limits,
    pub control: ControlGains,
    pub servos: Servos,
    pub ik: IkSettings,
    pub daemon: DaemonSettings,
}

/// Which autopilot firmware the FCU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    Px4,
    Ardupilot,
}

impl Profile {
    /// Its name in the configuration and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Px4 => "px4",
            Profile::Ardupilot => "ardupilot",
        }
    }

    /// From that name (`--profile`, `--autopilot`).
    pub fn parse(s: &str) -> Option<Self> {
        [Profile::Px4, Profile::Ardupilot]
            .into_iter()
            .find(|p| p.name() == s)
    }
}

/// What the control loop sends the FCU (docs/control.md, "Actuation modes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActuationMode {
    /// Body rates and thrust (the FCU runs its rate loop only).
    Rates,
    /// Attitude quaternion and thrust (the FCU's attitude loop stands in for σ).
    Attitude,
}

/// When the control loop ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TickSource {
    /// On a timer at `rate_hz`.
    Timer,
    /// On every HIGHRES_IMU sample (lockstep SITL).
    Telemetry,
}

/// The companion daemon (`aeromanip run`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonSettings {
    pub profile: Profile,
    /// `udpin:host:port` or `udpout:host:port` (a serial device on the vehicle).
    pub fcu: String,
    /// Ground-station endpoints: one address, or a list of addresses and
    /// `{ address, signing }` tables (`udpin:`, `udpout:`, `udpbcast:`).
    #[serde(deserialize_with = "gcs_links")]
    pub gcs: Vec<GcsLink>,
    /// Route between the FCU and the ground stations (false when
    /// mavlink-router does it): the companion then only serves itself.
    #[serde(default = "yes")]
    pub forward: bool,
    /// FCU streams above this rate are thinned toward ground stations, Hz (0: no limit).
    #[serde(default = "default_gcs_stream_hz")]
    pub gcs_stream_hz: f64,
    /// Companion telemetry to ground stations, Hz (0 off).
    #[serde(default = "default_gcs_telemetry_hz")]
    pub gcs_telemetry_hz: f64,
    /// The SSC-32's serial device (a pty in the SITL).
    pub servo_port: String,
    pub servo_baud: u32,
    /// Servo commands per second.
    pub servo_rate_hz: f64,
    pub tick: TickSource,
    /// Control rate with the timer, Hz.
    pub rate_hz: f64,
    /// Rate asked of ATTITUDE, LOCAL_POSITION_NED and HIGHRES_IMU, Hz.
    pub telemetry_hz: f64,
    pub actuation: ActuationMode,
    /// The controller's tuning for this vehicle (relative to this file).
    pub gains: String,
    /// The trajectory flown on MAV_CMD_MISSION_START (relative to this file).
    pub trajectory: String,
    /// More trajectories, selectable by index (MAV_CMD_USER_1, TRAJ_INDEX):
    /// index 0 is `trajectory`, then these in order.
    #[serde(default)]
    pub trajectories: Vec<String>,
    /// The selected one (0 = `trajectory`).
    #[serde(default)]
    pub trajectory_index: usize,
    /// Limits of the path planned to a streamed end-effector target.
    #[serde(default = "default_target_speed")]
    pub target_speed: f64,
    #[serde(default = "default_target_accel")]
    pub target_accel: f64,
    /// The FCU's rate-loop bandwidth kω, rad/s.
    pub rate_bandwidth: f64,
    /// Largest body rate sent, rad/s.
    pub max_body_rate: f64,
    /// Our guess of the FCU's thrust curve.
    pub thrust_max: f64,
    pub thrust_model_factor: f64,
    /// Climb speed of the take-off to the trajectory's start, m/s.
    pub takeoff_speed: f64,
    /// Telemetry older than this counts as lost, s.
    pub link_timeout: f64,
    /// On FAILSAFE: 0 stop the setpoints and leave it to the FCU's
    /// offboard-loss action, 1 also command the FCU to land.
    #[serde(default)]
    pub failsafe_action: u8,
    /// No ground station heard for `gcs_loss_timeout` while flying: 0 carry
    /// on, 1 hold (pause the trajectory), 2 land.
    #[serde(default)]
    pub gcs_loss_action: u8,
    /// s without a frame from a trusted ground station.
    #[serde(default = "default_gcs_loss_timeout")]
    pub gcs_loss_timeout: f64,
    /// Directory for the daemon's log and .tlogs (relative to the working directory).
    pub log_dir: String,
    /// Record every link as a .tlog in the log directory.
    #[serde(default = "yes")]
    pub tlog: bool,
    /// A .tlog is rotated when it reaches this size, MB.
    #[serde(default = "default_tlog_max_mb")]
    pub tlog_max_mb: f64,
    /// The FCU .tlog keeps each message id, each way, at most this often,
    /// Hz; 0 keeps every frame.
    #[serde(default)]
    pub tlog_fcu_max_hz: f64,
    /// A link's .tlogs in the log directory are kept under this total, MB,
    /// the oldest deleted first; 0 keeps everything.
    #[serde(default = "default_tlog_keep_mb")]
    pub tlog_keep_mb: f64,
    /// Where the parameter file and the signing timestamps live (relative
    /// to this file's directory).
    #[serde(default = "default_state_dir")]
    pub state_dir: String,
    #[serde(default)]
    pub signing: SigningSettings,
    /// Set the FCU parameters the daemon cannot fly without (ArduCopter's
    /// GUID_OPTIONS bit 3: thrust is thrust, not a climb rate) when it
    /// finds them otherwise; false: refuse to take off instead.
    #[serde(default = "yes")]
    pub set_fcu_params: bool,
    /// ArduPilot: no take-off unless the companion watch script answers
    /// (AMW_ENABLE = 1): without it a dead companion leaves ArduCopter
    /// hovering in GUIDED_NOGPS until its battery fails.
    #[serde(default)]
    pub require_companion_watch: bool,
}

/// One ground-station endpoint.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GcsLink {
    pub address: String,
    /// This link's signing policy instead of `signing.gcs`.
    #[serde(default)]
    pub signing: Option<crate::mav::signing::Policy>,
    /// Every peer of this endpoint may command the vehicle, signed or not
    /// (warned at every start and to each new peer).
    #[serde(default)]
    pub insecure: bool,
    /// This endpoint's rate for the FCU's control-rate streams instead of
    /// `gcs_stream_hz` (a telemetry radio's budget), Hz; 0: no limit.
    #[serde(default)]
    pub stream_hz: Option<f64>,
}

impl GcsLink {
    pub fn new(address: &str) -> Self {
        GcsLink {
            address: address.into(),
            signing: None,
            insecure: false,
            stream_hz: None,
        }
    }
}

/// Who can reach an endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reach {
    /// Bound to, or sending to, a loopback address: processes of this computer.
    Loopback,
    /// Anything else: a network interface, a broadcast, a radio.
    Network,
}

/// `udpin:`/`udpout:` on a loopback address is local; everything else
/// (a wildcard or interface address, `udpbcast:`, a serial radio) is not.
pub fn endpoint_reach(address: &str) -> Reach {
    let local = ["udpin:", "udpout:"].iter().any(|k| {
        address.strip_prefix(k).is_some_and(|a| {
            a.parse::<std::net::SocketAddr>()
                .map(|a| a.ip().is_loopback())
                .unwrap_or_else(|_| names_loopback(a))
        })
    });
    if local {
        Reach::Loopback
    } else {
        Reach::Network
    }
}

/// `localhost:PORT`: the one name that is loopback without asking a
/// resolver (RFC 6761; the link refuses it if it resolves elsewhere). Any
/// other name may resolve anywhere, so it counts as the network.
pub fn names_loopback(host_port: &str) -> bool {
    host_port
        .rsplit_once(':')
        .is_some_and(|(h, p)| h.eq_ignore_ascii_case("localhost") && p.parse::<u16>().is_ok())
}

fn gcs_links<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<GcsLink>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Entry {
        Address(String),
        Table(GcsLink),
    }
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Spec {
        One(String),
        Many(Vec<Entry>),
    }
    Ok(match Spec::deserialize(d)? {
        Spec::One(a) => vec![GcsLink::new(&a)],
        Spec::Many(v) => v
            .into_iter()
            .map(|e| match e {
                Entry::Address(a) => GcsLink::new(&a),
                Entry::Table(t) => t,
            })
            .collect(),
    })
}

/// MAVLink 2 signing (`[daemon.signing]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigningSettings {
    /// A file holding the 32-byte key as 64 hex digits (relative to this file's directory).
    pub key_file: Option<String>,
    /// Or a passphrase; the key is its SHA-256, as MAVProxy (and QGC's
    /// single-key builds) derive it.
    pub passphrase: Option<String>,
    /// Policy of the ground-station links.
    #[serde(default = "default_gcs_policy")]
    pub gcs: crate::mav::signing::Policy,
    /// Policy of the FCU link.
    #[serde(default = "default_fcu_policy")]
    pub fcu: crate::mav::signing::Policy,
    /// If not empty, only these system ids are heard on ground-station links.
    #[serde(default)]
    pub allowed_systems: Vec<u8>,
    /// Every ground-station endpoint (and a ground station behind the FCU)
    /// as `insecure`: unsigned peers command too.
    #[serde(default)]
    pub insecure: bool,
    /// Trusted ground stations' flight commands (arm, mode, parameters,
    /// ...) reach the FCU while the companion flies it; by default they are
    /// refused then (the emergency stop always passes).
    #[serde(default)]
    pub fcu_commands_while_flying: bool,
}

impl Default for SigningSettings {
    fn default() -> Self {
        SigningSettings {
            key_file: None,
            passphrase: None,
            gcs: default_gcs_policy(),
            fcu: default_fcu_policy(),
            allowed_systems: Vec::new(),
            insecure: false,
            fcu_commands_while_flying: false,
        }
    }
}

impl SigningSettings {
    pub fn has_key(&self) -> bool {
        self.key_file.is_some() || self.passphrase.is_some()
    }
}

fn default_gcs_policy() -> crate::mav::signing::Policy {
    crate::mav::signing::Policy::Require
}
fn default_fcu_policy() -> crate::mav::signing::Policy {
    crate::mav::signing::Policy::Off
}
fn yes() -> bool {
    true
}
fn default_gcs_loss_timeout() -> f64 {
    5.0
}
fn default_gcs_stream_hz() -> f64 {
    10.0
}
fn default_gcs_telemetry_hz() -> f64 {
    5.0
}
fn default_target_speed() -> f64 {
    0.3
}
fn default_target_accel() -> f64 {
    0.5
}
fn default_tlog_max_mb() -> f64 {
    64.0
}
fn default_tlog_keep_mb() -> f64 {
    2048.0
}
fn default_state_dir() -> String {
    ".".into()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Environment {
    /// m/s².
    pub gravity: f64,
}

/// Table I: the quadrotor body.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    /// Body mass without the arm, kg.
    pub mass: f64,
    /// Centre to rotor axis, m.
    pub arm_length: f64,
    /// Principal inertias [Ix, Iy, Iz] about the body axes, kg·m².
    pub inertia: [f64; 3],
    /// Rotor inertia Ir, kg·m².
    pub rotor_inertia: f64,
    /// Thrust coefficients KF1..KF4, N/(rad/s)².
    pub kf: [f64; 4],
    /// Drag-moment coefficients KM1..KM4, N·m/(rad/s)².
    pub km: [f64; 4],
    /// Largest thrust of one rotor, N.
    pub max_rotor_thrust: f64,
}

/// Table I plus the mass-distribution assumptions of docs/kinematics.md.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arm {
    /// Body centre to joint 1, m.
    pub l0: f64,
    /// Joint 1 to joint 2, m.
    pub l1: f64,
    /// Joint 2 to the end-effector, m.
    pub l2: f64,
    /// Joint-1 bracket mass, at joint 1, kg.
    pub m0: f64,
    /// Link 1 mass, kg.
    pub m1: f64,
    /// Link 2 mass (with gripper), kg.
    pub m2: f64,
    /// Centre of mass of link 1 as a fraction of L1 from joint 1.
    pub link1_com_fraction: f64,
    /// Centre of mass of link 2 as a fraction of L2 from joint 2.
    pub link2_com_fraction: f64,
    /// Principal inertias of link 1 about its centre of mass, [along, across, across], kg·m².
    pub link1_inertia: [f64; 3],
    /// Principal inertias of link 2 about its centre of mass, kg·m².
    pub link2_inertia: [f64; 3],
    /// Heaviest payload the gripper may carry, kg.
    pub max_payload: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Joint-1 range [min, max] in degrees in the file, radians after load.
    #[serde(rename = "theta1_deg")]
    pub theta1: [f64; 2],
    #[serde(rename = "theta2_deg")]
    pub theta2: [f64; 2],
    /// Largest tilt of the body from level (angle between body z and world z).
    #[serde(rename = "max_tilt_deg")]
    pub max_tilt: f64,
    /// Joint torque limits [joint 1, joint 2], N·m.
    pub joint_torque: [f64; 2],
    /// How the offline mixer meets the rotor limits: "prioritised" (roll
    /// and pitch, then thrust, then yaw) or "clip" (the paper's).
    #[serde(default)]
    pub desaturation: crate::control::Desaturation,
}

/// Table II.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlGains {
    pub mn_zeta: [f64; 6],
    pub kp_zeta: [f64; 6],
    pub kd_zeta: [f64; 6],
    pub mn_sigma: [f64; 2],
    pub kp_sigma: [f64; 2],
    pub kd_sigma: [f64; 2],
    /// DOb bandwidths in q order x, y, z, psi, theta, phi, theta1, theta2, rad/s.
    pub dob_bandwidth: [f64; 8],
    /// What the x, y, z observers difference: the measured acceleration
    /// (the paper's (51)) or the velocity (docs/control.md).
    #[serde(default)]
    pub translation_dob: TranslationDob,
    /// σb,r is low passed at this bandwidth, rad/s, before the IK re-solves
    /// ζr at it (Fig. 7); absent: unfiltered, as in the paper.
    #[serde(default)]
    pub ik_sigma_bandwidth: Option<f64>,
    /// The body attitude the arm's joints are solved at.
    #[serde(default)]
    pub arm_attitude: ArmAttitude,
}

/// The translational observers' measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TranslationDob {
    /// τ̂ = Q[τ − Mn·a], a from the IMU (the paper's (51)).
    #[default]
    Acceleration,
    /// τ̂ = Q[τ − Mn·v̇], v the FCU's velocity: the observers then see the
    /// estimate's own accelerations, which the loops track and an IMU
    /// cannot see.
    Velocity,
}

/// Which body attitude the IK solves the joints at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ArmAttitude {
    /// ζr's joints, solved at σb,r (the paper).
    #[default]
    Reference,
    /// Solved at the measured attitude: the arm keeps the end-effector's
    /// orientation against the attitude the body has, not the one asked.
    Measured,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Servos {
    pub joint1: ServoCalibration,
    pub joint2: ServoCalibration,
    pub gripper: Gripper,
}

/// angle = (pulse - pulse_at_zero) / (direction · us_per_rad).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoCalibration {
    pub channel: u8,
    pub pulse_at_zero_us: f64,
    pub us_per_rad: f64,
    /// +1 or -1.
    pub direction: i8,
    /// Mechanical travel [min, max], µs.
    pub travel_us: [f64; 2],
    /// Servo speed, rad/s (in the file: deg/s).
    #[serde(rename = "speed_deg_s")]
    pub speed: f64,
    /// The servo's position-loop stiffness, N·m/rad: with it, the daemon
    /// adds the static deflection under the arm's weight to the command
    /// (docs/control.md, "Servo sag"). Absent: not compensated.
    #[serde(default)]
    pub stiffness_nm_per_rad: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gripper {
    pub channel: u8,
    pub open_us: f64,
    pub closed_us: f64,
    /// What the closed gripper holds, kg (for the servos' sag).
    #[serde(default)]
    pub payload_kg: f64,
    /// Where the sag's payload mass comes from.
    #[serde(default)]
    pub payload_source: PayloadSource,
}

/// The mass the closed gripper holds, for the servos' sag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PayloadSource {
    /// `payload_kg`.
    #[default]
    Parameter,
    /// The weight the z observer has added since the grab, over g, within
    /// [0, arm.max_payload] (for payloads of unknown mass).
    Observer,
}

/// How the IK tracker differentiates (see docs/kinematics.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrackerMethod {
    /// Fig. 4 as printed: backward differences of ζr and σb.
    Paper,
    /// ζ̇r, ζ̈r from the velocity kinematics (7)–(9).
    Exact,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IkSettings {
    pub method: TrackerMethod,
    /// Tracker step, s.
    pub dt: f64,
    /// Below this sine of the angle between the end-effector z axis and the
    /// vertical, yaw is undetermined (the paper's cases 2 and 3) and is held.
    pub singular_tol: f64,
    /// Joint-1 angle the first IK root is chosen near, degrees in the file.
    #[serde(rename = "initial_theta1_deg")]
    pub initial_theta1: f64,
    /// Where the daemon's references come from along the configured
    /// trajectories.
    #[serde(default)]
    pub references: References,
}

/// The source of the references along a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum References {
    /// The tracker's, tick by tick (σ quasi-static).
    #[default]
    QuasiStatic,
    /// The exact planner's, every configured trajectory planned at start
    /// (a trajectory it cannot plan refuses the start).
    Planned,
}

impl ServoCalibration {
    /// Pulse width for a joint angle, µs (not clamped).
    pub fn pulse_for(&self, angle: f64) -> f64 {
        self.pulse_at_zero_us + f64::from(self.direction) * self.us_per_rad * angle
    }
    /// Joint angle for a pulse width, rad.
    pub fn angle_for(&self, pulse_us: f64) -> f64 {
        (pulse_us - self.pulse_at_zero_us) / (f64::from(self.direction) * self.us_per_rad)
    }
}

impl Config {
    pub fn arm_geometry(&self) -> ArmGeometry {
        ArmGeometry {
            l0: self.arm.l0,
            l1: self.arm.l1,
            l2: self.arm.l2,
        }
    }

    /// The configuration compiled into the binary.
    pub fn embedded() -> Config {
        Self::from_toml_str(EMBEDDED_PELICAN, "<embedded config/pelican.toml>")
            .expect("the embedded configuration is validated by the test suite")
    }

    /// Parse and validate TOML text; `origin` names it in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let mut cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: origin.to_string(),
            message: e.to_string(),
        })?;
        let problems = cfg.validate();
        if !problems.is_empty() {
            let problems = problems
                .into_iter()
                .map(|mut p| {
                    p.line = line_of_key(text, &p.key);
                    p
                })
                .collect();
            return Err(ConfigError::Invalid {
                file: origin.to_string(),
                problems,
            });
        }
        cfg.convert_degrees();
        Ok(cfg)
    }

    fn convert_degrees(&mut self) {
        let r = std::f64::consts::PI / 180.0;
        for v in self
            .limits
            .theta1
            .iter_mut()
            .chain(self.limits.theta2.iter_mut())
        {
            *v *= r;
        }
        self.limits.max_tilt *= r;
        self.servos.joint1.speed *= r;
        self.servos.joint2.speed *= r;
        self.ik.initial_theta1 *= r;
    }

    /// What the serial lines must carry fits them: the setpoints in 70 % of
    /// a serial FCU link (the rest for forwarded traffic), the arm's moves
    /// in half of the SSC-32's line (its polls and replies share it). More
    /// and the queue fills and drops, or the board looks silent.
    fn check_line_capacity(&self, v: &mut Checker) {
        let d = &self.daemon;
        if let Some(baud) = serial_baud(&d.fcu) {
            let need = d.rate_hz * SETPOINT_BYTES;
            let line = f64::from(baud) / 10.0;
            if need > 0.7 * line {
                v.fail(
                    "daemon.rate_hz",
                    d.rate_hz,
                    format!(
                        "its setpoints (~{SETPOINT_BYTES} B each, {need:.0} B/s) need more than 70 % of the serial FCU link's {line:.0} B/s ({}): lower the rate or raise the baud",
                        d.fcu
                    ),
                );
            }
        }
        let need = d.servo_rate_hz * SERVO_MOVE_BYTES;
        let line = f64::from(d.servo_baud) / 10.0;
        if d.servo_baud > 0 && need > 0.5 * line {
            v.fail(
                "daemon.servo_rate_hz",
                d.servo_rate_hz,
                format!(
                    "its moves (~{SERVO_MOVE_BYTES} B each, {need:.0} B/s) need more than half of the servo line's {line:.0} B/s (servo_baud {})",
                    d.servo_baud
                ),
            );
        }
    }

    /// The daemon's keys checked again, after the command line changed
    /// some: the same ranges as in a file.
    pub fn check_daemon_keys(&self) -> Vec<Problem> {
        let mut v = Checker::default();
        self.check_daemon(&mut v);
        v.problems
    }

    /// Every physically impossible value (in file units, before conversion).
    fn validate(&self) -> Vec<Problem> {
        let mut v = Checker::default();
        self.check_vehicle(&mut v);
        self.check_servos(&mut v);
        self.check_daemon(&mut v);
        self.check_ik(&mut v);
        v.problems
    }

    /// The vehicle, the arm, the limits and the gains.
    /// The physical bounds are wide (a multirotor of 0.1–50 kg, the range of
    /// NOM_MASS): they catch a wrong unit or a typo, not an odd vehicle.
    fn check_vehicle(&self, v: &mut Checker) {
        let table = crate::params::ParamTable::new(1);
        v.in_range_open_low("environment.gravity", self.environment.gravity, 0.0, 30.0);
        let veh = &self.vehicle;
        v.parameter_range(&table, "vehicle.mass", "NOM_MASS", veh.mass);
        v.in_range_open_low("vehicle.arm_length", veh.arm_length, 0.0, 5.0);
        v.inertia("vehicle.inertia", &veh.inertia, true);
        for (i, j) in veh.inertia.iter().enumerate() {
            v.in_range_open_low(&format!("vehicle.inertia[{i}]"), *j, 0.0, 100.0);
        }
        v.in_range("vehicle.rotor_inertia", veh.rotor_inertia, 0.0, 1.0);
        for i in 0..4 {
            v.in_range_open_low(&format!("vehicle.kf[{i}]"), veh.kf[i], 0.0, 1e-2);
            v.in_range_open_low(&format!("vehicle.km[{i}]"), veh.km[i], 0.0, 1e-3);
        }
        v.in_range_open_low(
            "vehicle.max_rotor_thrust",
            veh.max_rotor_thrust,
            0.0,
            1000.0,
        );
        let arm = &self.arm;
        v.in_range_open_low("arm.l0", arm.l0, 0.0, 5.0);
        v.in_range_open_low("arm.l1", arm.l1, 0.0, 5.0);
        v.in_range_open_low("arm.l2", arm.l2, 0.0, 5.0);
        v.in_range("arm.m0", arm.m0, 0.0, 50.0);
        v.in_range_open_low("arm.m1", arm.m1, 0.0, 50.0);
        v.in_range_open_low("arm.m2", arm.m2, 0.0, 50.0);
        v.in_range("arm.link1_com_fraction", arm.link1_com_fraction, 0.0, 1.0);
        v.in_range("arm.link2_com_fraction", arm.link2_com_fraction, 0.0, 1.0);
        v.inertia("arm.link1_inertia", &arm.link1_inertia, false);
        v.inertia("arm.link2_inertia", &arm.link2_inertia, false);
        for (name, inertia) in [("link1", arm.link1_inertia), ("link2", arm.link2_inertia)] {
            for (i, j) in inertia.iter().enumerate() {
                v.in_range(&format!("arm.{name}_inertia[{i}]"), *j, 0.0, 100.0);
            }
        }
        v.in_range("arm.max_payload", arm.max_payload, 0.0, 100.0);

        let lim = &self.limits;
        v.interval("limits.theta1_deg", lim.theta1, -360.0, 360.0);
        v.interval("limits.theta2_deg", lim.theta2, -360.0, 360.0);
        v.in_range_open_low("limits.max_tilt_deg", lim.max_tilt, 0.0, 90.0);
        v.in_range_open_low("limits.joint_torque[0]", lim.joint_torque[0], 0.0, 1000.0);
        v.in_range_open_low("limits.joint_torque[1]", lim.joint_torque[1], 0.0, 1000.0);

        check_gains(v, "control", &self.control);
    }

    /// Servo calibrations, their travel against the joint limits, the gripper.
    fn check_servos(&self, v: &mut Checker) {
        let lim = &self.limits;
        let d2r = std::f64::consts::PI / 180.0;
        let s = &self.servos;
        let table = crate::params::ParamTable::new(1);
        for (name, n, servo, range) in [
            ("servos.joint1", 1, &s.joint1, lim.theta1),
            ("servos.joint2", 2, &s.joint2, lim.theta2),
        ] {
            v.channel(&format!("{name}.channel"), servo.channel);
            v.in_range(
                &format!("{name}.pulse_at_zero_us"),
                servo.pulse_at_zero_us,
                -5000.0,
                7500.0,
            );
            let param = format!("SRV{n}_US_RAD");
            v.parameter_range(
                &table,
                &format!("{name}.us_per_rad"),
                &param,
                servo.us_per_rad,
            );
            if servo.direction != 1 && servo.direction != -1 {
                v.fail(
                    &format!("{name}.direction"),
                    servo.direction as f64,
                    "must be 1 or -1".into(),
                );
            }
            v.interval(&format!("{name}.travel_us"), servo.travel_us, 500.0, 2500.0);
            let param = format!("SRV{n}_SPEED");
            v.parameter_range(&table, &format!("{name}.speed_deg_s"), &param, servo.speed);
            if let Some(k) = servo.stiffness_nm_per_rad {
                v.in_range_open_low(&format!("{name}.stiffness_nm_per_rad"), k, 0.0, 1e4);
            }
            // The joint limits must be reachable by the servo, or the IK would
            // accept targets the arm cannot take.
            if servo.us_per_rad > 0.0 && (servo.direction == 1 || servo.direction == -1) {
                for (k, deg) in range.iter().enumerate() {
                    let pulse = servo.pulse_for(deg * d2r);
                    if pulse < servo.travel_us[0] - 1e-9 || pulse > servo.travel_us[1] + 1e-9 {
                        let key = if name.ends_with('1') {
                            "limits.theta1_deg"
                        } else {
                            "limits.theta2_deg"
                        };
                        v.fail(
                            &format!("{key}[{k}]"),
                            *deg,
                            format!(
                                "needs a pulse of {pulse:.0} µs, outside {name}.travel_us [{}, {}]",
                                servo.travel_us[0], servo.travel_us[1]
                            ),
                        );
                    }
                }
            }
        }
        v.channel("servos.gripper.channel", s.gripper.channel);
        // At most what the arm is rated for (arm.max_payload).
        v.in_range(
            "servos.gripper.payload_kg",
            s.gripper.payload_kg,
            0.0,
            self.arm.max_payload,
        );
        v.in_range("servos.gripper.open_us", s.gripper.open_us, 500.0, 2500.0);
        v.in_range(
            "servos.gripper.closed_us",
            s.gripper.closed_us,
            500.0,
            2500.0,
        );
        let chans = [s.joint1.channel, s.joint2.channel, s.gripper.channel];
        if chans[0] == chans[1] || chans[0] == chans[2] || chans[1] == chans[2] {
            v.fail(
                "servos.gripper.channel",
                s.gripper.channel as f64,
                "servo channels must be distinct".into(),
            );
        }
    }

    /// The daemon: rates, links, limits of streamed targets, logs, signing.
    fn check_daemon(&self, v: &mut Checker) {
        let d = &self.daemon;
        // Keys that are MAVLink parameters too take the parameter's range:
        // one declaration (crate::params) for the file, the command line
        // and PARAM_SET.
        let table = crate::params::ParamTable::new(d.trajectories.len() + 1);
        for (key, param, x) in [
            ("daemon.rate_hz", "LOOP_RATE_HZ", d.rate_hz),
            ("daemon.telemetry_hz", "TEL_FCU_HZ", d.telemetry_hz),
            ("daemon.gcs_telemetry_hz", "TEL_GCS_HZ", d.gcs_telemetry_hz),
            ("daemon.link_timeout", "FS_LINK_TO", d.link_timeout),
            (
                "daemon.failsafe_action",
                "FS_ACTION",
                f64::from(d.failsafe_action),
            ),
            (
                "daemon.gcs_loss_action",
                "GCS_LOSS_ACT",
                f64::from(d.gcs_loss_action),
            ),
            ("daemon.gcs_loss_timeout", "GCS_LOSS_T", d.gcs_loss_timeout),
            ("daemon.thrust_max", "THR_MAX", d.thrust_max),
            (
                "daemon.thrust_model_factor",
                "THR_FACTOR",
                d.thrust_model_factor,
            ),
            ("daemon.rate_bandwidth", "RATE_BW", d.rate_bandwidth),
            ("daemon.max_body_rate", "RATE_MAX", d.max_body_rate),
            ("daemon.takeoff_speed", "TKOFF_SPEED", d.takeoff_speed),
            ("daemon.target_speed", "TGT_SPEED", d.target_speed),
            ("daemon.target_accel", "TGT_ACCEL", d.target_accel),
        ] {
            v.parameter_range(&table, key, param, x);
        }
        // A rate below 1 Hz is a typo, and its period overflows timers.
        v.in_range("daemon.servo_rate_hz", d.servo_rate_hz, 1.0, 500.0);
        self.check_line_capacity(v);
        for (i, &sys) in d.signing.allowed_systems.iter().enumerate() {
            if sys == 0 {
                v.fail(
                    &format!("daemon.signing.allowed_systems[{i}]"),
                    0.0,
                    "system 0 is the broadcast id, never a sender: must lie in [1, 255]".into(),
                );
            }
        }
        // The SSC-32's (and SSC-32U's) baud rates.
        if ![2400, 9600, 38400, 57600, 115200].contains(&d.servo_baud) {
            v.fail(
                "daemon.servo_baud",
                f64::from(d.servo_baud),
                "must be one of 2400, 9600, 38400, 57600, 115200 (the SSC-32's rates)".into(),
            );
        }
        let mut addrs = vec![("daemon.fcu".to_string(), d.fcu.clone())];
        for (i, g) in d.gcs.iter().enumerate() {
            addrs.push((format!("daemon.gcs[{i}]"), g.address.clone()));
        }
        for (key, addr) in addrs {
            if !["udpin:", "udpout:", "udpbcast:", "serial:"]
                .iter()
                .any(|k| addr.starts_with(k))
            {
                v.problems.push(Problem {
                    line: None,
                    key: if key.starts_with("daemon.gcs") {
                        "daemon.gcs".into()
                    } else {
                        key.clone()
                    },
                    value: addr.clone(),
                    why: format!(
                        "{key} must be udpin:host:port, udpout:host:port, udpbcast:host:port or serial:/dev/…:baud"
                    ),
                });
            }
        }
        if d.gcs.is_empty() {
            v.problems.push(Problem {
                line: None,
                key: "daemon.gcs".into(),
                value: "[]".into(),
                why: "needs at least one ground-station endpoint".into(),
            });
        }
        for (i, g) in d.gcs.iter().enumerate() {
            if let Some(hz) = g.stream_hz.filter(|hz| *hz != 0.0) {
                v.in_range(&format!("daemon.gcs[{i}].stream_hz"), hz, 0.1, 1000.0);
            }
        }
        if d.gcs_stream_hz != 0.0 {
            v.in_range("daemon.gcs_stream_hz", d.gcs_stream_hz, 0.1, 1000.0);
        }
        v.in_range("daemon.tlog_max_mb", d.tlog_max_mb, 0.01, 1e6);
        v.in_range("daemon.tlog_keep_mb", d.tlog_keep_mb, 0.0, 1e9);
        let hz = d.tlog_fcu_max_hz;
        if hz != 0.0 && !(hz.is_finite() && (1.0..=10_000.0).contains(&hz)) {
            v.fail(
                "daemon.tlog_fcu_max_hz",
                hz,
                "must be 0 (every frame) or lie in [1, 10000]".into(),
            );
        }
        if d.tlog_keep_mb != 0.0 && d.tlog_keep_mb < d.tlog_max_mb {
            v.fail(
                "daemon.tlog_keep_mb",
                d.tlog_keep_mb,
                format!(
                    "must be 0 (keep all) or at least daemon.tlog_max_mb ({})",
                    d.tlog_max_mb
                ),
            );
        }
        if d.trajectory_index > d.trajectories.len() {
            v.fail(
                "daemon.trajectory_index",
                d.trajectory_index as f64,
                format!(
                    "only {} trajectories are loaded (0 is daemon.trajectory)",
                    d.trajectories.len() + 1
                ),
            );
        }
        check_exposure(v, d);
        if d.tick == TickSource::Telemetry && endpoint_reach(&d.fcu) != Reach::Loopback {
            // Lockstep answers (NAMED_VALUE_INT at the sample rate) and
            // a core held until the servos answer are for the SITL.
            v.problems.push(Problem {
                line: None,
                key: "daemon.tick".into(),
                value: format!("\"telemetry\" with daemon.fcu = {:?}", d.fcu),
                why: "ticking on the FCU's samples is the lockstep SITL's mode: it needs a udpin:/udpout: FCU link on loopback".into(),
            });
        }
        if d.signing.key_file.is_some() && d.signing.passphrase.is_some() {
            v.problems.push(Problem {
                line: None,
                key: "daemon.signing".into(),
                value: "key_file and passphrase".into(),
                why: "give one of key_file and passphrase, not both".into(),
            });
        }
    }

    /// The IK settings.
    fn check_ik(&self, v: &mut Checker) {
        let lim = &self.limits;
        v.in_range_open_low("ik.dt", self.ik.dt, 0.0, 0.1);
        v.in_range_open_low("ik.singular_tol", self.ik.singular_tol, 0.0, 1e-3);
        if lim.theta1[0] <= lim.theta1[1]
            && !(lim.theta1[0]..=lim.theta1[1]).contains(&self.ik.initial_theta1)
        {
            v.fail(
                "ik.initial_theta1_deg",
                self.ik.initial_theta1,
                format!(
                    "outside limits.theta1_deg [{}, {}]",
                    lim.theta1[0], lim.theta1[1]
                ),
            );
        }
    }
}

/// A ground-station endpoint the network can reach needs a signing key (so
/// that only signed peers command), unless it is declared `insecure`.
fn check_exposure(v: &mut Checker, d: &DaemonSettings) {
    for (i, g) in d.gcs.iter().enumerate() {
        if g.insecure || d.signing.insecure || endpoint_reach(&g.address) == Reach::Loopback {
            continue;
        }
        let why = if !d.signing.has_key() {
            "reachable from the network and no signing key: set daemon.signing.key_file \
             (`aeromanip keygen`) or passphrase, or insecure = true on it (then anyone who \
             reaches it commands the vehicle)"
        } else if g.signing.unwrap_or(d.signing.gcs) == crate::mav::signing::Policy::Off {
            "signing = \"off\" on an endpoint the network reaches: use require or \
             accept_unsigned (unsigned peers then only read), or insecure = true"
        } else {
            continue;
        };
        v.problems.push(Problem {
            line: None,
            key: format!("daemon.gcs[{i}]"),
            value: format!("{:?}", g.address),
            why: why.into(),
        });
    }
}

/// Every gain positive and finite; `table` names the TOML table in messages.
/// Each gain > 0 and within its MAVLink parameter's range.
fn check_gains(v: &mut Checker, table: &str, c: &ControlGains) {
    use crate::params::{AXES, DOB_AXES};
    let params = crate::params::ParamTable::new(1);
    let joints = ["1", "2"];
    for (name, vals, param, axes) in [
        ("mn_zeta", &c.mn_zeta[..], "ZETA_MN", &AXES[..]),
        ("kp_zeta", &c.kp_zeta[..], "ZETA_KP", &AXES[..]),
        ("kd_zeta", &c.kd_zeta[..], "ZETA_KD", &AXES[..]),
        ("mn_sigma", &c.mn_sigma[..], "SIG_MN", &joints[..]),
        ("kp_sigma", &c.kp_sigma[..], "SIG_KP", &joints[..]),
        ("kd_sigma", &c.kd_sigma[..], "SIG_KD", &joints[..]),
        (
            "dob_bandwidth",
            &c.dob_bandwidth[..],
            "DOB_BW",
            &DOB_AXES[..],
        ),
    ] {
        for (i, x) in vals.iter().enumerate() {
            let key = format!("{table}.{name}[{i}]");
            v.positive(&key, *x);
            if *x > 0.0 {
                v.parameter_range(&params, &key, &format!("{param}_{}", axes[i]), *x);
            }
        }
    }
    if let Some(b) = c.ik_sigma_bandwidth {
        v.in_range_open_low(&format!("{table}.ik_sigma_bandwidth"), b, 0.0, 1000.0);
    }
}

/// A SET_ATTITUDE_TARGET frame, signed, bytes.
const SETPOINT_BYTES: f64 = 64.0;
/// An SSC-32 group move of three channels with speeds and a time, bytes.
const SERVO_MOVE_BYTES: f64 = 40.0;

/// The baud rate of a `serial:PATH:BAUD[:rtscts]` address.
pub fn serial_baud(addr: &str) -> Option<u32> {
    let rest = addr.strip_prefix("serial:")?;
    let rest = rest.strip_suffix(":rtscts").unwrap_or(rest);
    rest.rsplit_once(':')?.1.parse().ok()
}

/// A controller tuning in a file of its own: the `[control]` table of the
/// vehicle configuration plus the rate it was tuned for.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainsFile {
    /// What the tuning is, for logs and reports.
    pub name: String,
    /// Control (and sensing) rate the tuning is meant to run at, Hz.
    pub rate_hz: f64,
    pub control: ControlGains,
}

impl GainsFile {
    pub fn from_toml_str(text: &str, origin: &str) -> Result<GainsFile, ConfigError> {
        let g: GainsFile = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: origin.to_string(),
            message: e.to_string(),
        })?;
        let mut v = Checker::default();
        v.in_range_open_low("rate_hz", g.rate_hz, 0.0, 1.0e6);
        check_gains(&mut v, "control", &g.control);
        if v.problems.is_empty() {
            return Ok(g);
        }
        let problems = v
            .problems
            .into_iter()
            .map(|mut p| {
                p.line = line_of_key(text, &p.key);
                p
            })
            .collect();
        Err(ConfigError::Invalid {
            file: origin.to_string(),
            problems,
        })
    }
}

/// One refused value.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub line: Option<usize>,
    pub key: String,
    pub value: String,
    pub why: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{}", format_problems(file, problems))]
    Invalid {
        file: String,
        problems: Vec<Problem>,
    },
}

fn format_problems(file: &str, problems: &[Problem]) -> String {
    let mut s = String::new();
    for (i, p) in problems.iter().enumerate() {
        if i > 0 {
            s.push('\n');
        }
        match p.line {
            Some(l) => s.push_str(&format!("{file}:{l}: {} = {}: {}", p.key, p.value, p.why)),
            None => s.push_str(&format!("{file}: {} = {}: {}", p.key, p.value, p.why)),
        }
    }
    s
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.key, self.value, self.why)
    }
}

/// A number as a person wrote it: 1e-20, not twenty zeros.
fn compact(x: f64) -> String {
    let a = x.abs();
    if a != 0.0 && a.is_finite() && !(1e-4..1e9).contains(&a) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

#[derive(Default)]
struct Checker {
    problems: Vec<Problem>,
}

impl Checker {
    fn fail(&mut self, key: &str, value: f64, why: String) {
        self.problems.push(Problem {
            line: None,
            key: key.to_string(),
            value: compact(value),
            why,
        });
    }
    fn finite(&mut self, key: &str, x: f64) -> bool {
        if !x.is_finite() {
            self.fail(key, x, "must be a finite number".into());
            return false;
        }
        true
    }
    fn positive(&mut self, key: &str, x: f64) {
        if self.finite(key, x) && x <= 0.0 {
            self.fail(key, x, "must be greater than 0".into());
        }
    }
    fn non_negative(&mut self, key: &str, x: f64) {
        if self.finite(key, x) && x < 0.0 {
            self.fail(key, x, "must not be negative".into());
        }
    }
    fn in_range(&mut self, key: &str, x: f64, lo: f64, hi: f64) {
        if self.finite(key, x) && !(lo..=hi).contains(&x) {
            self.fail(key, x, format!("must lie in [{lo}, {hi}]"));
        }
    }
    /// `x` within the range of the MAVLink parameter `param`.
    fn parameter_range(
        &mut self,
        table: &crate::params::ParamTable,
        key: &str,
        param: &str,
        x: f64,
    ) {
        let Some(d) = table.find(param).map(|i| &table.defs()[i]) else {
            unreachable!("{param} is declared in crate::params");
        };
        if self.finite(key, x) && !(d.min..=d.max).contains(&x) {
            self.fail(
                key,
                x,
                format!(
                    "must lie in [{}, {}] (the range of parameter {param})",
                    d.min, d.max
                ),
            );
        }
    }
    fn in_range_open_low(&mut self, key: &str, x: f64, lo: f64, hi: f64) {
        if self.finite(key, x) && !(x > lo && x <= hi) {
            self.fail(key, x, format!("must lie in ({lo}, {hi}]"));
        }
    }
    fn interval(&mut self, key: &str, r: [f64; 2], lo: f64, hi: f64) {
        let ok0 = self.finite(&format!("{key}[0]"), r[0]);
        let ok1 = self.finite(&format!("{key}[1]"), r[1]);
        if !(ok0 && ok1) {
            return;
        }
        if r[0] >= r[1] {
            self.problems.push(Problem {
                line: None,
                key: key.to_string(),
                value: format!("[{}, {}]", r[0], r[1]),
                why: "minimum must be below maximum".into(),
            });
        }
        self.in_range(&format!("{key}[0]"), r[0], lo, hi);
        self.in_range(&format!("{key}[1]"), r[1], lo, hi);
    }
    fn channel(&mut self, key: &str, ch: u8) {
        if ch > 31 {
            self.fail(key, ch as f64, "SSC-32 channels are 0 to 31".into());
        }
    }
    /// Principal inertias: non-negative (positive for a body) and each at most
    /// the sum of the other two, as for any real mass distribution.
    fn inertia(&mut self, key: &str, i: &[f64; 3], strictly_positive: bool) {
        for (k, x) in i.iter().enumerate() {
            let name = format!("{key}[{k}]");
            if strictly_positive {
                self.positive(&name, *x);
            } else {
                self.non_negative(&name, *x);
            }
        }
        if i.iter().all(|x| x.is_finite()) {
            for k in 0..3 {
                let others = i[(k + 1) % 3] + i[(k + 2) % 3];
                if i[k] > others * (1.0 + 1e-9) {
                    self.fail(
                        &format!("{key}[{k}]"),
                        i[k],
                        format!("exceeds the sum of the other two principal inertias ({others}); no real body has that"),
                    );
                }
            }
        }
    }
}

/// Line (1-based) where a dotted key such as `vehicle.kf[2]` is written.
pub fn line_of_key(text: &str, key: &str) -> Option<usize> {
    let doc = toml::de::DeTable::parse(text).ok()?;
    let (path, index) = match key.find('[') {
        Some(b) => (&key[..b], key[b + 1..key.len() - 1].parse::<usize>().ok()),
        None => (key, None),
    };
    let mut parts = path.split('.');
    let first = parts.next()?;
    let mut value = doc.get_ref().get(first)?;
    for p in parts {
        value = value.get_ref().as_table()?.get(p)?;
    }
    let span = match index {
        Some(i) => value
            .get_ref()
            .as_array()
            .and_then(|a| a.get(i))
            .map(|v| v.span())
            .unwrap_or(value.span()),
        None => value.span(),
    };
    Some(
        text[..span.start.min(text.len())]
            .bytes()
            .filter(|b| *b == b'\n')
            .count()
            + 1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(replace: &str, by: &str) -> Result<Config, ConfigError> {
        assert!(
            EMBEDDED_PELICAN.contains(replace),
            "fixture text not found: {replace}"
        );
        Config::from_toml_str(&EMBEDDED_PELICAN.replacen(replace, by, 1), "test.toml")
    }

    fn with_all(edits: &[(&str, &str)]) -> Result<Config, ConfigError> {
        let mut text = EMBEDDED_PELICAN.to_string();
        for (replace, by) in edits {
            assert!(text.contains(replace), "fixture text not found: {replace}");
            text = text.replacen(replace, by, 1);
        }
        Config::from_toml_str(&text, "test.toml")
    }

    /// The error a changed embedded config is refused with.
    fn refused(replace: &str, by: &str) -> String {
        match with(replace, by) {
            Ok(_) => panic!("{replace:?} → {by:?} was accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn an_endpoint_the_network_reaches_needs_a_key_or_an_explicit_insecure() {
        let gcs = r#"gcs = ["udpout:127.0.0.1:14550"]"#;
        let open = refused(
            gcs,
            r#"gcs = ["udpout:127.0.0.1:14550", "udpin:0.0.0.0:14560"]"#,
        );
        assert!(
            open.contains("test.toml:")
                && open.contains("daemon.gcs[1]")
                && open.contains("0.0.0.0:14560"),
            "{open}"
        );
        assert!(
            open.contains("aeromanip keygen") && open.contains("insecure = true"),
            "{open}"
        );
        let key = ("# passphrase = \"…\"", "passphrase = \"x\"");
        // With a key it starts; unsigned peers there only read.
        with_all(&[(gcs, r#"gcs = "udpin:0.0.0.0:14560""#), key]).unwrap();
        let off = with_all(&[
            (
                gcs,
                r#"gcs = [{ address = "udpbcast:10.0.0.255:14550", signing = "off" }]"#,
            ),
            key,
        ])
        .unwrap_err()
        .to_string();
        assert!(
            off.contains("daemon.gcs[0]") && off.contains("signing = \"off\""),
            "{off}"
        );
        with(
            gcs,
            r#"gcs = [{ address = "udpin:0.0.0.0:14560", insecure = true }]"#,
        )
        .unwrap();
        with_all(&[
            (gcs, r#"gcs = "serial:/dev/ttyUSB0:57600""#),
            ("insecure = false", "insecure = true"),
        ])
        .unwrap();
        assert_eq!(endpoint_reach("udpin:127.0.0.1:1"), Reach::Loopback);
        assert_eq!(endpoint_reach("udpout:[::1]:1"), Reach::Loopback);
        assert_eq!(endpoint_reach("udpin:0.0.0.0:1"), Reach::Network);
        assert_eq!(endpoint_reach("udpbcast:127.255.255.255:1"), Reach::Network);
        assert_eq!(endpoint_reach("serial:/dev/ttyUSB0:57600"), Reach::Network);
        assert_eq!(endpoint_reach("udpout:localhost:14550"), Reach::Loopback);
        assert_eq!(endpoint_reach("udpin:LocalHost:14550"), Reach::Loopback);
        assert_eq!(endpoint_reach("udpout:localhost:x"), Reach::Network);
        assert_eq!(endpoint_reach("udpout:gcs.local:14550"), Reach::Network);
        assert_eq!(
            endpoint_reach("udpout:localhost.example.com:1"),
            Reach::Network
        );
    }

    #[test]
    fn ground_station_links_take_an_address_a_list_or_tables() {
        let c = with(
            r#"gcs = ["udpout:127.0.0.1:14550"]"#,
            r#"gcs = ["udpin:127.0.0.1:14560", { address = "udpout:10.0.0.2:14550", insecure = true }]"#,
        )
        .unwrap();
        assert_eq!(c.daemon.gcs.len(), 2);
        assert_eq!(c.daemon.gcs[0], GcsLink::new("udpin:127.0.0.1:14560"));
        assert!(c.daemon.gcs[1].insecure);
        let one = with_all(&[
            (
                r#"gcs = ["udpout:127.0.0.1:14550"]"#,
                r#"gcs = "udpbcast:255.255.255.255:14550""#,
            ),
            ("# passphrase = \"…\"", "passphrase = \"x\""),
        ])
        .unwrap();
        assert_eq!(
            one.daemon.gcs,
            vec![GcsLink::new("udpbcast:255.255.255.255:14550")]
        );
        let bad = refused(
            r#"gcs = ["udpout:127.0.0.1:14550"]"#,
            r#"gcs = ["tcp:1.2.3.4:5"]"#,
        );
        assert!(
            bad.contains("daemon.gcs[0]") && bad.contains("tcp:1.2.3.4:5"),
            "{bad}"
        );
        let both = refused(
            "# passphrase = \"…\"",
            "passphrase = \"x\"\nkey_file = \"k\"",
        );
        assert!(both.contains("not both"), "{both}");
        let unknown = refused("fcu = \"off\"", "fcu = \"sometimes\"");
        assert!(unknown.contains("sometimes"), "{unknown}");
        let index = refused(
            "target_speed = 0.3",
            "trajectory_index = 5\ntarget_speed = 0.3",
        );
        assert!(
            index.contains("daemon.trajectory_index") && index.contains("only 2"),
            "{index}"
        );
    }

    #[test]
    fn embedded_config_loads_with_table_i_values() {
        let c = Config::embedded();
        assert_eq!(c.vehicle.mass, 1.0);
        assert_eq!(c.vehicle.kf[1], 1.285e-5);
        assert_eq!(c.arm.l2, 0.085);
        assert!((c.limits.theta1[0] - 10f64.to_radians()).abs() < 1e-15);
        assert_eq!(c.ik.method, TrackerMethod::Exact);
    }

    #[test]
    fn negative_mass_names_file_line_key_and_value() {
        let err = refused("mass = 1.0", "mass = -1.0");
        let line = EMBEDDED_PELICAN
            .lines()
            .position(|l| l.starts_with("mass = 1.0"))
            .unwrap()
            + 1;
        assert_eq!(
            err,
            format!(
                "test.toml:{line}: vehicle.mass = -1: must lie in [0.1, 50] (the range of parameter NOM_MASS)"
            )
        );
    }

    #[test]
    fn serial_lines_too_slow_for_the_setpoints_or_the_arms_moves_are_refused() {
        let fcu = r#"fcu = "udpin:127.0.0.1:14540""#;
        let err = refused(fcu, r#"fcu = "serial:/dev/ttyS1:57600""#);
        assert!(
            err.contains("daemon.rate_hz = 250: its setpoints (~64 B each, 16000 B/s) need more than 70 % of the serial FCU link's 5760 B/s"),
            "{err}"
        );
        let ok = EMBEDDED_PELICAN.replacen(fcu, r#"fcu = "serial:/dev/ttyS1:921600:rtscts""#, 1);
        assert!(Config::from_toml_str(&ok, "t.toml").is_ok());
        let err = refused("servo_baud = 115200", "servo_baud = 9600");
        assert!(
            err.contains("daemon.servo_rate_hz = 50: its moves (~40 B each, 2000 B/s) need more than half of the servo line's 960 B/s"),
            "{err}"
        );
        assert_eq!(
            serial_baud("serial:/dev/ttyS1:921600:rtscts"),
            Some(921_600)
        );
        assert_eq!(serial_baud("udpin:0.0.0.0:14550"), None);
    }

    #[test]
    fn zero_link_length_and_reversed_limits_are_refused_together() {
        let text = EMBEDDED_PELICAN
            .replacen("l1 = 0.070", "l1 = 0.0", 1)
            .replacen(
                "theta2_deg = [-80.0, 80.0]",
                "theta2_deg = [80.0, -80.0]",
                1,
            );
        let err = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("arm.l1 = 0: must lie in (0, 5]"), "{err}");
        assert!(
            err.contains("limits.theta2_deg = [80, -80]: minimum must be below maximum"),
            "{err}"
        );
    }

    #[test]
    fn unknown_and_missing_keys_are_refused() {
        let err = refused("mass = 1.0", "mass = 1.0\nmas = 2.0");
        assert!(err.contains("unknown field `mas`"), "{err}");
        assert!(err.contains("test.toml"), "{err}");
        let line = EMBEDDED_PELICAN
            .lines()
            .find(|l| l.starts_with("rotor_inertia"))
            .unwrap();
        let err = refused(&format!("{line}\n"), "");
        assert!(err.contains("missing field `rotor_inertia`"), "{err}");
    }

    #[test]
    fn non_finite_and_impossible_inertia_are_refused() {
        let err = refused("gravity = 9.81", "gravity = nan");
        assert!(
            err.contains("environment.gravity = NaN: must be a finite number"),
            "{err}"
        );
        let err = refused(
            "inertia = [13.215e-3, 12.522e-3, 23.527e-3]",
            "inertia = [13.215e-3, 2.522e-3, 23.527e-3]",
        );
        assert!(err.contains("vehicle.inertia[2]"), "{err}");
    }

    #[test]
    fn joint_limit_outside_servo_travel_is_refused() {
        let err = refused("theta1_deg = [10.0, 170.0]", "theta1_deg = [10.0, 179.0]");
        assert!(
            err.contains("limits.theta1_deg[1] = 179: needs a pulse of"),
            "{err}"
        );
    }

    #[test]
    fn ticking_on_the_fcus_samples_needs_a_loopback_fcu_link() {
        let tick = r#"tick = "timer""#;
        assert!(
            with(tick, r#"tick = "telemetry""#).is_ok(),
            "the SITL's loopback link"
        );
        let text = EMBEDDED_PELICAN
            .replacen(tick, r#"tick = "telemetry""#, 1)
            .replacen(
                r#"fcu = "udpin:127.0.0.1:14540""#,
                r#"fcu = "serial:/dev/ttyS1:921600""#,
                1,
            );
        let err = Config::from_toml_str(&text, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("daemon.tick") && err.contains("lockstep SITL"),
            "{err}"
        );
    }

    #[test]
    fn a_tlog_total_below_one_file_is_refused() {
        let err = refused("tlog_keep_mb = 2048.0", "tlog_keep_mb = 10.0");
        assert!(
            err.contains("daemon.tlog_keep_mb = 10: must be 0 (keep all) or at least daemon.tlog_max_mb (64)"),
            "{err}"
        );
        assert!(with("tlog_keep_mb = 2048.0", "tlog_keep_mb = 0.0").is_ok());
    }

    #[test]
    fn rates_and_timeouts_that_would_panic_or_mislead_are_refused_with_their_range() {
        // Each once panicked (Duration::from_secs_f64) or was accepted.
        for (key, bad, range) in [
            ("rate_hz = 250.0", "rate_hz = 1e-20", "daemon.rate_hz = 1e-20: must lie in [50, 2000] (the range of parameter LOOP_RATE_HZ)"),
            ("telemetry_hz = 250.0", "telemetry_hz = 1e-9", "daemon.telemetry_hz = 1e-9: must lie in [10, 1000] (the range of parameter TEL_FCU_HZ)"),
            ("link_timeout = 0.5", "link_timeout = 1e30", "daemon.link_timeout = 1e30: must lie in [0.05, 10] (the range of parameter FS_LINK_TO)"),
            ("servo_rate_hz = 50.0", "servo_rate_hz = 1e-20", "daemon.servo_rate_hz = 1e-20: must lie in [1, 500]"),
            ("gcs_stream_hz = 10.0", "gcs_stream_hz = 1e-20", "daemon.gcs_stream_hz = 1e-20: must lie in [0.1, 1000]"),
        ] {
            let err = refused(key, bad);
            assert!(err.contains(range), "{bad}: {err}");
            assert!(err.contains("test.toml:"), "names the file and line: {err}");
        }
        assert!(
            with("gcs_stream_hz = 10.0", "gcs_stream_hz = 0.0").is_ok(),
            "0 is no limit"
        );
        // An endpoint's own rate (a telemetry radio's), in the same range.
        let gcs = r#"gcs = ["udpout:127.0.0.1:14550"]"#;
        let radio = r#"gcs = ["udpout:127.0.0.1:14550", { address = "udpout:127.0.0.1:14551", stream_hz = 4.0 }]"#;
        let c = with(gcs, radio).unwrap();
        assert_eq!(c.daemon.gcs[1].stream_hz, Some(4.0));
        let err = refused(gcs, &radio.replace("stream_hz = 4.0", "stream_hz = 1e-9"));
        assert!(
            err.contains("daemon.gcs[1].stream_hz = 1e-9: must lie in [0.1, 1000]"),
            "{err}"
        );
        // The file's range is the parameter's: the same declaration.
        let t = crate::params::ParamTable::new(2);
        let d = &t.defs()[t.find("LOOP_RATE_HZ").unwrap()];
        assert_eq!((d.min, d.max), (50.0, 2000.0));
    }

    #[test]
    fn servo_calibration_round_trip() {
        let c = Config::embedded();
        let s = &c.servos.joint2;
        let a = 0.3;
        assert!((s.angle_for(s.pulse_for(a)) - a).abs() < 1e-12);
    }

    #[test]
    fn line_lookup_handles_arrays() {
        let text = "[a]\nx = 1\n[b]\ny = [1,\n 2,\n 3]\n";
        assert_eq!(line_of_key(text, "a.x"), Some(2));
        assert_eq!(line_of_key(text, "b.y[2]"), Some(6));
        assert_eq!(line_of_key(text, "b.z"), None);
    }

    #[test]
    fn shipped_gains_files_load_and_a_bad_one_names_its_line() {
        let t2 = GainsFile::from_toml_str(include_str!("../config/gains/table2.toml"), "table2")
            .unwrap();
        // Table II in its own file is the vehicle file's [control], unchanged.
        assert_eq!(
            format!("{:?}", t2.control),
            format!("{:?}", Config::embedded().control)
        );
        let fast =
            GainsFile::from_toml_str(include_str!("../config/gains/dob_1khz.toml"), "dob").unwrap();
        assert_eq!(fast.rate_hz, 1000.0);
        let text = "name = \"x\"\nrate_hz = 1000.0\n[control]\nmn_zeta = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1]\nkp_zeta = [3.0, 3.0, 10.0, 3.0, 3.0, 3.0]\nkd_zeta = [1.5, 1.5, 5.0, 3.0, 3.0, -3.0]\nmn_sigma = [0.5, 0.5]\nkp_sigma = [10.0, 10.0]\nkd_sigma = [7.0, 7.0]\ndob_bandwidth = [10.0, 10.0, 10.0, 100.0, 100.0, 100.0, 100.0, 100.0]\n";
        let e = GainsFile::from_toml_str(text, "g.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("g.toml:6: control.kd_zeta[5] = -3"), "{e}");
        let e =
            GainsFile::from_toml_str(&text.replace("rate_hz = 1000.0", "rate_hz = 0.0"), "g.toml")
                .unwrap_err()
                .to_string();
        assert!(e.contains("rate_hz"), "{e}");
    }
}
