//! An impact in flight: the accelerometer reading more than a flight can
//! produce.
//!
//! Why: against PX4 SIH the vehicle once struck the ground while PX4's
//! estimate said 1.16 m up; one IMU sample read (3.7, −16.7, −30.5) m/s²
//! (3.6 g), after which the thrust observer fell to its floor and the
//! horizontal loops, the vehicle held by the ground, tipped it to the tilt
//! limit. A flight's specific force stays well under 2 g (hover 1 g; the
//! Pelican's four 6 N rotors give at most 2.0 g); an impact does not. On one,
//! the companion stops fighting and hands the vehicle to the FCU's landing.

use nalgebra::Vector3;

/// Specific force that only an impact gives, in g.
pub const IMPACT_G: f64 = 3.0;

/// The specific force's magnitude (m/s²) when it is an impact: `accel` is
/// the world acceleration with gravity removed (z up).
pub fn impact(accel: &Vector3<f64>, gravity: f64) -> Option<f64> {
    let f = (accel + Vector3::new(0.0, 0.0, gravity)).norm();
    (f.is_finite() && f > IMPACT_G * gravity).then_some(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    #[test]
    fn flight_is_not_an_impact() {
        // Hover, free fall, full thrust tilted, a hard stop of 1 g sideways.
        for a in [
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, -G),
            Vector3::new(0.0, 0.0, 1.0 * G),
            Vector3::new(G, 0.0, 0.0),
        ] {
            assert_eq!(impact(&a, G), None, "{a:?}");
        }
        assert_eq!(impact(&Vector3::new(f64::NAN, 0.0, 0.0), G), None);
    }

    #[test]
    fn px4s_ground_strike_is() {
        // The sample from PX4 SIH (FRD specific force), level: world NWU
        // acceleration = (x, −y, −z) − g.
        let f_frd = Vector3::new(3.7, -16.7, -30.5);
        let a = Vector3::new(f_frd.x, -f_frd.y, -f_frd.z) - Vector3::new(0.0, 0.0, G);
        let f = impact(&a, G).expect("an impact");
        assert!((f - f_frd.norm()).abs() < 1e-9);
    }
}
