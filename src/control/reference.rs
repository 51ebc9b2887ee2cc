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
}

impl ReferenceGenerator {
    pub fn new(params: TrackerParams) -> Self {
        ReferenceGenerator {
            tracker: Tracker::new(params),
            hint: None,
        }
    }

    pub fn tracker_params(&self) -> &TrackerParams {
        self.tracker.params()
    }

    /// The next tick's reference; `sigma_r` is the controller's latest σb,r
    /// (None before the first tick, when the plan's σ is used).
    pub fn step(
        &mut self,
        ee: &EeReference,
        sigma_r: Option<[f64; 2]>,
    ) -> Result<(Reference, TrackPoint), TrackError> {
        let plan = self.tracker.step(ee)?;
        let pick =
            |v: &crate::kinematics::Q8| -> [f64; 6] { std::array::from_fn(|i| v[ZETA_IN_Q[i]]) };
        let mut zeta = pick(&plan.q);
        if let Some(sigma) = sigma_r {
            let p = self.tracker.params();
            let hint = self.hint.unwrap_or_else(|| IkHint::continuing(&zeta));
            zeta = solve_ik(
                &p.geometry,
                &ee.p,
                &ee.r,
                sigma,
                &hint,
                p.limits.as_ref(),
                p.singular_tol,
            )?
            .zeta;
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
