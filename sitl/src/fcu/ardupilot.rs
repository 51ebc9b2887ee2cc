//! The emulated FCU as ArduCopter behaves where it differs from PX4
//! (`aeromanip-sitl run --autopilot ardupilot`): its mode numbers, no
//! streams until asked (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM or the
//! SRx_ parameters), a position only once the EKF has an origin, arming
//! refused in LAND and before the pre-arm checks pass, SET_ATTITUDE_TARGET's
//! thrust as a climb rate unless GUID_OPTIONS bit 3, GUID_TIMEOUT on
//! setpoint loss, its parameters over the parameter protocol, and the
//! companion watch script (`scripts/ardupilot/companion_watch.lua`).
//!
//! Behaviour is held in [`Px4Mode`] terms inside the FCU (GUIDED_NOGPS is
//! the offboard mode, LAND the landing, GUIDED the position hold); this
//! module only translates and holds what ArduCopter alone has.

use super::Px4Mode;
use crate::fcu::STREAMS;
use aeromanip::mav::dialect::*;
use serde::Deserialize;
use std::collections::BTreeMap;

/// ArduCopter's custom modes (`mode.h`).
pub const STABILIZE: u32 = 0;
pub const GUIDED: u32 = 4;
pub const LAND: u32 = 9;
pub const GUIDED_NOGPS: u32 = 20;

/// GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust, not a
/// climb rate.
pub const GUID_OPTIONS_THRUST: u32 = 8;

/// ArduCopter's climb-rate demand from a thrust of 0..1 (0.5 holds the
/// height): WPNAV_SPEED_UP and WPNAV_SPEED_DN's defaults, m/s.
const SPEED_UP: f64 = 2.5;
const SPEED_DN: f64 = 1.5;

/// What the personality's timings are (the config's `[fcu.ardupilot]`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArduSpec {
    /// Pre-arm checks pass this long after boot, s (ArduCopter SITL: ~23).
    #[serde(default = "default_prearm")]
    pub prearm_s: f64,
    /// LOCAL_POSITION_NED appears this long after boot, s (ArduCopter
    /// SITL: ~40, once the EKF has an origin).
    #[serde(default = "default_origin")]
    pub ekf_origin_s: f64,
    /// GUID_OPTIONS at boot (stock: 0).
    #[serde(default)]
    pub guid_options: u32,
    /// GUID_TIMEOUT, s (stock: 3).
    #[serde(default = "default_guid_timeout")]
    pub guid_timeout: f64,
    /// The companion watch script is installed (SCR_ENABLE = 1 and
    /// `companion_watch.lua` on the SD card): its AMW_ parameters exist.
    #[serde(default)]
    pub companion_watch: bool,
}

fn default_prearm() -> f64 {
    3.0
}
fn default_origin() -> f64 {
    5.0
}
fn default_guid_timeout() -> f64 {
    3.0
}

impl Default for ArduSpec {
    fn default() -> Self {
        ArduSpec {
            prearm_s: default_prearm(),
            ekf_origin_s: default_origin(),
            guid_options: 0,
            guid_timeout: default_guid_timeout(),
            companion_watch: false,
        }
    }
}

/// The custom mode ArduCopter reports for a behaviour.
pub fn custom_mode(m: Px4Mode) -> u32 {
    match m {
        Px4Mode::Offboard => GUIDED_NOGPS,
        Px4Mode::AutoLand => LAND,
        Px4Mode::AutoLoiter | Px4Mode::Position => GUIDED,
        _ => STABILIZE,
    }
}

/// The behaviour of one of ArduCopter's modes, if emulated.
pub fn behaviour(custom: u32) -> Option<Px4Mode> {
    match custom {
        STABILIZE => Some(Px4Mode::Manual),
        GUIDED => Some(Px4Mode::AutoLoiter),
        LAND => Some(Px4Mode::AutoLand),
        GUIDED_NOGPS => Some(Px4Mode::Offboard),
        _ => None,
    }
}

/// The name ArduCopter gives a behaviour's mode.
pub fn name(m: Px4Mode) -> &'static str {
    match custom_mode(m) {
        GUIDED_NOGPS => "GUIDED_NOGPS",
        LAND => "LAND",
        GUIDED => "GUIDED",
        _ => "STABILIZE",
    }
}

/// Streams off but the heartbeat until a ground station asks.
pub fn initial_intervals() -> BTreeMap<u32, (Option<f64>, f64)> {
    let mut m: BTreeMap<u32, (Option<f64>, f64)> =
        STREAMS.iter().map(|&(id, _)| (id, (None, 0.0))).collect();
    m.insert(0, (Some(1.0), 0.0));
    // ArduPilot's own: AHRS2 (in SRx_EXTRA1) and EKF_STATUS_REPORT (EXTRA3).
    m.insert(AHRS2, (None, 0.0));
    m.insert(EKF_STATUS_REPORT, (None, 0.0));
    m
}

pub const AHRS2: u32 = 178;
pub const EKF_STATUS_REPORT: u32 = 193;

/// The messages of each MAV_DATA_STREAM group emulated, and the SRx_
/// parameter that sets its rate (ArduCopter's `GCS_Mavlink.cpp`).
const GROUPS: [(u8, &str, &[u32]); 4] = [
    (2, "SR0_EXT_STAT", &[1]),
    (6, "SR0_POSITION", &[32]),
    (10, "SR0_EXTRA1", &[30, AHRS2]),
    (12, "SR0_EXTRA3", &[EKF_STATUS_REPORT]),
];

/// The message ids a REQUEST_DATA_STREAM for `stream` sets (0: all).
pub fn group(stream: u8) -> Vec<u32> {
    GROUPS
        .iter()
        .filter(|g| stream == 0 || g.0 == stream)
        .flat_map(|g| g.2.iter().copied())
        .collect()
}

/// The message ids an SRx_ parameter sets.
fn group_of_param(name: &str) -> Option<&'static [u32]> {
    GROUPS.iter().find(|g| g.1 == name).map(|g| g.2)
}

/// One parameter: its value and its type (ArduPilot sends integers as the
/// float of their value, not bytewise).
#[derive(Debug, Clone, Copy)]
struct Param {
    value: f32,
    kind: MavParamType,
}

/// ArduCopter's state that PX4 has no counterpart of.
#[derive(Debug, Clone)]
pub struct ArduState {
    pub spec: ArduSpec,
    params: BTreeMap<&'static str, Param>,
    /// When the companion's (component 191) heartbeat was last heard.
    pub companion_seen: Option<f64>,
}

impl ArduState {
    pub fn new(spec: ArduSpec) -> Self {
        use MavParamType::*;
        let mut params = BTreeMap::new();
        let mut put = |n: &'static str, value: f32, kind| {
            params.insert(n, Param { value, kind });
        };
        put(
            "GUID_OPTIONS",
            spec.guid_options as f32,
            MAV_PARAM_TYPE_INT32,
        );
        put(
            "GUID_TIMEOUT",
            spec.guid_timeout as f32,
            MAV_PARAM_TYPE_REAL32,
        );
        for g in GROUPS {
            put(g.1, 0.0, MAV_PARAM_TYPE_INT16);
        }
        put(
            "SCR_ENABLE",
            f32::from(u8::from(spec.companion_watch)),
            MAV_PARAM_TYPE_INT8,
        );
        if spec.companion_watch {
            put("AMW_ENABLE", 1.0, MAV_PARAM_TYPE_INT8);
            put("AMW_TIMEOUT", 2.5, MAV_PARAM_TYPE_REAL32);
            put("AMW_COMPID", 191.0, MAV_PARAM_TYPE_INT16);
        }
        ArduState {
            spec,
            params,
            companion_seen: None,
        }
    }

    pub fn param(&self, name: &str) -> Option<f32> {
        self.params.get(name).map(|p| p.value)
    }

    /// SET_ATTITUDE_TARGET's thrust means thrust (GUID_OPTIONS bit 3).
    pub fn thrust_is_thrust(&self) -> bool {
        self.param("GUID_OPTIONS")
            .is_some_and(|v| (v as u32) & GUID_OPTIONS_THRUST != 0)
    }

    pub fn guid_timeout(&self) -> f64 {
        f64::from(self.param("GUID_TIMEOUT").unwrap_or(3.0))
    }

    pub fn ready_to_arm(&self, t: f64) -> bool {
        t >= self.spec.prearm_s
    }

    pub fn has_origin(&self, t: f64) -> bool {
        t >= self.spec.ekf_origin_s
    }

    /// A REQUEST_DATA_STREAM's rate, kept in its group's SRn_ parameter as
    /// ArduPilot keeps it (0: every group).
    pub fn note_rate(&mut self, stream: u8, hz: f64) {
        for g in GROUPS.iter().filter(|g| stream == 0 || g.0 == stream) {
            if let Some(p) = self.params.get_mut(g.1) {
                p.value = hz as f32;
            }
        }
    }

    /// The climb rate a thrust of 0..1 asks for, m/s (NWU up).
    pub fn climb_rate(throttle: f64) -> f64 {
        let x = 2.0 * (throttle - 0.5);
        if x >= 0.0 {
            x * SPEED_UP
        } else {
            x * SPEED_DN
        }
    }

    /// The companion watch would land now: enabled, and the companion
    /// silent longer than AMW_TIMEOUT (heard once at least: the script
    /// waits for a companion before it watches one).
    pub fn companion_lost(&self, t: f64) -> bool {
        let on = self.param("AMW_ENABLE").is_some_and(|v| v >= 0.5);
        let timeout = f64::from(self.param("AMW_TIMEOUT").unwrap_or(2.5));
        on && self.companion_seen.is_some_and(|s| t - s > timeout)
    }

    fn value(&self, index: u16, name: &str) -> MavMessage {
        let p = self.params[name];
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: p.value,
            param_count: self.params.len() as u16,
            param_index: index,
            param_id: name.into(),
            param_type: p.kind,
        })
    }

    fn by_name(&self, name: &str) -> Option<(u16, &'static str)> {
        self.params
            .keys()
            .position(|k| *k == name)
            .map(|i| (i as u16, *self.params.keys().nth(i).unwrap()))
    }

    /// PARAM_REQUEST_READ, PARAM_REQUEST_LIST and PARAM_SET; the stream
    /// groups a written SRx_ parameter sets (ids, Hz). ArduPilot answers
    /// nothing for a name it does not have.
    pub fn parameters(&mut self, msg: &MavMessage) -> (Vec<MavMessage>, Option<(&[u32], f64)>) {
        match msg {
            MavMessage::PARAM_REQUEST_READ(r) => {
                let name = r.param_id.to_str().unwrap_or("").to_string();
                let found = if r.param_index >= 0 {
                    self.params
                        .keys()
                        .nth(r.param_index as usize)
                        .map(|k| (r.param_index as u16, *k))
                } else {
                    self.by_name(&name)
                };
                let out = found.map(|(i, n)| self.value(i, n));
                (out.into_iter().collect(), None)
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                let names: Vec<&'static str> = self.params.keys().copied().collect();
                let out = names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| self.value(i as u16, n))
                    .collect();
                (out, None)
            }
            MavMessage::PARAM_SET(s) => {
                let name = s.param_id.to_str().unwrap_or("").to_string();
                let Some((i, n)) = self.by_name(&name) else {
                    return (vec![], None);
                };
                if !s.param_value.is_finite() {
                    return (vec![], None);
                }
                let p = self.params.get_mut(n).unwrap();
                p.value = if p.kind == MavParamType::MAV_PARAM_TYPE_REAL32 {
                    s.param_value
                } else {
                    s.param_value.round()
                };
                let streams = group_of_param(n).map(|ids| (ids, f64::from(p.value)));
                (vec![self.value(i, n)], streams)
            }
            _ => (vec![], None),
        }
    }
}

/// ArduPilot's AHRS2 (its second attitude estimate), in NED.
pub fn ahrs2(roll: f32, pitch: f32, yaw: f32, altitude: f32) -> MavMessage {
    MavMessage::AHRS2(AHRS2_DATA {
        roll,
        pitch,
        yaw,
        altitude,
        lat: 0,
        lng: 0,
    })
}

/// EKF_STATUS_REPORT: attitude, velocity and relative position good (and
/// horizontal position too once the origin is set).
pub fn ekf_status(origin: bool) -> MavMessage {
    let mut flags = EkfStatusFlags::EKF_ATTITUDE
        | EkfStatusFlags::EKF_VELOCITY_HORIZ
        | EkfStatusFlags::EKF_VELOCITY_VERT
        | EkfStatusFlags::EKF_POS_VERT_ABS;
    if origin {
        flags |= EkfStatusFlags::EKF_POS_HORIZ_REL | EkfStatusFlags::EKF_POS_HORIZ_ABS;
    }
    MavMessage::EKF_STATUS_REPORT(EKF_STATUS_REPORT_DATA {
        velocity_variance: 0.01,
        pos_horiz_variance: 0.01,
        pos_vert_variance: 0.01,
        compass_variance: 0.01,
        terrain_alt_variance: 0.0,
        flags,
        airspeed_variance: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_are_arducopters_numbers_both_ways() {
        for (custom, name_) in [
            (STABILIZE, "STABILIZE"),
            (GUIDED, "GUIDED"),
            (LAND, "LAND"),
            (GUIDED_NOGPS, "GUIDED_NOGPS"),
        ] {
            let m = behaviour(custom).unwrap();
            assert_eq!(custom_mode(m), custom);
            assert_eq!(name(m), name_);
        }
        // PX4's AUTO.LAND main mode (4) is ArduCopter's GUIDED, not LAND.
        assert_eq!(behaviour(4), Some(Px4Mode::AutoLoiter));
        assert_eq!(behaviour(6), None, "RTL is not emulated");
    }

    #[test]
    fn thrust_is_a_climb_rate_around_half() {
        assert_eq!(ArduState::climb_rate(0.5), 0.0);
        assert!((ArduState::climb_rate(1.0) - SPEED_UP).abs() < 1e-12);
        assert!((ArduState::climb_rate(0.0) + SPEED_DN).abs() < 1e-12);
    }

    fn read(name: &str) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
        })
    }

    #[test]
    fn parameters_read_and_write_as_arducopter_sends_them() {
        let mut a = ArduState::new(ArduSpec::default());
        let (out, _) = a.parameters(&read("GUID_OPTIONS"));
        let MavMessage::PARAM_VALUE(v) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!(
            (v.param_value, v.param_type),
            (0.0, MavParamType::MAV_PARAM_TYPE_INT32)
        );
        assert!(!a.thrust_is_thrust());
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 8.0,
            target_system: 1,
            target_component: 1,
            param_id: "GUID_OPTIONS".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        });
        let (out, _) = a.parameters(&set);
        assert_eq!(out.len(), 1);
        assert!(a.thrust_is_thrust());
        // Not installed: no answer, as ArduPilot gives none.
        assert!(a.parameters(&read("AMW_ENABLE")).0.is_empty());
        let w = ArduState::new(ArduSpec {
            companion_watch: true,
            ..Default::default()
        });
        assert_eq!(w.param("AMW_ENABLE"), Some(1.0));
        // An SRx_ write sets its group's rate.
        let sr = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 4.0,
            target_system: 1,
            target_component: 1,
            param_id: "SR0_EXTRA1".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT16,
        });
        let (_, streams) = a.parameters(&sr);
        assert_eq!(streams, Some((&[30u32, AHRS2][..], 4.0)));
    }

    #[test]
    fn the_watch_lands_only_after_a_companion_was_heard_and_went_silent() {
        let mut a = ArduState::new(ArduSpec {
            companion_watch: true,
            ..Default::default()
        });
        assert!(!a.companion_lost(100.0), "never heard: not watched");
        a.companion_seen = Some(10.0);
        assert!(
            !a.companion_lost(12.4),
            "two heartbeats (1 Hz) may be missed"
        );
        assert!(a.companion_lost(12.6));
        let mut off = ArduState::new(ArduSpec::default());
        off.companion_seen = Some(10.0);
        assert!(!off.companion_lost(100.0), "no script, no watch");
    }
}
