//! Rows of daemon.csv: the reference, the measured q, ζr and σb,r, the
//! setpoint, the observers, and the measured world acceleration, velocity
//! and Euler rates (what `scripts/fcu_rate_fit.py` fits), at 100 Hz of the
//! control clock.

use crate::control::{LoopOutput, Measurement};
use crate::rotation::matrix_to_euler_zyx;
use crate::supervisor::State;
use crate::trajectory::EeReference;
use std::fmt::Write;

pub const HEADER: &str = "t,state,traj_t,xe_ref,ye_ref,ze_ref,psie_ref,thetae_ref,phie_ref,x,y,z,psi,theta,phi,th1,th2,x_r,y_r,z_r,psi_r,th1_r,th2_r,theta_r,phi_r,throttle,p_cmd,q_cmd,r_cmd,dob_x,dob_y,dob_z,dob_psi,dob_theta,dob_phi,ax,ay,az,vx,vy,vz,psi_d,theta_d,phi_d";

/// One row (without the newline); `flown` is this tick's reference and
/// loop output when the loop ran.
pub fn row(
    t: f64,
    state: State,
    traj_t: f64,
    m: &Measurement,
    flown: Option<&(EeReference, LoopOutput)>,
) -> String {
    let mut s = String::with_capacity(320);
    let _ = write!(s, "{t:.4},{},{traj_t:.4}", state.name());
    match flown {
        Some((ee, _)) => {
            let e = matrix_to_euler_zyx(&ee.r);
            let _ = write!(
                s,
                ",{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                ee.p.x, ee.p.y, ee.p.z, e[0], e[1], e[2]
            );
        }
        None => s.push_str(",,,,,,"),
    }
    for v in m.q.iter() {
        let _ = write!(s, ",{v:.6}");
    }
    let Some((_, o)) = flown else {
        s.push_str(&",".repeat(27));
        return s;
    };
    for v in o.reference.zeta.iter().chain(&o.control.sigma_r) {
        let _ = write!(s, ",{v:.6}");
    }
    let (throttle, w) = o
        .control
        .rates
        .map(|r| (r.throttle, r.body_rates))
        .unwrap_or((f64::NAN, nalgebra::Vector3::repeat(f64::NAN)));
    let _ = write!(s, ",{throttle:.4},{:.4},{:.4},{:.4}", w.x, w.y, w.z);
    for v in &o.control.disturbance[..6] {
        let _ = write!(s, ",{v:.4}");
    }
    for v in m.accel.iter().chain(&m.qd.as_slice()[..6]) {
        let _ = write!(s, ",{v:.4}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Q8;

    #[test]
    fn a_row_without_a_loop_output_has_the_headers_columns() {
        let m = Measurement {
            q: Q8::zeros(),
            qd: Q8::zeros(),
            accel: nalgebra::Vector3::zeros(),
        };
        let r = row(1.5, State::Idle, -1.0, &m, None);
        assert_eq!(r.split(',').count(), HEADER.split(',').count());
        assert!(r.starts_with("1.5000,IDLE,-1.0000,,"));
    }
}
