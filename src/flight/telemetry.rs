//! The companion's telemetry to ground stations, as common messages a
//! pymavlink or MAVExplorer user can plot (the mapping is in
//! docs/mavlink.md). Poses and the reference go out in NED like every
//! other MAVLink position; the internal vectors (DEBUG_VECT) stay in the
//! paper's frame (world NWU), as their names say.

use crate::config::Config;
use crate::control::Measurement;
use crate::frames;
use crate::kinematics::{ee_motion, fk, Q8};
use crate::mav::dialect::*;
use crate::mav::MavMessage;
use crate::rotation::{matrix_to_euler_zyx, matrix_to_quaternion, so3_log};
use crate::ssc32::poll_monitor::PollCounts;
use crate::supervisor::State;
use crate::trajectory::EeReference;
use nalgebra::Vector3;

/// One tick's worth of what the telemetry reports.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub time_boot_ms: u32,
    pub m: Measurement,
    pub reference: Option<EeReference>,
    pub dob: Option<[f64; 8]>,
    pub joints_cmd: [f64; 2],
    pub joints_est: [f64; 2],
    pub gripper_closed: bool,
    pub state: State,
    pub timing: LoopTiming,
    pub ik_fallbacks: u64,
    /// The servo controller answers its polls.
    pub servo_ok: bool,
    /// What its polls found (the shell's servo port counts them).
    pub servo_polls: PollCounts,
}

/// How the control task kept time over the last report period (the shell
/// measures it).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoopTiming {
    pub loop_rate_hz: f64,
    pub tick_mean_ms: f64,
    pub tick_max_ms: f64,
    /// HIGHRES_IMU arrival to its setpoint queued, ms.
    pub latency_mean_ms: f64,
    pub latency_max_ms: f64,
    pub overruns: u64,
}

/// The state's number in NAMED_VALUE_INT "STATE" and the heartbeat's custom_mode.
pub fn state_number(s: State) -> i32 {
    match s {
        State::Idle => 0,
        State::TakingOff => 1,
        State::Hovering => 2,
        State::Tracking => 3,
        State::Holding => 4,
        State::Landing => 5,
        State::Failsafe => 6,
    }
}

fn vect(name: &str, ms: u32, v: [f64; 3]) -> MavMessage {
    MavMessage::DEBUG_VECT(DEBUG_VECT_DATA {
        time_usec: u64::from(ms) * 1000,
        x: v[0] as f32,
        y: v[1] as f32,
        z: v[2] as f32,
        name: name.into(),
    })
}

fn named_int(name: &str, ms: u32, v: i64) -> MavMessage {
    MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA {
        time_boot_ms: ms,
        value: v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32,
        name: name.into(),
    })
}

/// The end-effector pose measured now (FK of the measurement), world NWU.
pub fn ee_pose(cfg: &Config, m: &Measurement) -> (Vector3<f64>, nalgebra::Matrix3<f64>) {
    let pose = fk(&cfg.arm_geometry(), &m.q);
    (pose.p, pose.r)
}

/// DEBUG_FLOAT_ARRAY ids: a ground station tells the arrays apart by these
/// (and shows the names).
pub const EE_STATE_ID: u16 = 1;
pub const EE_REF_ID: u16 = 2;

fn float_array(name: &str, id: u16, ms: u32, values: &[f64]) -> MavMessage {
    let mut data = [0f32; 58];
    for (d, v) in data.iter_mut().zip(values) {
        *d = *v as f32;
    }
    MavMessage::DEBUG_FLOAT_ARRAY(DEBUG_FLOAT_ARRAY_DATA {
        time_usec: u64::from(ms) * 1000,
        array_id: id,
        name: name.into(),
        data,
    })
}

/// The end-effector state measured, as DEBUG_FLOAT_ARRAY "EE_STATE" (not
/// ODOMETRY or any other vehicle-state message: MAVSDK and QGroundControl
/// take those, from any component of the vehicle's system, for the
/// vehicle's own). data: x, y, z NED; q (w, x, y, z) of the end-effector
/// frame NED/FRD; vx, vy, vz NED; angular velocity in the end-effector
/// frame, FRD.
pub fn ee_state(cfg: &Config, s: &Sample) -> MavMessage {
    let g = cfg.arm_geometry();
    let (p, r) = ee_pose(cfg, &s.m);
    let (twist, _) = ee_motion(&g, &s.m.q, &s.m.qd, &Q8::zeros());
    let v = frames::world_nwu_to_ned(&Vector3::new(twist[0], twist[1], twist[2]));
    let w_ee = r.transpose() * Vector3::new(twist[3], twist[4], twist[5]);
    let w = frames::body_flu_to_frd(&w_ee);
    let pn = frames::world_nwu_to_ned(&p);
    let q = frames::quaternion_nwu_flu_to_ned_frd(matrix_to_quaternion(&r));
    let values = [
        pn.x, pn.y, pn.z, q[0], q[1], q[2], q[3], v.x, v.y, v.z, w.x, w.y, w.z,
    ];
    float_array("EE_STATE", EE_STATE_ID, s.time_boot_ms, &values)
}

/// The end-effector reference, as DEBUG_FLOAT_ARRAY "EE_REF". data: x, y,
/// z NED; q (w, x, y, z) NED/FRD; vx, vy, vz NED; ax, ay, az NED.
pub fn ee_reference(s: &Sample, r: &EeReference) -> MavMessage {
    let p = frames::world_nwu_to_ned(&r.p);
    let v = frames::world_nwu_to_ned(&r.v);
    let a = frames::world_nwu_to_ned(&r.a);
    let q = frames::quaternion_nwu_flu_to_ned_frd(matrix_to_quaternion(&r.r));
    let values = [
        p.x, p.y, p.z, q[0], q[1], q[2], q[3], v.x, v.y, v.z, a.x, a.y, a.z,
    ];
    float_array("EE_REF", EE_REF_ID, s.time_boot_ms, &values)
}

/// The slow part of the report goes this often, s.
pub const SLOW_EVERY: f64 = 1.0;

/// One report: what a ground station plots live (the end-effector, its
/// reference and error, the state) every time; with `full`, the internals
/// too (attitudes, joints, loop timing, observers, counters), which a
/// telemetry radio cannot carry at 10 Hz.
pub fn report(cfg: &Config, s: &Sample, full: bool) -> Vec<MavMessage> {
    let ms = s.time_boot_ms;
    let l = &s.timing;
    let (p, r) = ee_pose(cfg, &s.m);
    let bad = s.servo_polls.bad_replies + s.servo_polls.stray_bytes;
    let mut out = vec![
        ee_state(cfg, s),
        named_int("STATE", ms, i64::from(state_number(s.state))),
    ];
    if let Some(rf) = &s.reference {
        let e = rf.p - p;
        let ae = so3_log(&(rf.r * r.transpose()));
        out.push(ee_reference(s, rf));
        out.push(vect("EE_ERR", ms, [e.x, e.y, e.z]));
        out.push(vect("EE_AERR", ms, [ae.x, ae.y, ae.z]));
    }
    if !full {
        return out;
    }
    out.extend([
        vect("EE_ATT", ms, matrix_to_euler_zyx(&r)),
        vect(
            "JOINT_CMD",
            ms,
            [
                s.joints_cmd[0],
                s.joints_cmd[1],
                f64::from(u8::from(s.gripper_closed)),
            ],
        ),
        vect("JOINT_EST", ms, [s.joints_est[0], s.joints_est[1], 0.0]),
        vect("LOOP", ms, [l.loop_rate_hz, l.tick_mean_ms, l.tick_max_ms]),
        vect("LATENCY", ms, [l.latency_mean_ms, l.latency_max_ms, 0.0]),
        named_int("OVERRUNS", ms, l.overruns as i64),
        named_int("IK_FALLBK", ms, s.ik_fallbacks as i64),
        named_int("SERVO_OK", ms, i64::from(s.servo_ok)),
        named_int("SERVO_BAD", ms, bad as i64),
        named_int("SERVO_MISS", ms, s.servo_polls.missed as i64),
    ]);
    if let Some(rf) = &s.reference {
        out.push(vect("EE_REF_ATT", ms, matrix_to_euler_zyx(&rf.r)));
    }
    if let Some(d) = s.dob {
        out.push(vect("DOB_F", ms, [d[0], d[1], d[2]]));
        out.push(vect("DOB_M", ms, [d[3], d[4], d[5]]));
        out.push(vect("DOB_J", ms, [d[6], d[7], 0.0]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_report_puts_the_end_effector_in_ned_and_the_error_in_nwu() {
        let cfg = Config::embedded();
        let q = Q8::from([1.0, 2.0, 3.0, 0.3, 0.0, 0.0, 0.2, 0.3]);
        let m = Measurement {
            q,
            qd: Q8::zeros(),
            accel: Vector3::zeros(),
        };
        let (p, r) = ee_pose(&cfg, &m);
        let reference = EeReference {
            p: p + Vector3::new(0.1, 0.0, 0.0),
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r,
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        };
        let s = Sample {
            time_boot_ms: 1234,
            m,
            reference: Some(reference),
            dob: Some([0.0; 8]),
            joints_cmd: [0.2, 0.3],
            joints_est: [0.2, 0.3],
            gripper_closed: true,
            state: State::Tracking,
            timing: LoopTiming {
                loop_rate_hz: 250.0,
                tick_mean_ms: 0.1,
                tick_max_ms: 0.3,
                latency_mean_ms: 0.1,
                latency_max_ms: 0.2,
                overruns: 0,
            },
            ik_fallbacks: 0,
            servo_ok: true,
            servo_polls: PollCounts::default(),
        };
        // The fast part is a subset of the full report.
        let fast = report(&cfg, &s, false);
        let msgs = report(&cfg, &s, true);
        assert!(fast.len() < msgs.len() && fast.iter().all(|m| msgs.contains(m)));
        let array = |name: &str| {
            msgs.iter()
                .find_map(|m| match m {
                    MavMessage::DEBUG_FLOAT_ARRAY(a) if a.name.to_str().unwrap() == name => {
                        Some(a.data)
                    }
                    _ => None,
                })
                .unwrap()
        };
        // Nothing a client would take for the vehicle's own state.
        assert!(!msgs.iter().any(|m| matches!(
            m,
            MavMessage::ODOMETRY(_) | MavMessage::POSITION_TARGET_LOCAL_NED(_)
        )));
        let (o, rf) = (array("EE_STATE"), array("EE_REF"));
        // NWU → NED: north stays, west becomes −east, up becomes −down.
        assert!((f64::from(o[0]) - p.x).abs() < 1e-5);
        assert!((f64::from(o[1]) + p.y).abs() < 1e-5);
        assert!((f64::from(o[2]) + p.z).abs() < 1e-5);
        assert!((f64::from(rf[0]) - p.x - 0.1).abs() < 1e-5);
        // The same orientation in both, a unit quaternion.
        let qn: f32 = o[3..7].iter().map(|x| x * x).sum();
        assert!((qn - 1.0).abs() < 1e-5 && o[3..7] == rf[3..7]);
        let err = msgs.iter().find_map(|m| match m {
            MavMessage::DEBUG_VECT(d) if d.name.to_str().unwrap() == "EE_ERR" => Some(d.clone()),
            _ => None,
        });
        let e = err.unwrap();
        assert!((e.x - 0.1).abs() < 1e-6 && e.y.abs() < 1e-6 && e.z.abs() < 1e-6);
        let state = msgs.iter().find_map(|m| match m {
            MavMessage::NAMED_VALUE_INT(n) if n.name.to_str().unwrap() == "STATE" => Some(n.value),
            _ => None,
        });
        assert_eq!(state, Some(3));
        for m in &msgs {
            if let MavMessage::DEBUG_VECT(d) = m {
                assert!(d.name.to_str().unwrap().len() <= 10);
            }
            if let MavMessage::DEBUG_FLOAT_ARRAY(d) = m {
                assert!(d.name.to_str().unwrap().len() <= 10);
            }
        }
    }
}
