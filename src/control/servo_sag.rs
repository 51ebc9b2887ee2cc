//! Hobby servos are position loops of finite stiffness: holding the arm
//! against gravity, joint k settles Gₖ/kₖ short of its command (Gₖ the
//! holding torque of (20) for the arm and what the gripper holds, kₖ the
//! servo's stiffness). The SSC-32 reports only the pulses it was sent, so
//! nothing would see it; fed forward, the command is the target plus that
//! deflection, and the joint settles on the target.

use super::nominal::NominalModel;
use crate::config::Config;
use crate::kinematics::{idx, Q8};

#[derive(Debug, Clone, PartialEq)]
pub struct SagCompensation {
    model: NominalModel,
    /// N·m/rad per joint; None: not compensated.
    stiffness: [Option<f64>; 2],
}

impl SagCompensation {
    pub fn from_config(c: &Config) -> Self {
        let s = &c.servos;
        SagCompensation {
            model: NominalModel::from_config(c),
            stiffness: [s.joint1.stiffness_nm_per_rad, s.joint2.stiffness_nm_per_rad],
        }
    }

    /// Whether any joint is compensated.
    pub fn enabled(&self) -> bool {
        self.stiffness.iter().any(Option::is_some)
    }

    /// The static deflection, rad, with the joints at `targets`, the body
    /// at `q`'s attitude and `payload` kg at the end-effector.
    pub fn deflection(&self, q: &Q8, targets: [f64; 2], payload: f64) -> [f64; 2] {
        if !self.enabled() {
            return [0.0; 2];
        }
        let mut m = self.model;
        m.arm_mass.payload = payload;
        let mut at = *q;
        at[idx::TH1] = targets[0];
        at[idx::TH2] = targets[1];
        let g = m.gravity_forces(&at);
        let g = [g[idx::TH1], g[idx::TH2]];
        // A non-finite attitude must not move the arm: no compensation then.
        std::array::from_fn(|k| {
            let d = self.stiffness[k].map_or(0.0, |s| g[k] / s);
            if d.is_finite() {
                d
            } else {
                0.0
            }
        })
    }

    /// The commands under which the joints settle at `targets`.
    pub fn commands(&self, q: &Q8, targets: [f64; 2], payload: f64) -> [f64; 2] {
        let d = self.deflection(q, targets, payload);
        [targets[0] + d[0], targets[1] + d[1]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_stiffness(k: Option<f64>) -> SagCompensation {
        let mut c = Config::embedded();
        c.servos.joint1.stiffness_nm_per_rad = k;
        c.servos.joint2.stiffness_nm_per_rad = k;
        SagCompensation::from_config(&c)
    }

    #[test]
    fn a_servo_of_finite_stiffness_settles_on_the_target_under_the_command() {
        let s = with_stiffness(Some(20.0));
        let mut q = Q8::zeros();
        let targets = [60f64.to_radians(), 20f64.to_radians()];
        for payload in [0.0, 0.2] {
            let cmd = s.commands(&q, targets, payload);
            // The servo's torque k·(command − θ) at θ = target holds the arm.
            let mut m = s.model;
            m.arm_mass.payload = payload;
            q[idx::TH1] = targets[0];
            q[idx::TH2] = targets[1];
            let g = m.gravity_forces(&q);
            for k in 0..2 {
                let torque = 20.0 * (cmd[k] - targets[k]);
                assert!(
                    (torque - g[6 + k]).abs() < 1e-12,
                    "joint {k}: {torque} vs {}",
                    g[6 + k]
                );
            }
        }
        // The payload adds to the deflection, on both joints.
        let free = s.deflection(&q, targets, 0.0);
        let held = s.deflection(&q, targets, 0.2);
        for k in 0..2 {
            assert!(
                held[k].abs() > free[k].abs() && held[k] * free[k] > 0.0,
                "{free:?} {held:?}"
            );
        }
        // About 0.8° at joint 1 with the 200 g payload (what the SITL showed).
        assert!((0.5..1.5).contains(&held[0].to_degrees().abs()), "{held:?}");
    }

    #[test]
    fn without_a_stiffness_nothing_is_added() {
        let s = with_stiffness(None);
        let t = [1.0, 0.3];
        assert!(!s.enabled());
        assert_eq!(s.commands(&Q8::zeros(), t, 0.2), t);
    }
}
