//! The trajectory file format (TOML, `config/trajectories/*.toml`).
//!
//! ```toml
//! name = "helix"
//! duration = 60.0                 # s at speed 1
//! speed = 1.0                     # optional replay factor
//!
//! [position]                      # kind = "helix" or "waypoints"
//! kind = "helix"
//! center = [0.0, 0.0, 1.0]
//! radius = 0.5
//! period = 20.0
//! climb = 0.5
//! ramp = 3.0
//!
//! [orientation]                   # kind = "fixed" or "waypoints"
//! kind = "waypoints"
//! start = { hover_joints_deg = [60.0, 20.0] }
//! [[orientation.segments]]
//! to = { euler_zyx_deg = [-40.0, 50.0, 35.0] }
//! duration = 20.0
//! ```
//!
//! An orientation is given either as ZYX angles of the end-effector or as the
//! joint angles (and yaw) that produce it with the body level.

use super::{
    Helix, OrientationPath, OrientationWaypoints, PositionPath, PositionWaypoints, Trajectory,
};
use crate::config::line_of_key;
use crate::kinematics::fk::{arm_rotation, JointTrig};
use crate::rotation::{euler_zyx_to_matrix, rot_z};
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryFile {
    pub name: String,
    pub duration: f64,
    #[serde(default = "one")]
    pub speed: f64,
    pub position: PositionSpec,
    pub orientation: OrientationPathSpec,
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum PositionSpec {
    Helix {
        center: [f64; 3],
        radius: f64,
        period: f64,
        #[serde(default)]
        climb: f64,
        #[serde(default)]
        ramp: f64,
        #[serde(default)]
        start_angle_deg: f64,
        #[serde(default)]
        clockwise: bool,
    },
    Waypoints {
        start: [f64; 3],
        #[serde(default)]
        start_time: f64,
        segments: Vec<PositionSegment>,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionSegment {
    pub to: [f64; 3],
    pub duration: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum OrientationPathSpec {
    Fixed {
        value: OrientationSpec,
    },
    Waypoints {
        start: OrientationSpec,
        #[serde(default)]
        start_time: f64,
        segments: Vec<OrientationSegment>,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrientationSegment {
    pub to: OrientationSpec,
    pub duration: f64,
}

/// Exactly one of `euler_zyx_deg` or `hover_joints_deg` (with optional `yaw_deg`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrientationSpec {
    pub euler_zyx_deg: Option<[f64; 3]>,
    pub hover_joints_deg: Option<[f64; 2]>,
    pub yaw_deg: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}{}: {key}: {why}", line.map(|l| format!(":{l}")).unwrap_or_default())]
    Invalid {
        file: String,
        line: Option<usize>,
        key: String,
        why: String,
    },
}

/// Parse TOML text; `origin` names it in errors.
pub fn parse_trajectory(text: &str, origin: &str) -> Result<Trajectory, TrajectoryError> {
    let spec: TrajectoryFile = toml::from_str(text).map_err(|e| TrajectoryError::Parse {
        file: origin.into(),
        message: e.to_string(),
    })?;
    spec.build().map_err(|(key, why)| TrajectoryError::Invalid {
        file: origin.into(),
        line: line_of_key(text, &key),
        key,
        why,
    })
}

type Invalid = (String, String);

/// The longest trajectory, s: one a battery could fly many times over; a
/// longer one is a typo (1e300 s once gave a plan of zero steps).
const MAX_DURATION: f64 = 86_400.0;

fn positive(key: &str, x: f64) -> Result<f64, Invalid> {
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err((
            key.into(),
            format!("{x} must be a finite number greater than 0"),
        ))
    }
}

fn finite(key: &str, x: f64) -> Result<f64, Invalid> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err((key.into(), format!("{x} is not a finite number")))
    }
}

fn vec3(key: &str, v: [f64; 3]) -> Result<Vector3<f64>, Invalid> {
    for (i, x) in v.iter().enumerate() {
        finite(&format!("{key}[{i}]"), *x)?;
    }
    Ok(Vector3::from(v))
}

impl OrientationSpec {
    fn matrix(&self, key: &str) -> Result<Matrix3<f64>, Invalid> {
        let d = std::f64::consts::PI / 180.0;
        match (self.euler_zyx_deg, self.hover_joints_deg) {
            (Some(e), None) => {
                if self.yaw_deg.is_some() {
                    return Err((
                        format!("{key}.yaw_deg"),
                        "goes with hover_joints_deg, not euler_zyx_deg".into(),
                    ));
                }
                let e = vec3(&format!("{key}.euler_zyx_deg"), e)?;
                Ok(euler_zyx_to_matrix(e.x * d, e.y * d, e.z * d))
            }
            (None, Some(j)) => {
                finite(&format!("{key}.hover_joints_deg[0]"), j[0])?;
                finite(&format!("{key}.hover_joints_deg[1]"), j[1])?;
                let yaw = finite(&format!("{key}.yaw_deg"), self.yaw_deg.unwrap_or(0.0))?;
                Ok(rot_z(yaw * d) * arm_rotation(&JointTrig::new(j[0] * d, j[1] * d)))
            }
            _ => Err((
                key.into(),
                "give exactly one of euler_zyx_deg or hover_joints_deg".into(),
            )),
        }
    }
}

impl TrajectoryFile {
    fn build(&self) -> Result<Trajectory, Invalid> {
        let duration = positive("duration", self.duration)?;
        if duration > MAX_DURATION {
            return Err((
                "duration".into(),
                format!("{duration} s is more than {MAX_DURATION} s (24 h)"),
            ));
        }
        let speed = positive("speed", self.speed)?;
        let position = match &self.position {
            PositionSpec::Helix {
                center,
                radius,
                period,
                climb,
                ramp,
                start_angle_deg,
                clockwise,
            } => {
                let ramp = finite("position.ramp", *ramp)?;
                if ramp < 0.0 || 2.0 * ramp > duration {
                    return Err((
                        "position.ramp".into(),
                        format!("{ramp} must lie in [0, duration/2 = {}]", duration / 2.0),
                    ));
                }
                PositionPath::Helix(Helix {
                    center: vec3("position.center", *center)?,
                    radius: positive("position.radius", *radius)?,
                    period: positive("position.period", *period)?,
                    climb: finite("position.climb", *climb)?,
                    ramp,
                    start_angle: finite("position.start_angle_deg", *start_angle_deg)?.to_radians(),
                    direction: if *clockwise { -1.0 } else { 1.0 },
                    duration,
                })
            }
            PositionSpec::Waypoints {
                start,
                start_time,
                segments,
            } => {
                let mut points = vec![vec3("position.start", *start)?];
                let mut durations = Vec::new();
                for (i, s) in segments.iter().enumerate() {
                    points.push(vec3(&format!("position.segments[{i}].to"), s.to)?);
                    durations.push(positive(
                        &format!("position.segments[{i}].duration"),
                        s.duration,
                    )?);
                }
                let t0 = finite("position.start_time", *start_time)?;
                check_fits("position", t0, &durations, duration)?;
                PositionPath::Waypoints(PositionWaypoints::new(points, durations, t0))
            }
        };
        let orientation = match &self.orientation {
            OrientationPathSpec::Fixed { value } => {
                OrientationPath::Fixed(value.matrix("orientation.value")?)
            }
            OrientationPathSpec::Waypoints {
                start,
                start_time,
                segments,
            } => {
                let mut rots = vec![start.matrix("orientation.start")?];
                let mut durations = Vec::new();
                for (i, s) in segments.iter().enumerate() {
                    rots.push(s.to.matrix(&format!("orientation.segments[{i}].to"))?);
                    durations.push(positive(
                        &format!("orientation.segments[{i}].duration"),
                        s.duration,
                    )?);
                }
                let t0 = finite("orientation.start_time", *start_time)?;
                check_fits("orientation", t0, &durations, duration)?;
                OrientationPath::Waypoints(OrientationWaypoints::new(rots, durations, t0))
            }
        };
        Ok(Trajectory {
            name: self.name.clone(),
            base_duration: duration,
            position,
            orientation,
            speed,
        })
    }
}

fn check_fits(what: &str, t0: f64, durations: &[f64], total: f64) -> Result<(), Invalid> {
    let end = t0 + durations.iter().sum::<f64>();
    if t0 < 0.0 || end > total + 1e-9 {
        return Err((
            format!("{what}.segments"),
            format!("run from {t0} s to {end} s, outside the trajectory's duration {total} s"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const HELIX: &str = include_str!("../../config/trajectories/helix.toml");

    #[test]
    fn shipped_files_parse() {
        let t = parse_trajectory(HELIX, "helix.toml").unwrap();
        assert_eq!(t.name, "helix");
        assert_eq!(t.duration(), 60.0);
        let fast = parse_trajectory(
            include_str!("../../config/trajectories/helix_fast.toml"),
            "f",
        )
        .unwrap();
        assert_eq!(fast.duration(), 6.0);
        assert_eq!(fast.sample(0.5).p, t.sample(5.0).p);
        parse_trajectory(
            include_str!("../../config/trajectories/point_to_point.toml"),
            "p",
        )
        .unwrap();
    }

    #[test]
    fn bad_values_name_the_key_and_line() {
        let text = HELIX.replacen("radius = 0.5", "radius = -0.5", 1);
        let err = parse_trajectory(&text, "h.toml").unwrap_err().to_string();
        let line = text.lines().position(|l| l.starts_with("radius")).unwrap() + 1;
        assert_eq!(
            err,
            format!("h.toml:{line}: position.radius: -0.5 must be a finite number greater than 0")
        );
    }

    #[test]
    fn a_duration_beyond_a_day_is_refused_not_planned_as_nothing() {
        for bad in ["1e300", "1e15", "86401.0"] {
            let text = HELIX.replacen("duration = 60.0", &format!("duration = {bad}"), 1);
            let err = parse_trajectory(&text, "h.toml").unwrap_err().to_string();
            assert!(
                err.contains("duration:") && err.contains("more than 86400 s"),
                "{bad}: {err}"
            );
        }
        let text = HELIX.replacen("duration = 60.0", "duration = 86400.0", 1);
        assert!(parse_trajectory(&text, "h.toml").is_ok());
    }

    #[test]
    fn unknown_keys_and_ambiguous_orientations_are_refused() {
        let err = parse_trajectory(
            &HELIX.replacen("radius = 0.5", "radius = 0.5\nradus = 1", 1),
            "h",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("radus"), "{err}");
        let text = "name='x'\nduration=1\n[position]\nkind='waypoints'\nstart=[0,0,1]\nsegments=[]\n\
                    [orientation]\nkind='fixed'\nvalue={euler_zyx_deg=[0,0,0], hover_joints_deg=[60,20]}\n";
        let err = parse_trajectory(text, "x").unwrap_err().to_string();
        assert!(err.contains("orientation.value: give exactly one"), "{err}");
    }

    #[test]
    fn segments_longer_than_the_trajectory_are_refused() {
        let text = "name='x'\nduration=1\n[position]\nkind='waypoints'\nstart=[0,0,1]\n\
                    segments=[{to=[0,0,2], duration=2}]\n[orientation]\nkind='fixed'\nvalue={hover_joints_deg=[60,20]}\n";
        let err = parse_trajectory(text, "x").unwrap_err().to_string();
        assert!(
            err.contains("position.segments: run from 0 s to 2 s"),
            "{err}"
        );
    }
}
