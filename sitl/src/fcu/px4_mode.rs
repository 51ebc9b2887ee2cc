//! PX4's flight modes as the emulated FCU reports and accepts them, written
//! from PX4's `px4_custom_mode.h` (not the daemon's `mav` module, so an error
//! in one is caught by the other):
//!
//! - HEARTBEAT.custom_mode = main_mode << 16 | sub_mode << 24 (the low 16
//!   bits are reserved, zero);
//! - MAV_CMD_DO_SET_MODE carries the main mode in param2, the sub mode in
//!   param3;
//! - main modes MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5, OFFBOARD 6,
//!   STABILIZED 7; AUTO's sub modes TAKEOFF 2, LOITER 3, MISSION 4, RTL 5,
//!   LAND 6. Other main modes have sub mode 0, and PX4's commander ignores
//!   the sub mode of a request for one of them.

use aeromanip::mav::dialect::MavModeFlag;

/// `PX4_CUSTOM_MAIN_MODE_*`.
pub mod main_mode {
    pub const MANUAL: u8 = 1;
    pub const ALTCTL: u8 = 2;
    pub const POSCTL: u8 = 3;
    pub const AUTO: u8 = 4;
    pub const ACRO: u8 = 5;
    pub const OFFBOARD: u8 = 6;
    pub const STABILIZED: u8 = 7;
}

/// `PX4_CUSTOM_SUB_MODE_AUTO_*`.
pub mod auto_sub_mode {
    pub const TAKEOFF: u8 = 2;
    pub const LOITER: u8 = 3;
    pub const MISSION: u8 = 4;
    pub const RTL: u8 = 5;
    pub const LAND: u8 = 6;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Px4Mode {
    Manual,
    Altitude,
    Position,
    Acro,
    Offboard,
    Stabilized,
    AutoTakeoff,
    AutoLoiter,
    AutoMission,
    AutoRtl,
    AutoLand,
    /// Any other (main, sub) pair.
    Unknown {
        main: u8,
        sub: u8,
    },
}

impl Px4Mode {
    /// (main mode, sub mode).
    pub fn main_sub(self) -> (u8, u8) {
        use auto_sub_mode as a;
        use main_mode as m;
        match self {
            Px4Mode::Manual => (m::MANUAL, 0),
            Px4Mode::Altitude => (m::ALTCTL, 0),
            Px4Mode::Position => (m::POSCTL, 0),
            Px4Mode::Acro => (m::ACRO, 0),
            Px4Mode::Offboard => (m::OFFBOARD, 0),
            Px4Mode::Stabilized => (m::STABILIZED, 0),
            Px4Mode::AutoTakeoff => (m::AUTO, a::TAKEOFF),
            Px4Mode::AutoLoiter => (m::AUTO, a::LOITER),
            Px4Mode::AutoMission => (m::AUTO, a::MISSION),
            Px4Mode::AutoRtl => (m::AUTO, a::RTL),
            Px4Mode::AutoLand => (m::AUTO, a::LAND),
            Px4Mode::Unknown { main, sub } => (main, sub),
        }
    }

    /// The mode of a (main, sub) pair; the sub mode only matters for AUTO.
    pub fn from_parts(main: u8, sub: u8) -> Self {
        use auto_sub_mode as a;
        use main_mode as m;
        match main {
            m::MANUAL => Px4Mode::Manual,
            m::ALTCTL => Px4Mode::Altitude,
            m::POSCTL => Px4Mode::Position,
            m::ACRO => Px4Mode::Acro,
            m::OFFBOARD => Px4Mode::Offboard,
            m::STABILIZED => Px4Mode::Stabilized,
            m::AUTO => match sub {
                a::TAKEOFF => Px4Mode::AutoTakeoff,
                a::LOITER => Px4Mode::AutoLoiter,
                a::MISSION => Px4Mode::AutoMission,
                a::RTL => Px4Mode::AutoRtl,
                a::LAND => Px4Mode::AutoLand,
                _ => Px4Mode::Unknown { main, sub },
            },
            _ => Px4Mode::Unknown { main, sub },
        }
    }

    /// HEARTBEAT.custom_mode.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = self.main_sub();
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }

    pub fn from_custom_mode(c: u32) -> Self {
        Self::from_parts((c >> 16) as u8, (c >> 24) as u8)
    }

    /// From MAV_CMD_DO_SET_MODE's param2 (main) and param3 (sub). A value
    /// that is not a whole number in 0–255 is no mode.
    pub fn from_main_sub(main: f32, sub: f32) -> Self {
        let byte = |v: f32| (v.fract() == 0.0 && (0.0..=255.0).contains(&v)).then_some(v as u8);
        match (byte(main), byte(sub)) {
            (Some(main), Some(sub)) => Self::from_parts(main, sub),
            _ => Px4Mode::Unknown { main: 0, sub: 0 },
        }
    }

    /// Modes in which the emulated FCU holds its position.
    /// The standard flags PX4 adds to HEARTBEAT.base_mode for the mode
    /// (`get_mavlink_mode_state` in PX4's mavlink module); pymavlink and
    /// MAVProxy name a PX4 mode from them and the custom mode together
    /// (without them MAVProxy shows "UNKNOWN").
    pub fn base_mode_flags(self) -> MavModeFlag {
        use MavModeFlag as F;
        let manual = F::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
        let stab = F::MAV_MODE_FLAG_STABILIZE_ENABLED;
        let guided = F::MAV_MODE_FLAG_GUIDED_ENABLED;
        let auto = F::MAV_MODE_FLAG_AUTO_ENABLED;
        match self {
            Px4Mode::Manual | Px4Mode::Stabilized | Px4Mode::Altitude => manual | stab,
            Px4Mode::Acro => manual,
            Px4Mode::Position => manual | stab | guided,
            Px4Mode::Offboard
            | Px4Mode::AutoTakeoff
            | Px4Mode::AutoLoiter
            | Px4Mode::AutoMission
            | Px4Mode::AutoRtl
            | Px4Mode::AutoLand => auto | stab | guided,
            Px4Mode::Unknown { .. } => F::empty(),
        }
    }

    pub fn holds(self) -> bool {
        matches!(self, Px4Mode::Position | Px4Mode::AutoLoiter)
    }

    /// The name PX4 (and its ground stations) give the mode.
    pub fn name(self) -> &'static str {
        match self {
            Px4Mode::Manual => "MANUAL",
            Px4Mode::Altitude => "ALTCTL",
            Px4Mode::Position => "POSCTL",
            Px4Mode::Acro => "ACRO",
            Px4Mode::Offboard => "OFFBOARD",
            Px4Mode::Stabilized => "STABILIZED",
            Px4Mode::AutoTakeoff => "AUTO.TAKEOFF",
            Px4Mode::AutoLoiter => "AUTO.LOITER",
            Px4Mode::AutoMission => "AUTO.MISSION",
            Px4Mode::AutoRtl => "AUTO.RTL",
            Px4Mode::AutoLand => "AUTO.LAND",
            Px4Mode::Unknown { .. } => "OTHER",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Px4Mode; 11] = [
        Px4Mode::Manual,
        Px4Mode::Altitude,
        Px4Mode::Position,
        Px4Mode::Acro,
        Px4Mode::Offboard,
        Px4Mode::Stabilized,
        Px4Mode::AutoTakeoff,
        Px4Mode::AutoLoiter,
        Px4Mode::AutoMission,
        Px4Mode::AutoRtl,
        Px4Mode::AutoLand,
    ];

    #[test]
    fn custom_modes_are_px4s_numbers() {
        // Written out by hand from main << 16 | sub << 24.
        let expected: [(Px4Mode, u32, &str); 11] = [
            (Px4Mode::Manual, 0x0001_0000, "MANUAL"),
            (Px4Mode::Altitude, 0x0002_0000, "ALTCTL"),
            (Px4Mode::Position, 0x0003_0000, "POSCTL"),
            (Px4Mode::Acro, 0x0005_0000, "ACRO"),
            (Px4Mode::Offboard, 0x0006_0000, "OFFBOARD"),
            (Px4Mode::Stabilized, 0x0007_0000, "STABILIZED"),
            (Px4Mode::AutoTakeoff, 0x0204_0000, "AUTO.TAKEOFF"),
            (Px4Mode::AutoLoiter, 0x0304_0000, "AUTO.LOITER"),
            (Px4Mode::AutoMission, 0x0404_0000, "AUTO.MISSION"),
            (Px4Mode::AutoRtl, 0x0504_0000, "AUTO.RTL"),
            (Px4Mode::AutoLand, 0x0604_0000, "AUTO.LAND"),
        ];
        for (m, c, name) in expected {
            assert_eq!(m.custom_mode(), c, "{name}");
            assert_eq!(m.name(), name);
            assert_eq!(Px4Mode::from_custom_mode(c), m);
        }
    }

    #[test]
    fn set_mode_parameters_round_trip_and_odd_values_are_no_mode() {
        for m in ALL {
            let (main, sub) = m.main_sub();
            assert_eq!(Px4Mode::from_main_sub(f32::from(main), f32::from(sub)), m);
        }
        assert_eq!(Px4Mode::from_main_sub(4.0, 6.0), Px4Mode::AutoLand);
        assert_eq!(Px4Mode::from_main_sub(6.0, 0.0), Px4Mode::Offboard);
        // The sub mode of a non-AUTO request is ignored, as PX4's commander does.
        assert_eq!(Px4Mode::from_main_sub(3.0, 1.0), Px4Mode::Position);
        // AUTO.READY (1) and unknown main modes are not modes the FCU knows.
        assert_eq!(
            Px4Mode::from_main_sub(4.0, 1.0),
            Px4Mode::Unknown { main: 4, sub: 1 }
        );
        assert_eq!(Px4Mode::from_main_sub(9.0, 0.0).name(), "OTHER");
        assert_eq!(Px4Mode::from_custom_mode(0).name(), "OTHER");
        for bad in [(3.5, 0.0), (-1.0, 0.0), (300.0, 0.0), (f32::NAN, 0.0)] {
            assert!(matches!(
                Px4Mode::from_main_sub(bad.0, bad.1),
                Px4Mode::Unknown { .. }
            ));
        }
        // The reserved low 16 bits do not change the mode.
        assert_eq!(Px4Mode::from_custom_mode(0x0006_0001), Px4Mode::Offboard);
    }
}
