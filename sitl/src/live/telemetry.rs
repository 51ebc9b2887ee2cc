//! What the emulated FCU's sensors report and how it goes on the wire:
//! the plant's state with noise, as ATTITUDE, ATTITUDE_QUATERNION,
//! LOCAL_POSITION_NED and HIGHRES_IMU in NED/FRD.
//!
//! The conversion to NED/FRD here is the SITL's own, written from the
//! convention (NED = NWU with y and z negated; FRD = FLU likewise, so
//! R_ned_frd = T·R_nwu_flu·T with T = diag(1, −1, −1)), not the daemon's
//! `frames` module: an error in one is caught by the other.

use crate::fcu::control::FcuState;
use crate::ned::{from_zyx, ned, zyx, T};
use aeromanip::mav::dialect::*;
use aeromanip::mav::MavMessage;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// The plant's true state, world NWU / body FLU.
pub struct Truth {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    /// Body → world.
    pub r: Matrix3<f64>,
    pub w: Vector3<f64>,
    /// World acceleration.
    pub accel: Vector3<f64>,
}

/// The state as the sensors see it.
#[derive(Debug, Clone, Default)]
pub struct Sensed {
    p: Vector3<f64>,
    v: Vector3<f64>,
    w: Vector3<f64>,
    r: Matrix3<f64>,
    /// Specific force, body FLU.
    f: Vector3<f64>,
}

/// The sample's time as HIGHRES_IMU carries it, and the ms the other
/// messages (and the daemon, truncating) derive from it.
fn stamps(t: f64) -> (u64, u32) {
    let us = (t * 1e6).round() as u64;
    (us, (us / 1000) as u32)
}

impl Sensed {
    /// Noise on every signal: position, velocity, body rates, the ZYX
    /// angles, the specific force (in that order, one draw per component).
    pub fn from_truth(t: &Truth, gravity: f64, mut noise: impl FnMut(f64) -> f64) -> Self {
        let mut n3 = |x: Vector3<f64>| x.map(&mut noise);
        let p = n3(t.p);
        let v = n3(t.v);
        let w = n3(t.w);
        let (yaw, pitch, roll) = zyx(&t.r);
        let e = n3(Vector3::new(yaw, pitch, roll));
        let f = t.r.transpose() * (t.accel + Vector3::new(0.0, 0.0, gravity));
        let f = n3(f);
        Sensed {
            p,
            v,
            w,
            r: from_zyx(e.x, e.y, e.z),
            f,
        }
    }

    /// The estimate's error beyond the white noise: position and velocity.
    pub fn offset(&mut self, dp: Vector3<f64>, dv: Vector3<f64>) {
        self.p += dp;
        self.v += dv;
    }

    pub fn estimate(&self) -> FcuState {
        FcuState {
            p: self.p,
            v: self.v,
            r: self.r,
            w: self.w,
        }
    }

    /// One of the FCU's messages (by id) at t, if it is built here.
    pub fn message(&self, id: u32, t: f64) -> Option<MavMessage> {
        let (_, ms) = stamps(t);
        let w = ned(&self.w);
        let r = T * self.r * T;
        Some(match id {
            30 => {
                let (yaw, pitch, roll) = zyx(&r);
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: ms,
                    roll: roll as f32,
                    pitch: pitch as f32,
                    yaw: yaw as f32,
                    rollspeed: w.x as f32,
                    pitchspeed: w.y as f32,
                    yawspeed: w.z as f32,
                })
            }
            31 => {
                let q = UnitQuaternion::from_matrix(&r);
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: ms,
                    q1: q.w as f32,
                    q2: q.i as f32,
                    q3: q.j as f32,
                    q4: q.k as f32,
                    rollspeed: w.x as f32,
                    pitchspeed: w.y as f32,
                    yawspeed: w.z as f32,
                    repr_offset_q: [0.0; 4],
                })
            }
            32 => {
                let (p, v) = (ned(&self.p), ned(&self.v));
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: ms,
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                    vx: v.x as f32,
                    vy: v.y as f32,
                    vz: v.z as f32,
                })
            }
            _ => return None,
        })
    }

    /// ArduPilot's AHRS2 from the same estimate (NED angles, height up).
    pub fn ahrs2(&self) -> MavMessage {
        let (yaw, pitch, roll) = zyx(&(T * self.r * T));
        crate::fcu::ardupilot::ahrs2(roll as f32, pitch as f32, yaw as f32, self.p.z as f32)
    }

    pub fn highres_imu(&self, t: f64) -> MavMessage {
        let (us, _) = stamps(t);
        let (a, w) = (ned(&self.f), ned(&self.w));
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: us,
            xacc: a.x as f32,
            yacc: a.y as f32,
            zacc: a.z as f32,
            xgyro: w.x as f32,
            ygyro: w.y as f32,
            zgyro: w.z as f32,
            fields_updated: HighresImuUpdatedFlags::all(),
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nose_left_yaw_and_a_climb_go_out_as_negative_ned_values() {
        let truth = Truth {
            p: Vector3::new(1.0, 2.0, 3.0),
            v: Vector3::new(0.0, 0.0, 0.5),
            r: from_zyx(0.3, 0.1, -0.2),
            w: Vector3::new(0.0, 0.0, 0.4),
            accel: Vector3::zeros(),
        };
        let s = Sensed::from_truth(&truth, 9.81, |x| x);
        let Some(MavMessage::ATTITUDE(a)) = s.message(30, 1.0) else {
            panic!()
        };
        // Yaw to the left (NWU +z) is negative about NED's down; pitch
        // flips; roll stays.
        assert!((f64::from(a.yaw) + 0.3).abs() < 1e-6, "{}", a.yaw);
        assert!((f64::from(a.pitch) + 0.1).abs() < 1e-6);
        assert!((f64::from(a.roll) + 0.2).abs() < 1e-6);
        assert!((f64::from(a.yawspeed) + 0.4).abs() < 1e-6);
        let Some(MavMessage::LOCAL_POSITION_NED(l)) = s.message(32, 1.0) else {
            panic!()
        };
        assert_eq!((l.x, l.y, l.z, l.vz), (1.0, -2.0, -3.0, -0.5));
        // Hovering level: the accelerometer reads −g along FRD's z.
        let level = Truth {
            r: Matrix3::identity(),
            ..truth
        };
        let MavMessage::HIGHRES_IMU(i) = Sensed::from_truth(&level, 9.81, |x| x).highres_imu(2.5)
        else {
            panic!()
        };
        assert!((f64::from(i.zacc) + 9.81).abs() < 1e-5 && i.time_usec == 2_500_000);
    }
}
