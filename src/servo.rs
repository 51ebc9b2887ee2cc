//! The arm's servo driver, pure: joint targets (rad) to SSC-32 group moves,
//! through the calibration, rate-limited to the servo speed, clamped to the
//! travel, with the board's first-move rule.

use crate::config::{ServoCalibration, Servos};
use crate::ssc32::{Command, ServoMove};

#[derive(Debug, Clone)]
pub struct ServoDriver {
    joints: [ServoCalibration; 2],
    gripper: crate::config::Gripper,
    /// Pulses last commanded, µs (None before the first move).
    last: Option<[f64; 2]>,
    /// Targets clamped to the travel so far.
    pub clamped: u64,
    /// A gripper pulse set by hand (MAV_CMD_DO_SET_SERVO), until the next
    /// open/close command.
    pub manual_gripper_us: Option<f64>,
}

impl ServoDriver {
    pub fn new(s: &Servos) -> Self {
        ServoDriver {
            joints: [s.joint1.clone(), s.joint2.clone()],
            gripper: s.gripper.clone(),
            last: None,
            clamped: 0,
            manual_gripper_us: None,
        }
    }

    /// Joint angles of the pulses last commanded (the arm's estimate when the
    /// servos report nothing).
    /// New gripper pulses (they are only end points: safe at any time).
    pub fn set_gripper(&mut self, g: &crate::config::Gripper) {
        self.gripper = g.clone();
    }

    pub fn commanded_angles(&self) -> Option<[f64; 2]> {
        self.last.map(|p| {
            [
                self.joints[0].angle_for(p[0]),
                self.joints[1].angle_for(p[1]),
            ]
        })
    }

    /// The move towards `targets` after `dt` s, with the gripper open or closed.
    ///
    /// The first move is a plain `#chP` (the board ignores S and T until it
    /// knows where the servo is). Later ones move at most the servo's speed
    /// times `dt` and carry T = `dt`, so streamed moves blend.
    pub fn step(&mut self, dt: f64, targets: [f64; 2], gripper_closed: bool) -> Command {
        let mut pulses = [0.0; 2];
        for k in 0..2 {
            let cal = &self.joints[k];
            let mut p = cal.pulse_for(targets[k]);
            if !p.is_finite() {
                p = self.last.map(|l| l[k]).unwrap_or(cal.pulse_at_zero_us);
            }
            if let Some(last) = self.last {
                let max_step = cal.speed * cal.us_per_rad * dt.max(0.0);
                p = p.clamp(last[k] - max_step, last[k] + max_step);
            }
            let [lo, hi] = cal.travel_us;
            if p < lo || p > hi {
                self.clamped += 1;
                p = p.clamp(lo, hi);
            }
            pulses[k] = p;
        }
        let first = self.last.is_none();
        self.last = Some(pulses);
        let g = match self.manual_gripper_us {
            Some(us) => us,
            None if gripper_closed => self.gripper.closed_us,
            None => self.gripper.open_us,
        };
        let mv = |channel: u8, p: f64| ServoMove {
            channel,
            pulse_us: p.round() as u16,
            speed: None,
        };
        Command::Move {
            moves: vec![
                mv(self.joints[0].channel, pulses[0]),
                mv(self.joints[1].channel, pulses[1]),
                mv(self.gripper.channel, g),
            ],
            time_ms: if first {
                None
            } else {
                Some(((dt * 1e3).round() as u32).max(1))
            },
        }
    }

    /// Hold where the arm is: the last pulses again, without a time.
    pub fn hold(&self) -> Option<Command> {
        let p = self.last?;
        Some(Command::Move {
            moves: (0..2)
                .map(|k| ServoMove {
                    channel: self.joints[k].channel,
                    pulse_us: p[k].round() as u16,
                    speed: None,
                })
                .collect(),
            time_ms: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn first_move_is_plain_then_rate_limited_and_clamped() {
        let c = Config::embedded();
        let mut d = ServoDriver::new(&c.servos);
        let a = 60f64.to_radians();
        let Command::Move { moves, time_ms } = d.step(0.02, [a, 0.2], false) else {
            panic!()
        };
        assert_eq!(time_ms, None);
        assert_eq!(moves.len(), 3);
        assert_eq!(
            moves[0].pulse_us,
            c.servos.joint1.pulse_for(a).round() as u16
        );
        assert_eq!(moves[2].pulse_us, 1000);
        // A jump of 90° is cut to the servo speed over 20 ms.
        let Command::Move { moves, time_ms } = d.step(0.02, [a + 1.5, 0.2], true) else {
            panic!()
        };
        assert_eq!(time_ms, Some(20));
        let max = c.servos.joint1.speed * c.servos.joint1.us_per_rad * 0.02;
        let moved = moves[0].pulse_us as f64 - c.servos.joint1.pulse_for(a);
        assert!((moved - max).abs() < 1.0, "{moved} vs {max}");
        assert_eq!(moves[2].pulse_us, 2000);
        // Beyond the travel: clamped and counted.
        for _ in 0..200 {
            d.step(0.02, [3.0, 0.2], true);
        }
        assert!(d.clamped > 0);
        let ang = d.commanded_angles().unwrap();
        assert!((c.servos.joint1.pulse_for(ang[0]) - c.servos.joint1.travel_us[1]).abs() < 1e-6);
        assert!(d.hold().is_some());
    }
}
