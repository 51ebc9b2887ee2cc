//! The SSC-32 servo controller's serial protocol, both ways: the commands the
//! daemon sends and the parser the emulator (and tests) read them with.
//!
//! ASCII, case-insensitive, whitespace between tokens ignored, every command
//! ends with CR; ESC before CR cancels the command. The board gives no reply
//! to a malformed command; the parser counts them instead.

pub mod poll_monitor;

use std::fmt::Write as _;

pub const CR: u8 = b'\r';
pub const ESC: u8 = 27;
/// The largest T (ms) and the channel range the board accepts.
pub const MAX_TIME_MS: u32 = 65_535;
pub const CHANNELS: u8 = 32;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoMove {
    pub channel: u8,
    /// µs; 0 turns the pulse off.
    pub pulse_us: u16,
    /// µs per second.
    pub speed: Option<u32>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// `#<ch>P<pw>[S<spd>]… [T<ms>]`: all channels start and end together.
    Move {
        moves: Vec<ServoMove>,
        time_ms: Option<u32>,
    },
    /// `#<ch>PO<offset>`, −100…+100 µs.
    Offset { channel: u8, offset_us: i16 },
    /// `STOP <ch>`.
    Stop { channel: u8 },
    /// `Q`: `.` when the last move is done, `+` while moving.
    QueryMoving,
    /// `QP <ch>…`: one byte per channel, pulse / 10.
    QueryPulse { channels: Vec<u8> },
    /// `VER`: the firmware version, ending in CR.
    Version,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Ssc32Error {
    #[error("malformed SSC-32 command {text:?}: {why}")]
    Malformed { text: String, why: &'static str },
}

/// The command's bytes, CR included.
pub fn encode(cmd: &Command) -> Vec<u8> {
    let mut s = String::new();
    match cmd {
        Command::Move { moves, time_ms } => {
            for m in moves {
                let _ = write!(s, "#{}P{}", m.channel, m.pulse_us);
                if let Some(v) = m.speed {
                    let _ = write!(s, "S{v}");
                }
            }
            if let Some(t) = time_ms {
                let _ = write!(s, "T{}", (*t).min(MAX_TIME_MS));
            }
        }
        Command::Offset { channel, offset_us } => {
            let _ = write!(s, "#{channel}PO{offset_us}");
        }
        Command::Stop { channel } => {
            let _ = write!(s, "STOP {channel}");
        }
        Command::QueryMoving => s.push('Q'),
        Command::QueryPulse { channels } => {
            s.push_str("QP");
            for c in channels {
                let _ = write!(s, " {c}");
            }
        }
        Command::Version => s.push_str("VER"),
    }
    let mut b = s.into_bytes();
    b.push(CR);
    b
}

struct Cursor<'a> {
    s: &'a [u8],
    i: usize,
}

impl Cursor<'_> {
    fn skip_ws(&mut self) {
        while self.i < self.s.len() && matches!(self.s[self.i], b' ' | b'\t' | b'\n') {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.s.get(self.i).map(|c| c.to_ascii_uppercase())
    }
    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }
    fn eat_word(&mut self, w: &str) -> bool {
        let save = self.i;
        for c in w.bytes() {
            if !self.eat(c) {
                self.i = save;
                return false;
            }
        }
        true
    }
    fn number(&mut self) -> Option<i64> {
        self.skip_ws();
        let start = self.i;
        if self.i < self.s.len() && (self.s[self.i] == b'-' || self.s[self.i] == b'+') {
            self.i += 1;
        }
        let digits = self.i;
        while self.i < self.s.len() && self.s[self.i].is_ascii_digit() {
            self.i += 1;
        }
        if self.i == digits || self.i - digits > 9 {
            self.i = start;
            return None;
        }
        std::str::from_utf8(&self.s[start..self.i])
            .ok()?
            .parse()
            .ok()
    }
    /// Digits only (channels carry no sign).
    fn unsigned(&mut self) -> Option<i64> {
        self.skip_ws();
        match self.s.get(self.i) {
            Some(c) if c.is_ascii_digit() => self.number(),
            _ => None,
        }
    }
    fn done(&mut self) -> bool {
        self.skip_ws();
        self.i >= self.s.len()
    }
}

/// Parse one command (without its CR).
pub fn parse_command(text: &[u8]) -> Result<Command, Ssc32Error> {
    let bad = |why| Ssc32Error::Malformed {
        text: String::from_utf8_lossy(text).into_owned(),
        why,
    };
    let mut c = Cursor { s: text, i: 0 };
    let channel = |v: Option<i64>| -> Result<u8, Ssc32Error> {
        match v {
            Some(ch) if (0..i64::from(CHANNELS)).contains(&ch) => Ok(ch as u8),
            Some(_) => Err(bad("channel outside 0–31")),
            None => Err(bad("channel number expected")),
        }
    };
    let cmd = if c.peek() == Some(b'#') {
        let mut moves = Vec::new();
        let mut offset = None;
        while c.eat(b'#') {
            let ch = channel(c.unsigned())?;
            if !c.eat(b'P') {
                return Err(bad("P expected after the channel"));
            }
            if c.eat(b'O') {
                let v = c.number().ok_or_else(|| bad("offset expected"))?;
                if !(-100..=100).contains(&v) {
                    return Err(bad("offset outside ±100 µs"));
                }
                if offset.is_some() {
                    return Err(bad("one offset per command"));
                }
                offset = Some((ch, v as i16));
                continue;
            }
            let pw = c.number().ok_or_else(|| bad("pulse width expected"))?;
            if !(0..=65_535).contains(&pw) {
                return Err(bad("pulse width out of range"));
            }
            let speed = if c.eat(b'S') {
                let v = c.number().ok_or_else(|| bad("speed expected"))?;
                if v < 0 {
                    return Err(bad("negative speed"));
                }
                Some(v as u32)
            } else {
                None
            };
            moves.push(ServoMove {
                channel: ch,
                pulse_us: pw as u16,
                speed,
            });
        }
        match (offset, moves.is_empty()) {
            (Some((channel, offset_us)), true) => Command::Offset { channel, offset_us },
            (Some(_), false) => return Err(bad("offset mixed with moves")),
            (None, _) => {
                let time_ms = if c.eat(b'T') {
                    let v = c.number().ok_or_else(|| bad("time expected"))?;
                    if !(0..=i64::from(MAX_TIME_MS)).contains(&v) {
                        return Err(bad("time outside 0–65535 ms"));
                    }
                    Some(v as u32)
                } else {
                    None
                };
                Command::Move { moves, time_ms }
            }
        }
    } else if c.eat_word("VER") {
        Command::Version
    } else if c.eat_word("STOP") {
        Command::Stop {
            channel: channel(c.unsigned())?,
        }
    } else if c.eat_word("QP") {
        let mut channels = Vec::new();
        while let Some(v) = c.unsigned() {
            channels.push(channel(Some(v))?);
        }
        if !c.done() {
            return Err(bad("channel number expected"));
        }
        if channels.is_empty() {
            return Err(bad("QP needs a channel"));
        }
        Command::QueryPulse { channels }
    } else if c.eat(b'Q') {
        Command::QueryMoving
    } else {
        return Err(bad("unknown command"));
    };
    if !c.done() {
        return Err(bad("trailing characters"));
    }
    Ok(cmd)
}

/// Splits a byte stream into commands at CR, drops ESC-cancelled ones and
/// counts the malformed ones.
#[derive(Debug, Default, Clone)]
pub struct StreamParser {
    buf: Vec<u8>,
    /// The current line outgrew any command: refused at its CR.
    overflow: bool,
    /// Commands refused by [`parse_command`] (and over-long lines).
    pub malformed: u64,
    /// Commands cancelled with ESC.
    pub cancelled: u64,
}

/// A line longer than this cannot be a command; the board's queue is 128.
const MAX_LINE: usize = 256;

impl StreamParser {
    pub fn feed(&mut self, bytes: &[u8]) -> Vec<Command> {
        let mut out = Vec::new();
        for &b in bytes {
            match b {
                CR => {
                    if self.overflow {
                        self.malformed += 1;
                    } else if !self.buf.is_empty() {
                        match parse_command(&self.buf) {
                            Ok(c) => out.push(c),
                            Err(_) => self.malformed += 1,
                        }
                    }
                    self.buf.clear();
                    self.overflow = false;
                }
                ESC => {
                    self.cancelled += 1;
                    self.buf.clear();
                    self.overflow = false;
                }
                _ => {
                    if self.buf.len() < MAX_LINE {
                        self.buf.push(b);
                    } else {
                        self.overflow = true;
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_command_round_trips_through_encode_and_parse() {
        let cmds = [
            Command::Move {
                moves: vec![
                    ServoMove {
                        channel: 0,
                        pulse_us: 1500,
                        speed: None,
                    },
                    ServoMove {
                        channel: 31,
                        pulse_us: 600,
                        speed: Some(1000),
                    },
                ],
                time_ms: Some(20),
            },
            Command::Move {
                moves: vec![ServoMove {
                    channel: 2,
                    pulse_us: 0,
                    speed: None,
                }],
                time_ms: None,
            },
            Command::Offset {
                channel: 5,
                offset_us: -20,
            },
            Command::Stop { channel: 7 },
            Command::QueryMoving,
            Command::QueryPulse {
                channels: vec![0, 1, 2],
            },
            Command::Version,
        ];
        for c in cmds {
            let bytes = encode(&c);
            assert_eq!(*bytes.last().unwrap(), CR);
            assert_eq!(
                parse_command(&bytes[..bytes.len() - 1]),
                Ok(c.clone()),
                "{}",
                String::from_utf8_lossy(&bytes)
            );
        }
    }

    #[test]
    fn grammar_is_case_and_space_insensitive() {
        assert_eq!(
            parse_command(b" #1 p1500 s200 #2P900 t100"),
            Ok(Command::Move {
                moves: vec![
                    ServoMove {
                        channel: 1,
                        pulse_us: 1500,
                        speed: Some(200)
                    },
                    ServoMove {
                        channel: 2,
                        pulse_us: 900,
                        speed: None
                    },
                ],
                time_ms: Some(100)
            })
        );
        assert_eq!(parse_command(b"ver"), Ok(Command::Version));
        assert_eq!(
            parse_command(b"qp 3\t4"),
            Ok(Command::QueryPulse {
                channels: vec![3, 4]
            })
        );
    }

    #[test]
    fn garbage_is_refused_and_counted_and_esc_cancels() {
        for bad in [
            &b"#40P1500"[..],
            b"#1X",
            b"HELLO",
            b"#1P1500T99999",
            b"QP",
            b"#1PO500",
            b"Q Q",
            b"#1P",
        ] {
            assert!(
                parse_command(bad).is_err(),
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        let mut p = StreamParser::default();
        let mut stream = b"\x00\xffjunk\r#0P1500\rVER\r#1P1000".to_vec();
        stream.push(ESC);
        stream.extend_from_slice(b"\rQ\r");
        let got = p.feed(&stream);
        assert_eq!(got.len(), 3, "{got:?}");
        assert_eq!(got[1], Command::Version);
        assert_eq!(p.malformed, 1);
        assert_eq!(p.cancelled, 1);
        // A command split across reads is assembled.
        let mut p = StreamParser::default();
        assert!(p.feed(b"#0P15").is_empty());
        assert_eq!(p.feed(b"00\r").len(), 1);
        // An endless line does not grow the buffer without bound, and a
        // command hidden at the end of one is not taken.
        let mut p = StreamParser::default();
        p.feed(&vec![b'1'; 100_000]);
        p.feed(b"\r");
        assert_eq!(p.malformed, 1);
        let mut long = b"#0P1500".to_vec();
        long.extend(vec![b' '; 300]);
        long.extend(b"#1P2000\r");
        assert!(p.feed(&long).is_empty());
        assert_eq!(p.malformed, 2);
        // Channels carry no sign; two offsets in one command are refused.
        assert!(parse_command(b"#-0P1500").is_err() && parse_command(b"QP +3").is_err());
        assert!(parse_command(b"#0PO10#1PO20").is_err());
    }
}
