//! The emulated SSC-32: the board's behaviour behind the serial line (group
//! moves with S and T, the first-move rule, offsets, STOP, Q, QP, VER;
//! malformed input ignored and counted) and, in [`ServoPhysics`], the hobby
//! servo each channel drives (rate limit, deadband, torque limit).

use crate::ssc32_line::{Command, LineReader};

pub const VERSION: &str = "SSC32-V2.50USB";

#[derive(Debug, Clone, Copy, Default)]
pub struct Channel {
    /// Pulse being output, µs (0: off).
    pub pulse: f64,
    pub target: f64,
    /// µs/s towards the target (infinite: jump).
    pub speed: f64,
    pub offset: f64,
    pub powered: bool,
}

#[derive(Debug, Clone, Default)]
pub struct Board {
    pub channels: [Channel; 32],
    parser: LineReader,
    pub commands: u64,
    /// Group moves taken (lockstep waits for the ones the daemon wrote).
    pub moves: u64,
}

impl Board {
    pub fn malformed(&self) -> u64 {
        self.parser.malformed
    }

    /// Bytes from the line; returns the board's answer bytes (often none).
    pub fn input(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        for cmd in self.parser.read(bytes) {
            self.commands += 1;
            match cmd {
                Command::GroupMove { moves, time_ms } => {
                    self.moves += 1;
                    // All channels of a group arrive together: the slowest
                    // sets the time, T is a lower bound.
                    let mut duration: f64 = time_ms.map(|t| f64::from(t) * 1e-3).unwrap_or(0.0);
                    for m in &moves {
                        let c = &self.channels[m.channel as usize];
                        if let (true, Some(s)) = (c.powered, m.speed) {
                            if s > 0 {
                                duration = duration
                                    .max((f64::from(m.pulse_us) - c.pulse).abs() / f64::from(s));
                            }
                        }
                    }
                    for m in moves {
                        let c = &mut self.channels[m.channel as usize];
                        let target = if m.pulse_us == 0 {
                            0.0
                        } else {
                            f64::from(m.pulse_us).clamp(500.0, 2500.0)
                        };
                        if m.pulse_us == 0 {
                            *c = Channel {
                                offset: c.offset,
                                ..Channel::default()
                            };
                            continue;
                        }
                        if !c.powered {
                            // First move: S and T are ignored.
                            c.powered = true;
                            c.pulse = target;
                            c.target = target;
                            c.speed = f64::INFINITY;
                            continue;
                        }
                        c.target = target;
                        c.speed = if duration > 0.0 {
                            (target - c.pulse).abs() / duration
                        } else {
                            f64::INFINITY
                        };
                    }
                }
                Command::Offset { channel, offset_us } => {
                    self.channels[channel as usize].offset = f64::from(offset_us)
                }
                Command::Stop { channel } => {
                    let c = &mut self.channels[channel as usize];
                    c.target = c.pulse;
                }
                Command::QueryMovement => {
                    let moving = self
                        .channels
                        .iter()
                        .any(|c| c.powered && c.pulse != c.target);
                    out.push(if moving { b'+' } else { b'.' });
                }
                Command::QueryPulse { channels } => {
                    for ch in channels {
                        out.push(
                            (self.channels[ch as usize].pulse / 10.0)
                                .round()
                                .clamp(0.0, 255.0) as u8,
                        );
                    }
                }
                Command::Version => {
                    out.extend_from_slice(VERSION.as_bytes());
                    out.push(b'\r');
                }
            }
        }
        out
    }

    pub fn advance(&mut self, dt: f64) {
        for c in self.channels.iter_mut().filter(|c| c.powered) {
            let step = c.speed * dt;
            let d = c.target - c.pulse;
            c.pulse = if !step.is_finite() || d.abs() <= step {
                c.target
            } else {
                c.pulse + step * d.signum()
            };
        }
    }

    /// Pulse on a channel including its offset, or None when unpowered.
    pub fn output(&self, ch: u8) -> Option<f64> {
        let c = &self.channels[ch as usize];
        c.powered.then_some(c.pulse + c.offset)
    }
}

/// A position servo: its own reference chases the commanded angle at its
/// rated speed; a stiff, damped, torque-limited loop follows the reference.
#[derive(Debug, Clone, Copy)]
pub struct ServoPhysics {
    pub stiffness: f64,
    pub damping: f64,
    pub max_torque: f64,
    /// rad/s.
    pub speed: f64,
    /// rad: commanded changes smaller than this do not move the reference.
    pub deadband: f64,
    reference: Option<f64>,
}

impl ServoPhysics {
    pub fn new(stiffness: f64, damping: f64, max_torque: f64, speed: f64, deadband: f64) -> Self {
        ServoPhysics {
            stiffness,
            damping,
            max_torque,
            speed,
            deadband,
            reference: None,
        }
    }

    /// Torque for the commanded angle (None: unpowered) at joint state (θ, θ̇).
    pub fn torque(&mut self, command: Option<f64>, theta: f64, theta_d: f64, dt: f64) -> f64 {
        let Some(cmd) = command else {
            self.reference = None;
            return 0.0;
        };
        let r = self.reference.get_or_insert(theta);
        let e = cmd - *r;
        if e.abs() > self.deadband {
            *r += e.clamp(-self.speed * dt, self.speed * dt);
        }
        (self.stiffness * (*r - theta) - self.damping * theta_d)
            .clamp(-self.max_torque, self.max_torque)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bounded fuzzing of the emulator's line parser (issue 13): 20 000
    /// seeded random lines, biased toward the protocol's own characters.
    #[test]
    fn random_lines_never_panic_the_board_and_it_still_answers_afterwards() {
        let mut rng = crate::sim::noise::Rng::new(7);
        let alphabet = b"#PSTQVOER0123456789 -\r\x1b";
        let mut b = Board::default();
        for _ in 0..20_000 {
            let n = (rng.next_u64() % 80) as usize;
            let line: Vec<u8> = (0..n)
                .map(|_| {
                    let r = rng.next_u64();
                    if r % 3 == 0 {
                        r as u8
                    } else {
                        alphabet[(r >> 8) as usize % alphabet.len()]
                    }
                })
                .collect();
            let _ = b.input(&line);
            b.advance(1e-3);
            for ch in 0..32 {
                if let Some(pw) = b.output(ch) {
                    assert!(
                        pw.is_finite() && (0.0..=2500.0).contains(&pw),
                        "ch {ch}: {pw}"
                    );
                }
            }
        }
        assert!(b.malformed() > 0);
        let _ = b.input(b"\r");
        assert_eq!(b.input(b"VER\r"), b"SSC32-V2.50USB\r");
    }

    #[test]
    fn board_answers_like_the_real_one_and_moves_together() {
        let mut b = Board::default();
        assert_eq!(b.input(b"VER\r"), b"SSC32-V2.50USB\r");
        // First move jumps; a timed group move arrives together.
        assert!(b.input(b"#0P1000#1P1000\r").is_empty());
        assert_eq!(b.output(0), Some(1000.0));
        b.input(b"#0P2000#1P1500T1000\r");
        assert_eq!(b.input(b"Q\r"), b"+");
        for _ in 0..500 {
            b.advance(1e-3);
        }
        assert!(
            (b.output(0).unwrap() - 1500.0).abs() < 1.0
                && (b.output(1).unwrap() - 1250.0).abs() < 1.0
        );
        for _ in 0..600 {
            b.advance(1e-3);
        }
        assert_eq!(b.input(b"Q\r"), b".");
        assert_eq!(b.input(b"QP 0 1 5\r"), vec![200, 150, 0]);
        // Garbage: no answer, counted.
        assert!(b.input(b"#99P1500\rhello\r\x01\x02\r").is_empty());
        assert_eq!(b.malformed(), 3);
        assert_eq!(b.output(0), Some(2000.0));
    }

    #[test]
    fn servo_holds_against_a_load_and_respects_its_limits() {
        let mut s = ServoPhysics::new(20.0, 0.3, 0.4, 5.0, 0.001);
        let (mut th, mut thd) = (0.0, 0.0);
        let inertia = 3e-4;
        let load = -0.05; // gravity-like torque
        for _ in 0..2000 {
            let tau = s.torque(Some(0.5), th, thd, 1e-4);
            assert!(tau.abs() <= 0.4 + 1e-12);
            let acc = (tau + load) / inertia;
            thd += acc * 1e-4;
            th += thd * 1e-4;
        }
        // 0.5 rad at 5 rad/s takes 0.1 s; at 0.2 s it sits there, sagging by load/k.
        assert!((th - (0.5 + load / 20.0)).abs() < 5e-3, "{th}");
        assert_eq!(s.torque(None, th, thd, 1e-4), 0.0);
    }
}
