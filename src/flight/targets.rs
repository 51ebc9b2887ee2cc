//! Streamed end-effector targets (SET_POSITION_TARGET_LOCAL_NED or
//! SET_ATTITUDE_TARGET to the companion, while hovering): checked, then
//! flown on a limit-respecting path from the reference now.

use super::companion::{Companion, Outbox};
use super::follow::Follow;
use crate::control::ControlLoop;
use crate::frames;
use crate::mav::dialect::*;
use crate::mav::MavMessage;
use crate::rotation::{quaternion_to_matrix, rotation_angle_between};
use crate::supervisor::State;
use crate::tracker::TrackerParams;
use crate::trajectory::live_target::{TargetLimits, TargetPath};
use crate::trajectory::EeReference;
use nalgebra::{Matrix3, Vector3};

/// Streamed targets older than this no longer count as a stream, s.
pub const STREAM_TIMEOUT: f64 = 1.0;
/// Angular limits of paths to streamed targets.
const RATE: f64 = 0.5;
const ANGULAR_ACCEL: f64 = 1.0;
/// Streamed targets must keep the body this high, m.
pub const MIN_BODY_HEIGHT: f64 = 0.5;
/// One refusal line per this many seconds of a refused stream.
const REFUSAL_EVERY: f64 = 5.0;

/// When targets last came (the companion's clock).
#[derive(Debug, Clone, Default)]
pub struct TargetStream {
    last: Option<f64>,
    last_refused: Option<f64>,
}

impl Companion {
    /// A streamed target from `sender` (sys, comp): `t` the control clock,
    /// `now` the companion's.
    pub fn target(
        &mut self,
        msg: &MavMessage,
        sender: (u8, u8),
        t: f64,
        now: f64,
        out: &mut Outbox,
    ) {
        let state = self.sup.state();
        // The new path starts from the reference now, not the last tick's.
        let base = match &self.follow {
            Follow::Live { path } => Some((path.target_p, path.target_r, path.sample(t))),
            Follow::Hold { at } => Some((at.p, at.r, *at)),
            _ => None,
        };
        // A target moves the end-effector: not with an arm that cannot follow.
        let arm = self.servo_up == Some(true);
        let Some((p0, r0, from)) = base.filter(|_| state == State::Hovering && arm) else {
            self.targets.last = None;
            if self
                .targets
                .last_refused
                .is_none_or(|l| t - l > REFUSAL_EVERY)
            {
                self.targets.last_refused = Some(t);
                let why = if state == State::Hovering {
                    "target ignored: servo controller not answering".to_string()
                } else {
                    format!("target ignored: only while HOVERING ({state})")
                };
                out.say(MavSeverity::MAV_SEVERITY_WARNING, &why);
            }
            return;
        };
        let (p, r) = match decode(msg, p0, r0) {
            Ok(Some(pr)) => pr,
            Ok(None) => return,
            Err(why) => {
                out.say(MavSeverity::MAV_SEVERITY_WARNING, why);
                return;
            }
        };
        // Unchanged targets (a steady stream) keep the path already planned.
        if let Follow::Live { path } = &self.follow {
            if (path.target_p - p).norm() < 1e-4
                && rotation_angle_between(&path.target_r, &r) < 1e-4
            {
                self.targets.last = Some(now);
                return;
            }
        }
        if let Some(why) = self.unreachable(&p, &r) {
            tracing::warn!(target = ?p, %why, "target refused");
            out.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("target refused: {why}"),
            );
            return;
        }
        let lim = TargetLimits {
            speed: self.cfg.daemon.target_speed,
            accel: self.cfg.daemon.target_accel,
            rate: RATE,
            angular_accel: ANGULAR_ACCEL,
        };
        let path = TargetPath::plan(t, &from, p, r, &lim);
        if self.targets.last.is_none() {
            tracing::info!(?sender, target = ?p, duration = path.duration(), "streamed target: path planned");
        }
        self.targets.last = Some(now);
        self.follow = Follow::Live {
            path: Box::new(path),
        };
    }

    /// A stream that stopped: the path goes on to its last target and holds.
    pub(super) fn targets_housekeeping(&mut self, now: f64, out: &mut Outbox) {
        if let (Follow::Live { .. }, Some(l)) = (&self.follow, self.targets.last) {
            if now - l > STREAM_TIMEOUT {
                self.targets.last = None;
                tracing::info!("target stream stopped: holding the last target");
                out.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "target stream stopped: holding",
                );
            }
        }
    }

    /// Why the end-effector could not be held at (p, r): the IK at rest
    /// within the joint limits, the body clear of the ground.
    pub fn unreachable(&self, p: &Vector3<f64>, r: &Matrix3<f64>) -> Option<String> {
        let at = EeReference {
            p: *p,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            r: *r,
            w: Vector3::zeros(),
            wd: Vector3::zeros(),
        };
        let tp = TrackerParams::from_config(&self.cfg);
        let (reference, q) = match ControlLoop::plan_at_rest(&tp, &at) {
            Err(e) => return Some(format!("no IK solution ({e})")),
            Ok(x) => x,
        };
        let l = &self.cfg.limits;
        let [t1, t2] = [reference.zeta[4], reference.zeta[5]];
        if !(l.theta1[0]..=l.theta1[1]).contains(&t1) || !(l.theta2[0]..=l.theta2[1]).contains(&t2)
        {
            return Some("outside the joint limits".into());
        }
        if q[2] < MIN_BODY_HEIGHT {
            return Some(format!("body would be {:.2} m above ground", q[2]));
        }
        None
    }
}

/// A position and an orientation, world NWU.
type Pose = (Vector3<f64>, Matrix3<f64>);

/// The target's pose in the paper's frame; `p0`, `r0` fill what the message
/// leaves out. Ok(None): nothing to act on.
fn decode(
    msg: &MavMessage,
    p0: Vector3<f64>,
    r0: Matrix3<f64>,
) -> Result<Option<Pose>, &'static str> {
    match msg {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) => {
            let ignore = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE;
            if m.type_mask.intersects(ignore) || m.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED
            {
                return Err("target ignored: needs a LOCAL_NED position");
            }
            let p = frames::world_ned_to_nwu(&Vector3::new(m.x.into(), m.y.into(), m.z.into()));
            Ok(p.iter().all(|x| x.is_finite()).then_some((p, r0)))
        }
        MavMessage::SET_ATTITUDE_TARGET(m) => {
            if m.type_mask
                .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
            {
                return Ok(None);
            }
            let q = frames::quaternion_ned_frd_to_nwu_flu(m.q.map(f64::from));
            let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !(n > 0.5 && n < 1.5) {
                return Err("target ignored: quaternion not unit");
            }
            Ok(Some((p0, quaternion_to_matrix(q.map(|x| x / n)))))
        }
        _ => Ok(None),
    }
}
