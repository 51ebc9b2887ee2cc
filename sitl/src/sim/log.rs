//! log.csv: one row per logged tick.

use super::closed_loop::LogRow;
use std::io::{self, Write};

pub const HEADER: &str = "t,xe_ref,ye_ref,ze_ref,psie_ref,thetae_ref,phie_ref,xe,ye,ze,psie,thetae,phie,\
pos_err,ori_err_deg,x,y,z,psi,theta,phi,th1,th2,x_r,y_r,z_r,psi_r,th1_r,th2_r,theta_r,phi_r,\
F1,F2,F3,F4,tau1,tau2,dob_x,dob_y,dob_z,dob_psi,dob_theta,dob_phi,dob_th1,dob_th2,payload,actuator_factor";

pub fn write_csv(mut w: impl Write, rows: &[LogRow]) -> io::Result<()> {
    writeln!(w, "{HEADER}")?;
    for r in rows {
        write!(w, "{:.4}", r.t)?;
        for v in r.ee_ref.iter().chain(&r.ee) {
            write!(w, ",{v:.6}")?;
        }
        write!(w, ",{:.6e},{:.6e}", r.pos_err, r.ori_err.to_degrees())?;
        for v in
            r.q.iter()
                .chain(&r.zeta_r)
                .chain(&r.sigma_r)
                .chain(&r.u)
                .chain(&r.dob)
        {
            write!(w, ",{v:.6}")?;
        }
        writeln!(w, ",{},{}", r.payload, r.loss)?;
    }
    Ok(())
}
