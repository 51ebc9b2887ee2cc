//! What a ground station asks of a PX4 vehicle at connect, emulated so that
//! QGroundControl and MAVSDK see a healthy, armable vehicle: a small set of
//! PX4-named parameters (integers encoded bytewise, as PX4 sends them),
//! AUTOPILOT_VERSION, an empty mission, TIMESYNC, and a fixed home with
//! GPS_RAW_INT / GLOBAL_POSITION_INT derived from the local position.

use aeromanip::mav::dialect::*;
use aeromanip::mav::MavMessage;
use nalgebra::Vector3;

/// PX4 SITL's default home (PX4_HOME_LAT/LON/ALT): deg, deg, m AMSL.
pub const HOME: (f64, f64, f64) = (47.397742, 8.545594, 488.0);
const EARTH_RADIUS: f64 = 6_371_000.0;

/// One PX4 parameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Int(i32),
    Float(f32),
}

impl Value {
    fn wire(self) -> (f32, MavParamType) {
        match self {
            // PX4 copies an integer's bytes into the float field.
            Value::Int(i) => (f32::from_bits(i as u32), MavParamType::MAV_PARAM_TYPE_INT32),
            Value::Float(f) => (f, MavParamType::MAV_PARAM_TYPE_REAL32),
        }
    }

    /// A PARAM_SET's value as this parameter's type, if it is that type.
    fn same_type(self, v: f32, t: MavParamType) -> Option<Value> {
        match (self, t) {
            (Value::Int(_), MavParamType::MAV_PARAM_TYPE_INT32) => {
                Some(Value::Int(v.to_bits() as i32))
            }
            (Value::Float(_), MavParamType::MAV_PARAM_TYPE_REAL32) if v.is_finite() => {
                Some(Value::Float(v))
            }
            _ => None,
        }
    }

    pub fn as_f64(self) -> f64 {
        match self {
            Value::Int(i) => f64::from(i),
            Value::Float(f) => f64::from(f),
        }
    }
}

/// The parameter set, in PX4's (alphabetical) order.
#[derive(Debug, Clone)]
pub struct Params {
    table: Vec<(&'static str, Value)>,
}

impl Params {
    /// The set with the offboard-loss pair as the FCU is configured.
    pub fn new(system_id: u8, loss_timeout: f64, loss_action_hold: bool) -> Self {
        let mut table = vec![
            ("COM_DISARM_LAND", Value::Float(super::DISARM_LAND as f32)),
            (
                "COM_DISARM_PRFLT",
                Value::Float(super::DISARM_PREFLIGHT as f32),
            ),
            (
                "COM_OBL_RC_ACT",
                Value::Int(if loss_action_hold { 5 } else { 4 }),
            ),
            ("COM_OF_LOSS_T", Value::Float(loss_timeout as f32)),
            ("COM_RC_IN_MODE", Value::Int(4)),
            ("MAV_SYS_ID", Value::Int(i32::from(system_id))),
            ("MAV_TYPE", Value::Int(2)),
            ("MIS_TAKEOFF_ALT", Value::Float(2.5)),
            ("MPC_LAND_SPEED", Value::Float(0.7)),
            ("NAV_DLL_ACT", Value::Int(0)),
            ("SYS_AUTOSTART", Value::Int(10040)),
        ];
        table.sort_by_key(|(n, _)| *n);
        Params { table }
    }

    pub fn get(&self, name: &str) -> Option<Value> {
        self.table.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }

    fn value_msg(&self, index: usize) -> MavMessage {
        let (name, v) = self.table[index];
        let (param_value, param_type) = v.wire();
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value,
            param_count: self.table.len() as u16,
            param_index: index as u16,
            param_id: name.into(),
            param_type,
        })
    }

    fn index_of(&self, id: &str) -> Option<usize> {
        self.table.iter().position(|(n, _)| *n == id)
    }

    /// The parameter protocol as PX4 answers it: the list, one by name or
    /// index, a set echoed (a wrong type or an unknown name is not set and,
    /// as PX4, answered with nothing but the current value if there is one).
    /// Returns the answers and the name of a parameter that changed.
    pub fn handle(&mut self, msg: &MavMessage) -> (Vec<MavMessage>, Option<&'static str>) {
        match msg {
            MavMessage::PARAM_REQUEST_LIST(_) => (
                (0..self.table.len()).map(|i| self.value_msg(i)).collect(),
                None,
            ),
            MavMessage::PARAM_REQUEST_READ(r) => {
                let name = r.param_id.to_str().unwrap_or("");
                let i = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|i| *i < self.table.len())
                } else {
                    self.index_of(name)
                };
                (i.map(|i| self.value_msg(i)).into_iter().collect(), None)
            }
            MavMessage::PARAM_SET(s) => {
                let name = s.param_id.to_str().unwrap_or("");
                let Some(i) = self.index_of(name) else {
                    return (vec![], None);
                };
                let changed = match self.table[i].1.same_type(s.param_value, s.param_type) {
                    Some(v) if v != self.table[i].1 => {
                        self.table[i].1 = v;
                        Some(self.table[i].0)
                    }
                    _ => None,
                };
                (vec![self.value_msg(i)], changed)
            }
            _ => (vec![], None),
        }
    }
}

/// AUTOPILOT_VERSION as PX4 SITL sends it (its capabilities, v1.15).
pub fn autopilot_version(system_id: u8) -> MavMessage {
    use MavProtocolCapability as C;
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: C::MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | C::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | C::MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        flight_sw_version: (1 << 24) | (15 << 16) | 0xFF,
        uid: 0x5349_544c_0000_0000 | u64::from(system_id),
        ..Default::default()
    })
}

/// The mission protocol with nothing stored: every list is empty, an empty
/// upload or a clear is accepted, anything else refused.
pub fn mission(msg: &MavMessage, to: (u8, u8)) -> Option<MavMessage> {
    let ack = |mission_type, result| {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: to.0,
            target_component: to.1,
            mavtype: result,
            mission_type,
            opaque_id: 0,
        })
    };
    Some(match msg {
        MavMessage::MISSION_REQUEST_LIST(r) => MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 0,
            target_system: to.0,
            target_component: to.1,
            mission_type: r.mission_type,
            opaque_id: 0,
        }),
        MavMessage::MISSION_CLEAR_ALL(c) => {
            ack(c.mission_type, MavMissionResult::MAV_MISSION_ACCEPTED)
        }
        MavMessage::MISSION_COUNT(c) if c.count == 0 => {
            ack(c.mission_type, MavMissionResult::MAV_MISSION_ACCEPTED)
        }
        MavMessage::MISSION_COUNT(c) => ack(c.mission_type, MavMissionResult::MAV_MISSION_NO_SPACE),
        _ => return None,
    })
}

/// TIMESYNC: a request (tc1 = 0) answered with our time, as PX4 does.
pub fn timesync(msg: &MavMessage, t: f64, to: (u8, u8)) -> Option<MavMessage> {
    match msg {
        MavMessage::TIMESYNC(r) if r.tc1 == 0 => Some(MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: (t * 1e9) as i64,
            ts1: r.ts1,
            target_system: to.0,
            target_component: to.1,
        })),
        _ => None,
    }
}

/// World NWU position → (lat, lon in degE7, altitude AMSL in mm).
fn global(p: &Vector3<f64>) -> (i32, i32, i32) {
    let (lat0, lon0, alt0) = HOME;
    let lat = lat0 + (p.x / EARTH_RADIUS).to_degrees();
    // West is +y in NWU: east = −y.
    let lon = lon0 + (-p.y / (EARTH_RADIUS * lat0.to_radians().cos())).to_degrees();
    (
        (lat * 1e7).round() as i32,
        (lon * 1e7).round() as i32,
        ((alt0 + p.z) * 1000.0).round() as i32,
    )
}

pub fn home_position(t: f64) -> MavMessage {
    let (lat, lon, alt) = global(&Vector3::zeros());
    MavMessage::HOME_POSITION(HOME_POSITION_DATA {
        latitude: lat,
        longitude: lon,
        altitude: alt,
        q: [1.0, 0.0, 0.0, 0.0],
        time_usec: (t * 1e6) as u64,
        ..Default::default()
    })
}

/// GPS_RAW_INT and GLOBAL_POSITION_INT from the estimate (world NWU).
pub fn gps_raw(t: f64, p: &Vector3<f64>, v: &Vector3<f64>) -> MavMessage {
    let (lat, lon, alt) = global(p);
    let ground = (v.x * v.x + v.y * v.y).sqrt();
    let cog = (-v.y).atan2(v.x).to_degrees().rem_euclid(360.0);
    MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        time_usec: (t * 1e6) as u64,
        lat,
        lon,
        alt,
        eph: 70,
        epv: 100,
        vel: (ground * 100.0) as u16,
        cog: (cog * 100.0) as u16,
        fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
        satellites_visible: 12,
        ..Default::default()
    })
}

pub fn global_position(t: f64, p: &Vector3<f64>, v: &Vector3<f64>, yaw_nwu: f64) -> MavMessage {
    let (lat, lon, alt) = global(p);
    let hdg = (-yaw_nwu).to_degrees().rem_euclid(360.0);
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: (t * 1e3) as u32,
        lat,
        lon,
        alt,
        relative_alt: (p.z * 1000.0).round() as i32,
        vx: (v.x * 100.0) as i16,
        vy: (-v.y * 100.0) as i16,
        vz: (-v.z * 100.0) as i16,
        hdg: (hdg * 100.0) as u16,
    })
}

/// SYS_STATUS as PX4's with every sensor and controller present, enabled
/// and healthy; the pre-arm bit when it would arm now (MAVSDK's
/// `is_armable`, QGroundControl's "Ready To Fly").
pub fn sys_status(armable: bool) -> MavMessage {
    use MavSysStatusSensor as S;
    let all = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | S::MAV_SYS_STATUS_SENSOR_3D_MAG
        | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | S::MAV_SYS_STATUS_SENSOR_GPS
        | S::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | S::MAV_SYS_STATUS_SENSOR_YAW_POSITION
        | S::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | S::MAV_SYS_STATUS_AHRS
        | S::MAV_SYS_STATUS_SENSOR_BATTERY
        | S::MAV_SYS_STATUS_PREARM_CHECK;
    let mut health = all;
    if !armable {
        health.remove(S::MAV_SYS_STATUS_PREARM_CHECK);
    }
    // No fence (not present), and not breached: MAVProxy announces "fence
    // breach" whenever the fence's health bit is clear, present or not.
    health |= S::MAV_SYS_STATUS_GEOFENCE;
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        onboard_control_sensors_present: all,
        onboard_control_sensors_enabled: all,
        onboard_control_sensors_health: health,
        voltage_battery: 16_000,
        current_battery: -1,
        battery_remaining: -1,
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(name: &str, v: f32, t: MavParamType) -> MavMessage {
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: v,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: t,
        })
    }

    fn value(m: &MavMessage) -> PARAM_VALUE_DATA {
        match m {
            MavMessage::PARAM_VALUE(v) => v.clone(),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn integers_go_bytewise_as_px4_sends_them_and_sets_keep_their_type() {
        let mut p = Params::new(1, 1.0, false);
        let (all, _) = p.handle(&MavMessage::PARAM_REQUEST_LIST(Default::default()));
        assert_eq!(all.len(), p.table.len());
        let act = all
            .iter()
            .map(value)
            .find(|v| v.param_id.to_str().unwrap() == "COM_OBL_RC_ACT")
            .unwrap();
        // 4 as an int32's bytes, not 4.0.
        assert_eq!(
            (act.param_value.to_bits(), act.param_type),
            (4, MavParamType::MAV_PARAM_TYPE_INT32)
        );
        let (out, changed) = p.handle(&set(
            "COM_OBL_RC_ACT",
            f32::from_bits(5),
            MavParamType::MAV_PARAM_TYPE_INT32,
        ));
        assert_eq!(
            (value(&out[0]).param_value.to_bits(), changed),
            (5, Some("COM_OBL_RC_ACT"))
        );
        // A C-cast 5.0 is not an int32 5: refused, the value stays.
        let (out, changed) = p.handle(&set(
            "COM_OBL_RC_ACT",
            3.0,
            MavParamType::MAV_PARAM_TYPE_REAL32,
        ));
        assert_eq!((value(&out[0]).param_value.to_bits(), changed), (5, None));
        let (out, _) = p.handle(&set(
            "COM_OF_LOSS_T",
            0.5,
            MavParamType::MAV_PARAM_TYPE_REAL32,
        ));
        assert_eq!(value(&out[0]).param_value, 0.5);
        assert_eq!(p.get("COM_OF_LOSS_T"), Some(Value::Float(0.5)));
        let (out, _) = p.handle(&set("NO_SUCH", 1.0, MavParamType::MAV_PARAM_TYPE_REAL32));
        assert!(out.is_empty());
        // Read by index: PX4's alphabetical order.
        let read = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: 0,
            ..Default::default()
        });
        assert_eq!(
            value(&p.handle(&read).0[0]).param_id.to_str().unwrap(),
            "COM_DISARM_LAND"
        );
    }

    #[test]
    fn the_mission_is_empty_and_timesync_answers_requests_only() {
        let list = MavMessage::MISSION_REQUEST_LIST(Default::default());
        assert!(
            matches!(mission(&list, (255, 190)), Some(MavMessage::MISSION_COUNT(c)) if c.count == 0 && c.target_system == 255)
        );
        let upload = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 3,
            ..Default::default()
        });
        assert!(
            matches!(mission(&upload, (255, 190)), Some(MavMessage::MISSION_ACK(a)) if a.mavtype != MavMissionResult::MAV_MISSION_ACCEPTED)
        );
        let req = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 42,
            ..Default::default()
        });
        assert!(
            matches!(timesync(&req, 2.0, (255, 190)), Some(MavMessage::TIMESYNC(r)) if r.ts1 == 42 && r.tc1 == 2_000_000_000)
        );
        let answer = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 5,
            ts1: 42,
            ..Default::default()
        });
        assert!(timesync(&answer, 2.0, (255, 190)).is_none());
    }

    #[test]
    fn a_position_north_west_and_up_of_home_is_north_west_and_higher() {
        let home = global(&Vector3::zeros());
        let (lat, lon, alt) = global(&Vector3::new(100.0, 100.0, 10.0));
        assert!(lat > home.0 && lon < home.1 && alt == home.2 + 10_000);
        // 100 m north is 0.000899° of latitude.
        assert!((f64::from(lat - home.0) * 1e-7 - 100.0 / EARTH_RADIUS * 57.29578).abs() < 1e-6);
        let MavMessage::SYS_STATUS(s) = sys_status(false) else {
            panic!()
        };
        assert!(!s
            .onboard_control_sensors_health
            .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK));
        assert!(s
            .onboard_control_sensors_present
            .contains(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS));
    }
}
