//! What the companion knows about the FCU, in the paper's frame: every
//! message is converted from NED/FRD once, here, and each kind's age and
//! rate are kept. Time is the caller's monotonic clock, in seconds.

use crate::control::mixer::euler_to_body_rates;
use crate::control::Measurement;
use crate::frames;
use crate::kinematics::Q8;
use crate::mav::dialect::*;
use crate::mav::{MavHeader, MavMessage, Px4Mode};
use crate::rotation::euler_zyx_to_matrix;
use nalgebra::Vector3;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy)]
pub struct Seen {
    pub count: u64,
    /// When the newest one arrived, s (the caller's clock).
    pub last: f64,
    /// Smoothed rate, Hz.
    pub rate: f64,
}

#[derive(Debug, Clone)]
pub struct FcuView {
    pub system_id: Option<u8>,
    /// The heartbeat's autopilot (PX4, ArduPilot), once heard.
    pub autopilot: Option<MavAutopilot>,
    pub armed: bool,
    pub mode: Px4Mode,
    pub custom_mode: u32,
    pub landed: bool,
    /// EXTENDED_SYS_STATE says in the air, taking off or landing (false
    /// until it says).
    pub in_air: bool,
    /// World NWU.
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    /// [ψ, θ, φ] ZYX, paper frame.
    pub euler: [f64; 3],
    /// Body FLU, rad/s.
    pub body_rates: Vector3<f64>,
    /// World acceleration from HIGHRES_IMU: Rb·f + g_vec.
    pub accel: Vector3<f64>,
    /// The last HIGHRES_IMU sample's time, ms and s (the FCU's clock).
    pub sample_ms: u32,
    pub sample_time: f64,
    pub samples: u64,
    pub seen: BTreeMap<u32, Seen>,
    /// The FCU's velocity made consistent with its position.
    pub velocity_bias: VelocityBias,
    /// The FCU's parameters it has told us (PARAM_VALUE), by name: the
    /// value and when it arrived (the caller's clock).
    pub params: BTreeMap<String, (f32, f64)>,
    /// The FCU's answers to the companion's own commands: how many, and
    /// the newest `RECENT_ACKS` (number, command, result, arrival).
    pub acks: u64,
    pub recent_acks: std::collections::VecDeque<(u64, MavCmd, MavResult, f64)>,
    /// The FCU's newest STATUSTEXT and when it arrived (ArduPilot says why
    /// it refused there: "Arm: LAND mode not armable").
    pub last_text: Option<(String, f64)>,
    /// The FCU's time since boot (ATTITUDE), ms, and the reboots seen: that
    /// clock going back by more than `REBOOT_CLOCK_BACK_MS`, with the time
    /// it had reached.
    pub boot_ms: Option<u32>,
    pub reboots: u64,
    pub rebooted_at_ms: Option<u32>,
    gravity: f64,
}

/// The FCU's clock going back this much is a reboot, ms: reordered frames
/// on a jittery link go back a few ms.
pub const REBOOT_CLOCK_BACK_MS: u32 = 1000;

/// The FCU's answers kept for the companion to read (a burst of stream
/// requests gets four at once).
pub const RECENT_ACKS: usize = 16;

/// Below this frequency the velocity follows the position, rad/s: above the
/// position loops' bandwidth (about 2 rad/s), so what they act on is
/// consistent with what they hold; above it the FCU's velocity (less
/// noisy than a differentiated position) carries the detail.
pub const VELOCITY_BIAS_BANDWIDTH: f64 = 4.0;
/// The largest correction believed, m/s per axis.
pub const VELOCITY_BIAS_MAX: f64 = 1.0;
/// A sample whose position moved this much more than its velocity says is
/// a jump (an estimator reset), not a bias, m. (A threshold on the rate
/// instead would reject a noisy position's ordinary samples: 5 mm of noise
/// at 250 Hz is 1.8 m/s of rate.)
pub const POSITION_JUMP: f64 = 0.1;

/// The slow difference between the FCU's velocity estimate and the rate of
/// change of its own position estimate.
///
/// Why: PX4's EKF (SIH) reported vz = +0.2 m/s for seconds while its z rose
/// 0.015 m/s, and vx, vy wandering ±0.3 m/s at about 0.5 Hz while x, y
/// stood still. A PD on such a velocity settles at kd·bias/kp off the
/// target (0.13 m in z with the rate-mode gains), and the disturbance
/// observers cannot see it (a measurement bias is not a force). The
/// difference, low passed, is that bias; velocity + bias follows the
/// position (a complementary filter).
#[derive(Debug, Clone, Copy, Default)]
pub struct VelocityBias {
    pub bias: Vector3<f64>,
    last: Option<(f64, Vector3<f64>)>,
}

impl VelocityBias {
    /// A LOCAL_POSITION_NED sample: the FCU's time (s), position, velocity.
    pub fn update(&mut self, t: f64, p: Vector3<f64>, v: Vector3<f64>) {
        if !(p.iter().chain(v.iter()).all(|x| x.is_finite()) && t.is_finite()) {
            return;
        }
        if let Some((t0, p0)) = self.last {
            let dt = t - t0;
            let rate = (p - p0) / dt;
            // A jump (an estimator reset) is not a velocity.
            let plausible = ((p - p0) - v * dt).amax() < POSITION_JUMP;
            if dt > 0.0 && dt < 0.5 && plausible {
                let k = (VELOCITY_BIAS_BANDWIDTH * dt).min(1.0);
                self.bias += k * (rate - v - self.bias);
                self.bias = self
                    .bias
                    .map(|b| b.clamp(-VELOCITY_BIAS_MAX, VELOCITY_BIAS_MAX));
            }
        }
        self.last = Some((t, p));
    }
}

impl FcuView {
    pub fn new(gravity: f64) -> Self {
        FcuView {
            system_id: None,
            autopilot: None,
            armed: false,
            mode: Px4Mode::Other(0),
            custom_mode: 0,
            // Unknown until EXTENDED_SYS_STATE says: no take-off before.
            landed: false,
            in_air: false,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
            euler: [0.0; 3],
            body_rates: Vector3::zeros(),
            accel: Vector3::zeros(),
            sample_ms: 0,
            sample_time: 0.0,
            samples: 0,
            seen: BTreeMap::new(),
            velocity_bias: VelocityBias::default(),
            params: BTreeMap::new(),
            acks: 0,
            recent_acks: Default::default(),
            last_text: None,
            boot_ms: None,
            reboots: 0,
            rebooted_at_ms: None,
            gravity,
        }
    }

    /// Age of the newest message of a kind, s (infinite if never seen).
    pub fn age(&self, id: u32, now: f64) -> f64 {
        self.seen
            .get(&id)
            .map(|s| now - s.last)
            .unwrap_or(f64::INFINITY)
    }

    /// Age of the newest message of any kind, s (infinite if none).
    pub fn newest_age(&self, now: f64) -> f64 {
        self.seen
            .values()
            .map(|s| now - s.last)
            .fold(f64::INFINITY, f64::min)
    }

    /// Fold in one message from the FCU. Returns true for a HIGHRES_IMU
    /// sample (the tick trigger in lockstep).
    pub fn update(&mut self, h: &MavHeader, msg: &MavMessage, now: f64) -> bool {
        let id = msg_id(msg);
        let e = self.seen.entry(id).or_insert(Seen {
            count: 0,
            last: now,
            rate: 0.0,
        });
        let dt = now - e.last;
        if e.count > 0 && dt > 0.0 {
            e.rate += 0.05 * (1.0 / dt - e.rate);
        }
        e.count += 1;
        e.last = now;
        match msg {
            MavMessage::HEARTBEAT(d) => {
                if d.autopilot == MavAutopilot::MAV_AUTOPILOT_INVALID {
                    return false; // another companion, not the FCU
                }
                self.system_id = Some(h.system_id as u8);
                self.autopilot = Some(d.autopilot);
                self.armed = d
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.custom_mode = d.custom_mode;
                self.mode = Px4Mode::from_custom_mode(d.custom_mode);
            }
            MavMessage::COMMAND_ACK(a) if a.target_component == crate::mav::COMPANION_COMPONENT => {
                self.acks += 1;
                if self.recent_acks.len() == RECENT_ACKS {
                    self.recent_acks.pop_front();
                }
                self.recent_acks
                    .push_back((self.acks, a.command, a.result, now));
            }
            MavMessage::STATUSTEXT(t) => {
                let text = t.text.to_str().unwrap_or("").to_string();
                self.last_text = Some((text, now));
            }
            MavMessage::PARAM_VALUE(d) => {
                if let Ok(name) = d.param_id.to_str() {
                    let v = param_number(d.param_value, d.param_type);
                    self.params.insert(name.to_string(), (v, now));
                }
            }
            MavMessage::EXTENDED_SYS_STATE(d) => {
                use MavLandedState::*;
                self.landed = d.landed_state == MAV_LANDED_STATE_ON_GROUND;
                self.in_air = matches!(
                    d.landed_state,
                    MAV_LANDED_STATE_IN_AIR | MAV_LANDED_STATE_TAKEOFF | MAV_LANDED_STATE_LANDING
                );
            }
            MavMessage::ATTITUDE(d) => {
                if let Some(last) = self.boot_ms {
                    if d.time_boot_ms.saturating_add(REBOOT_CLOCK_BACK_MS) < last {
                        // What the FCU said before is gone with it.
                        self.reboots += 1;
                        self.rebooted_at_ms = Some(last);
                        self.params.clear();
                        self.velocity_bias = VelocityBias::default();
                    }
                }
                self.boot_ms = Some(d.time_boot_ms);
                self.euler = frames::euler_ned_frd_to_nwu_flu([
                    f64::from(d.yaw),
                    f64::from(d.pitch),
                    f64::from(d.roll),
                ]);
                self.body_rates = frames::body_frd_to_flu(&Vector3::new(
                    f64::from(d.rollspeed),
                    f64::from(d.pitchspeed),
                    f64::from(d.yawspeed),
                ));
            }
            MavMessage::LOCAL_POSITION_NED(d) => {
                self.position = frames::world_ned_to_nwu(&Vector3::new(
                    f64::from(d.x),
                    f64::from(d.y),
                    f64::from(d.z),
                ));
                let v = frames::world_ned_to_nwu(&Vector3::new(
                    f64::from(d.vx),
                    f64::from(d.vy),
                    f64::from(d.vz),
                ));
                let t = f64::from(d.time_boot_ms) * 1e-3;
                self.velocity_bias.update(t, self.position, v);
                self.velocity = v + self.velocity_bias.bias;
            }
            MavMessage::HIGHRES_IMU(d) => {
                let f = frames::body_frd_to_flu(&Vector3::new(
                    f64::from(d.xacc),
                    f64::from(d.yacc),
                    f64::from(d.zacc),
                ));
                let [psi, theta, phi] = self.euler;
                self.accel =
                    euler_zyx_to_matrix(psi, theta, phi) * f - Vector3::new(0.0, 0.0, self.gravity);
                self.sample_ms = (d.time_usec / 1000) as u32;
                self.sample_time = d.time_usec as f64 * 1e-6;
                self.samples += 1;
                return true;
            }
            _ => {}
        }
        false
    }
}

impl FcuView {
    /// The controller's measurement: the FCU's state with the joints the
    /// servos were told to hold; body rates become Euler-angle rates.
    pub fn measurement(&self, joints: [f64; 2]) -> Measurement {
        let [psi, theta, phi] = self.euler;
        let w = euler_to_body_rates(theta, phi);
        let eta_d = w
            .lu()
            .solve(&self.body_rates)
            .unwrap_or_else(Vector3::zeros);
        let (p, v) = (self.position, self.velocity);
        Measurement {
            q: Q8::from([p.x, p.y, p.z, psi, theta, phi, joints[0], joints[1]]),
            qd: Q8::from([v.x, v.y, v.z, eta_d.x, eta_d.y, eta_d.z, 0.0, 0.0]),
            accel: self.accel,
        }
    }
}

/// A PARAM_VALUE's number. PX4 sends integers bytewise (the int's bits in
/// the float: 5 arrives as 7e-45), ArduPilot as a cast (5.0); a bytewise
/// small integer is a denormal or a NaN as a float, a cast one never is.
pub fn param_number(v: f32, t: MavParamType) -> f32 {
    use MavParamType::*;
    let signed = matches!(
        t,
        MAV_PARAM_TYPE_INT8 | MAV_PARAM_TYPE_INT16 | MAV_PARAM_TYPE_INT32
    );
    let unsigned = matches!(
        t,
        MAV_PARAM_TYPE_UINT8 | MAV_PARAM_TYPE_UINT16 | MAV_PARAM_TYPE_UINT32
    );
    let bytewise = v.is_nan() || (v != 0.0 && v.abs() < f32::MIN_POSITIVE);
    match (signed, unsigned, bytewise) {
        (true, _, true) => v.to_bits() as i32 as f32,
        (_, true, true) => v.to_bits() as f32,
        _ => v,
    }
}

pub fn msg_id(msg: &MavMessage) -> u32 {
    use mavlink::Message;
    msg.message_id()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_velocity_that_disagrees_with_the_position_is_corrected_slowly() {
        let mut b = VelocityBias::default();
        // Hovering still, the velocity estimate says 0.2 m/s up.
        let v = Vector3::new(0.0, 0.0, 0.2);
        let mut t = 0.0;
        while t < 2.0 {
            b.update(t, Vector3::zeros(), v);
            t += 0.008;
        }
        // After one time constant most, not all, of it is learnt…
        let mut b = VelocityBias::default();
        let mut t = 0.0;
        while t < 1.0 / VELOCITY_BIAS_BANDWIDTH {
            b.update(t, Vector3::zeros(), v);
            t += 0.008;
        }
        assert!(
            b.bias.z < -0.2 * 0.5 && b.bias.z > -0.2 * 0.8,
            "{:?}",
            b.bias
        );
        while t < 20.0 {
            b.update(t, Vector3::zeros(), v);
            t += 0.008;
        }
        // …and in the end all of it.
        assert!((b.bias.z + 0.2).abs() < 1e-3, "{:?}", b.bias);
        assert_eq!((b.bias.x, b.bias.y), (0.0, 0.0));
    }

    #[test]
    fn integer_parameters_read_the_same_from_px4_and_ardupilot() {
        use MavParamType::*;
        let px4 = |i: i32| f32::from_bits(i as u32);
        assert_eq!(param_number(px4(5), MAV_PARAM_TYPE_INT32), 5.0);
        assert_eq!(param_number(px4(-1), MAV_PARAM_TYPE_INT32), -1.0);
        assert_eq!(param_number(px4(0), MAV_PARAM_TYPE_INT32), 0.0);
        assert_eq!(param_number(px4(200), MAV_PARAM_TYPE_UINT8), 200.0);
        // ArduPilot's cast, and reals, pass through.
        assert_eq!(param_number(5.0, MAV_PARAM_TYPE_INT32), 5.0);
        assert_eq!(param_number(-1.0, MAV_PARAM_TYPE_INT8), -1.0);
        assert_eq!(param_number(0.3, MAV_PARAM_TYPE_REAL32), 0.3);
    }

    #[test]
    fn a_consistent_velocity_is_left_alone_and_gaps_are_not_rates() {
        let mut b = VelocityBias::default();
        let v = Vector3::new(0.3, -0.1, 0.05);
        for k in 0..2000 {
            let t = k as f64 * 0.01;
            b.update(t, v * t, v);
        }
        assert!(b.bias.norm() < 1e-9, "{:?}", b.bias);
        // A 2 s gap then a jump in position (an EKF reset) is not a velocity.
        b.update(22.0, Vector3::new(5.0, 5.0, 5.0), v);
        assert!(b.bias.norm() < 1e-9);
        // A reset's jump within the window is skipped too, and so are NaNs.
        b.update(22.01, Vector3::new(5.5, 5.0, 5.0), v);
        b.update(22.02, Vector3::new(f64::NAN, 5.0, 5.0), v);
        assert!(b.bias.norm() < 1e-9, "{:?}", b.bias);
        // A steady disagreement is believed only up to the bound.
        let mut b = VelocityBias::default();
        for k in 0..100_000 {
            b.update(
                k as f64 * 0.01,
                Vector3::zeros(),
                Vector3::new(1.5, 0.0, 0.0),
            );
        }
        assert!((b.bias.x + VELOCITY_BIAS_MAX).abs() < 1e-12, "{:?}", b.bias);
    }

    #[test]
    fn the_fcus_clock_going_back_is_a_reboot_and_a_reordered_frame_is_not() {
        let h = MavHeader::default();
        let att = |ms| {
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                ..Default::default()
            })
        };
        let mut v = FcuView::new(9.81);
        v.params.insert("COM_OF_LOSS_T".into(), (0.5, 0.0));
        for ms in [10_000, 10_004, 10_001, 10_008, 9_100] {
            v.update(&h, &att(ms), 0.0);
        }
        assert_eq!(
            v.reboots, 0,
            "a few ms back is a reordered frame, 0.9 s a late one"
        );
        v.update(&h, &att(30), 0.0);
        assert_eq!(
            (v.reboots, v.rebooted_at_ms, v.boot_ms),
            (1, Some(9_100), Some(30))
        );
        assert!(v.params.is_empty(), "its parameters are read again");
        v.update(&h, &att(34), 0.0);
        assert_eq!(v.reboots, 1);
    }
}
