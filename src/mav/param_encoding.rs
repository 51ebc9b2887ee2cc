//! How an integer parameter travels in the float of PARAM_VALUE and
//! PARAM_SET. PX4 and the ground stations talking to a PX4 vehicle
//! (QGroundControl, MAVSDK) copy the integer's bytes into the float
//! ("bytewise": 1 travels as 1.4e-45); ArduPilot casts it (1 as 1.0). The
//! companion answers in its vehicle's encoding, says which in
//! AUTOPILOT_VERSION's capabilities, and reads either.

use crate::config::Profile;
use crate::mav::dialect::{MavParamType, MavProtocolCapability};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Bytewise,
    CCast,
}

impl Encoding {
    pub fn of(p: Profile) -> Self {
        match p {
            Profile::Px4 => Encoding::Bytewise,
            Profile::Ardupilot => Encoding::CCast,
        }
    }

    /// An INT32 parameter's value as it goes on the wire.
    pub fn encode_int(self, v: f32) -> f32 {
        match self {
            Encoding::Bytewise => f32::from_bits(v as i32 as u32),
            Encoding::CCast => v,
        }
    }

    /// AUTOPILOT_VERSION's capability bit for this encoding.
    pub fn capability(self) -> MavProtocolCapability {
        match self {
            Encoding::Bytewise => {
                MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            }
            Encoding::CCast => MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
        }
    }
}

/// A received parameter value as a number, whichever way its sender
/// encoded an integer: a NaN or a subnormal in an integer type can only be
/// bytewise (no integer parameter casts to them), anything else a cast.
pub fn decode(v: f32, t: MavParamType) -> f32 {
    crate::flight::fcu_view::param_number(v, t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_vehicles_get_bytes_ardupilot_ones_a_cast_and_both_are_read() {
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        for v in [0.0f32, 1.0, 2.0, 7.0, -1.0, 1000.0] {
            let b = Encoding::Bytewise.encode_int(v);
            assert_eq!(b.to_bits() as i32, v as i32, "{v}");
            assert_eq!(decode(b, int), v, "bytewise {v}");
            let c = Encoding::CCast.encode_int(v);
            assert_eq!(c, v);
            assert_eq!(decode(c, int), v, "cast {v}");
        }
        // 1 bytewise is what MAVSDK read as 1065353216 from a cast 1.0.
        assert_eq!(Encoding::Bytewise.encode_int(1.0).to_bits(), 1);
        assert_eq!(Encoding::of(Profile::Px4), Encoding::Bytewise);
        assert_eq!(Encoding::of(Profile::Ardupilot), Encoding::CCast);
        // A real is never touched.
        assert_eq!(decode(1e-40, MavParamType::MAV_PARAM_TYPE_REAL32), 1e-40);
    }
}
