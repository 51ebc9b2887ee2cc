//! ζr, ζ̇r, ζ̈r for the controller from the end-effector reference.
//!
//! The IK tracker (Fig. 4) plans the whole q with the nominal dynamics. The
//! controller's σb,r (from the force it actually needs, (54)) can differ from
//! the plan's σ — a payload, a lost actuator — so ζr is re-solved from the
//! end-effector pose at σb,r (Fig. 7 feeds σb,r back to the IK). The arm then
//! takes up the body's attitude change and the end-effector stays on its
//! path. Rates come from the plan.

use super::{SIGMA_IN_Q, ZETA_IN_Q};
use crate::kinematics::{solve_ik, IkHint};
use crate::tracker::{TrackError, TrackPoint, Tracker, TrackerParams};
use crate::trajectory::EeReference;

/// What the ζ and σ loops track at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub zeta: [f64; 6],
    pub zeta_d: [f64; 6],
    pub zeta_dd: [f64; 6],
    /// σ̇b and σ̈b of the plan, the σ loop's rate references.
    pub sigma_d: [f64; 2],
    pub sigma_dd: [f64; 2],
}

#[derive(Debug, Clone)]
pub struct ReferenceGenerator {
    tracker: Tracker,
    hint: Option<IkHint>,
    /// Ticks where the IK at σb,r failed (a joint limit, typically during a
    /// transient) and the plan's ζr was used instead.
    pub fallbacks: u64,
}

impl ReferenceGenerator {
    pub fn new(params: TrackerParams) -> Self {
        ReferenceGenerator {
            tracker: Tracker::new(params),
            hint: None,
            fallbacks: 0,
        }
    }

    pub fn tracker_params(&self) -> &TrackerParams {
        self.tracker.params()
    }

    /// The next tick's reference; `sigma_r` is the controller's latest σb,r
    /// (None before the first tick, when the plan's σ is used). Errors only
    /// when the plan itself fails.
    pub fn step(
        &mut self,
        ee: &EeReference,
        sigma_r: Option<[f64; 2]>,
    ) -> Result<(Reference, TrackPoint), TrackError> {
        self.step_planned(ee, sigma_r, None)
    }

    /// [`step`](Self::step), with the plan's point at this time in place
    /// of the quasi-static tracker's (the exact planner's, planned before
    /// flight). The tracker still steps, so that it can take over; while
    /// the plan stands in, the tracker's own failure (its quasi-static σ
    /// out of reach near the top speed) does not end the flight.
    pub fn step_planned(
        &mut self,
        ee: &EeReference,
        sigma_r: Option<[f64; 2]>,
        planned: Option<&TrackPoint>,
    ) -> Result<(Reference, TrackPoint), TrackError> {
        let tracked = self.tracker.step(ee);
        let plan = match planned {
            Some(p) => *p,
            None => tracked?,
        };
        let pick =
            |v: &crate::kinematics::Q8| -> [f64; 6] { std::array::from_fn(|i| v[ZETA_IN_Q[i]]) };
        let mut zeta = pick(&plan.q);
        if let Some(sigma) = sigma_r {
            let hint = self.hint.unwrap_or_else(|| IkHint::continuing(&zeta));
            // Where σb,r asks the arm for something it cannot do, the plan
            // (feasible by construction) stands in: the tick goes on.
            match self.solve_at(ee, sigma, &hint) {
                Ok(sol) => zeta = sol.zeta,
                Err(_) => self.fallbacks += 1,
            }
        }
        self.hint = Some(IkHint::continuing(&zeta));
        let reference = Reference {
            zeta,
            zeta_d: pick(&plan.qd),
            zeta_dd: pick(&plan.qdd),
            sigma_d: [plan.qd[SIGMA_IN_Q[0]], plan.qd[SIGMA_IN_Q[1]]],
            sigma_dd: [plan.qdd[SIGMA_IN_Q[0]], plan.qdd[SIGMA_IN_Q[1]]],
        };
        Ok((reference, plan))
    }
}

impl ReferenceGenerator {
    /// The joints that put the end-effector's orientation at `ee` with the
    /// body at `sigma` (None where the IK fails).
    pub fn joints_at(&self, ee: &EeReference, sigma: [f64; 2]) -> Option<[f64; 2]> {
        let hint = self.hint?;
        self.solve_at(ee, sigma, &hint)
            .ok()
            .map(|s| [s.zeta[4], s.zeta[5]])
    }

    /// The IK at `sigma` with the tracker's arm and limits.
    fn solve_at(
        &self,
        ee: &EeReference,
        sigma: [f64; 2],
        hint: &IkHint,
    ) -> Result<crate::kinematics::IkSolution, crate::kinematics::IkError> {
        let p = self.tracker.params();
        solve_ik(
            &p.geometry,
            &ee.p,
            &ee.r,
            sigma,
            hint,
            p.limits.as_ref(),
            p.singular_tol,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::trajectory::parse_trajectory;

    #[test]
    fn an_infeasible_sigma_falls_back_to_the_plan() {
        let c = Config::embedded();
        let t = parse_trajectory(
            include_str!("../../config/trajectories/helix_fixed.toml"),
            "helix_fixed.toml",
        )
        .unwrap();
        let mut g = ReferenceGenerator::new(TrackerParams::from_config(&c));
        let (r0, plan) = g.step(&t.sample(0.0), None).unwrap();
        assert_eq!(r0.zeta[4], plan.q[6]);
        // A 1 rad roll would need joint 1 far outside its limits.
        let (r1, plan1) = g.step(&t.sample(0.001), Some([0.0, 1.0])).unwrap();
        assert_eq!(g.fallbacks, 1);
        assert_eq!(r1.zeta[4], plan1.q[6]);
        // A small one is taken.
        let (r2, plan2) = g.step(&t.sample(0.002), Some([0.01, -0.01])).unwrap();
        assert_eq!(g.fallbacks, 1);
        assert!((r2.zeta[4] - plan2.q[6]).abs() > 1e-4);
    }
}
