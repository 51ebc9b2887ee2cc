//! The flight modes of each autopilot the companion flies with, in one place:
//! the numbers it asks for and the numbers it recognises.

use crate::config::Profile;
use crate::mav::dialect::MavAutopilot;
use crate::mav::Px4Mode;

/// ArduCopter's custom modes the companion uses (ArduCopter's `mode.h`).
pub mod ardupilot {
    pub const STABILIZE: u32 = 0;
    pub const GUIDED: u32 = 4;
    pub const LAND: u32 = 9;
    /// Attitude and thrust targets without a position estimate.
    pub const GUIDED_NOGPS: u32 = 20;
}

/// MAV_CMD_DO_SET_MODE's parameters: base mode, custom main mode, sub mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeRequest {
    pub base: f32,
    pub main: f32,
    pub sub: f32,
}

/// MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: the custom mode fields count.
const CUSTOM: f32 = 1.0;

impl ModeRequest {
    fn px4(m: Px4Mode) -> Self {
        let (main, sub) = m.main_sub();
        ModeRequest {
            base: CUSTOM,
            main,
            sub,
        }
    }

    fn ardupilot(mode: u32) -> Self {
        ModeRequest {
            base: CUSTOM,
            main: mode as f32,
            sub: 0.0,
        }
    }

    /// As COMMAND_LONG's seven parameters.
    pub fn params(&self) -> [f32; 7] {
        [self.base, self.main, self.sub, 0.0, 0.0, 0.0, 0.0]
    }
}

/// The mode in which the FCU follows the companion's setpoints.
pub fn offboard(p: Profile) -> ModeRequest {
    match p {
        Profile::Px4 => ModeRequest::px4(Px4Mode::Offboard),
        Profile::Ardupilot => ModeRequest::ardupilot(ardupilot::GUIDED_NOGPS),
    }
}

/// The FCU's own landing mode.
pub fn land(p: Profile) -> ModeRequest {
    match p {
        Profile::Px4 => ModeRequest::px4(Px4Mode::AutoLand),
        Profile::Ardupilot => ModeRequest::ardupilot(ardupilot::LAND),
    }
}

/// Where a fault of the companion's hands the vehicle back: PX4's
/// AUTO.LOITER (holds position; otherwise PX4 flies the last setpoint for
/// COM_OF_LOSS_T first); ArduPilot's LAND (in GUIDED_NOGPS there is no
/// position to hold).
pub fn hold(p: Profile) -> ModeRequest {
    match p {
        Profile::Px4 => ModeRequest::px4(Px4Mode::AutoLoiter),
        Profile::Ardupilot => ModeRequest::ardupilot(ardupilot::LAND),
    }
}

/// The heartbeat autopilot of a profile's FCU.
pub fn autopilot(p: Profile) -> MavAutopilot {
    match p {
        Profile::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
        Profile::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
    }
}

/// The profile that flies an FCU of this heartbeat autopilot, if any.
pub fn of_autopilot(a: MavAutopilot) -> Option<Profile> {
    [Profile::Px4, Profile::Ardupilot]
        .into_iter()
        .find(|&p| autopilot(p) == a)
}

/// Whether the heartbeat's custom mode is the offboard (guided) mode.
pub fn is_offboard(p: Profile, custom_mode: u32) -> bool {
    match p {
        Profile::Px4 => Px4Mode::from_custom_mode(custom_mode) == Px4Mode::Offboard,
        Profile::Ardupilot => custom_mode == ardupilot::GUIDED_NOGPS,
    }
}

/// Whether the heartbeat's custom mode is the landing mode.
pub fn is_landing(p: Profile, custom_mode: u32) -> bool {
    match p {
        Profile::Px4 => Px4Mode::from_custom_mode(custom_mode) == Px4Mode::AutoLand,
        Profile::Ardupilot => custom_mode == ardupilot::LAND,
    }
}

/// The heartbeat's custom mode by its name, in the profile's numbering.
pub fn mode_name(p: Profile, custom_mode: u32) -> String {
    match p {
        Profile::Px4 => Px4Mode::from_custom_mode(custom_mode).name().to_string(),
        Profile::Ardupilot => match custom_mode {
            ardupilot::LAND => "LAND".into(),
            ardupilot::GUIDED_NOGPS => "GUIDED_NOGPS".into(),
            m => format!("mode {m}"),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_profile_asks_for_and_recognises_its_own_numbers() {
        for p in [Profile::Px4, Profile::Ardupilot] {
            for (req, is) in [
                (offboard(p), is_offboard as fn(Profile, u32) -> bool),
                (land(p), is_landing),
            ] {
                let custom = match p {
                    Profile::Px4 => ((req.main as u32) << 16) | ((req.sub as u32) << 24),
                    Profile::Ardupilot => req.main as u32,
                };
                assert!(is(p, custom), "{p:?} {req:?}");
                assert_eq!(req.base, 1.0);
            }
        }
        assert_eq!(
            (land(Profile::Px4).main, land(Profile::Px4).sub),
            (4.0, 6.0)
        );
        assert_eq!(land(Profile::Ardupilot).main, 9.0);
        assert_eq!(offboard(Profile::Px4).main, 6.0);
        assert_eq!(offboard(Profile::Ardupilot).main, 20.0);
        for p in [Profile::Px4, Profile::Ardupilot] {
            assert_eq!(of_autopilot(autopilot(p)), Some(p));
            assert_eq!(Profile::parse(p.name()), Some(p));
        }
        assert_eq!(of_autopilot(MavAutopilot::MAV_AUTOPILOT_GENERIC), None);
        assert_eq!(Profile::parse("PX4"), None);
        // PX4's AUTO.LAND main mode is ArduCopter's GUIDED: never landing there.
        assert!(!is_landing(Profile::Ardupilot, ardupilot::GUIDED));
        assert!(!is_offboard(Profile::Px4, ardupilot::GUIDED_NOGPS));
    }
}
