//! What the companion knows about the FCU, in the paper's frame: every
//! message is converted from NED/FRD once, here, and each kind's age and
//! rate are kept. Time is the caller's monotonic clock, in seconds.

use crate::control::mixer::euler_to_body_rates;
use crate::control::Measurement;
use crate::frames;
use crate::kinematics::Q8;
use crate::mav::{MavHeader, MavMessage, Px4Mode};
use crate::rotation::euler_zyx_to_matrix;
use mavlink::dialects::common::*;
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
    gravity: f64,
}

impl FcuView {
    pub fn new(gravity: f64) -> Self {
        FcuView {
            system_id: None,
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
                self.armed = d
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.custom_mode = d.custom_mode;
                self.mode = Px4Mode::from_custom_mode(d.custom_mode);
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
                self.velocity = frames::world_ned_to_nwu(&Vector3::new(
                    f64::from(d.vx),
                    f64::from(d.vy),
                    f64::from(d.vz),
                ));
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

pub fn msg_id(msg: &MavMessage) -> u32 {
    use mavlink::Message;
    msg.message_id()
}
