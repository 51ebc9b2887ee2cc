//! The emulated SSC-32's own reading of its serial line, written from the
//! board's manual (docs: design/ssc32.md) rather than taken from the daemon's
//! `ssc32` module, so that an error in the daemon's encoder cannot be
//! cancelled out by the same error in the emulator's parser.
//!
//! The protocol as the board reads it:
//!
//! - ASCII, case-insensitive; spaces, tabs and line feeds are ignored (they
//!   only separate numbers); every command ends with CR. ESC before the CR
//!   cancels the command. A malformed command gets no reply (here: counted).
//! - `#<ch>P<pw>[S<spd>]…[T<ms>]`: a group move, ch 0–31, pw µs (0 turns the
//!   pulse off; the board clamps others to 500–2500), S µs/s, one T ≤ 65535 ms
//!   at the end for the whole group.
//! - `#<ch>PO<offset>`: centre offset, −100…+100 µs.
//! - `STOP <ch>`, `Q`, `QP <ch> [<ch>…]`, `VER`.

pub const CR: u8 = 13;
pub const ESC: u8 = 27;
/// A line longer than this is no command (the board's input queue holds
/// 128 bytes; the limit leaves room for whitespace).
pub const LINE_LIMIT: usize = 256;

const CHANNELS: i64 = 32;
const MAX_TIME_MS: i64 = 65_535;
const MAX_OFFSET_US: i64 = 100;

/// One channel of a group move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelMove {
    pub channel: u8,
    /// µs; 0 turns the pulse off.
    pub pulse_us: u16,
    /// µs per second, when given.
    pub speed: Option<u32>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// `#<ch>P<pw>[S<spd>]…[T<ms>]`.
    GroupMove {
        moves: Vec<ChannelMove>,
        time_ms: Option<u32>,
    },
    /// `#<ch>PO<offset>`.
    Offset { channel: u8, offset_us: i16 },
    /// `STOP <ch>`.
    Stop { channel: u8 },
    /// `Q`.
    QueryMovement,
    /// `QP <ch>…`.
    QueryPulse { channels: Vec<u8> },
    /// `VER`.
    Version,
}

/// A token of a command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Token {
    /// A letter, upper case.
    Letter(u8),
    Hash,
    /// A run of digits, with the sign written before it (if any).
    Number {
        value: i64,
        signed: bool,
    },
}

/// The line's tokens, or None if it holds anything else (or a number too
/// large for any field).
fn tokens(line: &[u8]) -> Option<Vec<Token>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < line.len() {
        let b = line[i];
        match b {
            b' ' | b'\t' | b'\n' => i += 1,
            b'#' => {
                out.push(Token::Hash);
                i += 1;
            }
            b'a'..=b'z' | b'A'..=b'Z' => {
                out.push(Token::Letter(b.to_ascii_uppercase()));
                i += 1;
            }
            b'0'..=b'9' | b'+' | b'-' => {
                let negative = b == b'-';
                let signed = !b.is_ascii_digit();
                if signed {
                    i += 1;
                }
                let start = i;
                let mut value: i64 = 0;
                while i < line.len() && line[i].is_ascii_digit() {
                    value = value
                        .checked_mul(10)?
                        .checked_add(i64::from(line[i] - b'0'))?;
                    if value > i64::from(u32::MAX) {
                        return None;
                    }
                    i += 1;
                }
                if i == start {
                    return None; // a sign without digits
                }
                out.push(Token::Number {
                    value: if negative { -value } else { value },
                    signed,
                });
            }
            _ => return None,
        }
    }
    Some(out)
}

struct Tokens {
    t: Vec<Token>,
    i: usize,
}

impl Tokens {
    fn next_is(&self, t: Token) -> bool {
        self.t.get(self.i) == Some(&t)
    }
    fn take(&mut self, t: Token) -> bool {
        let hit = self.next_is(t);
        if hit {
            self.i += 1;
        }
        hit
    }
    fn letter(&mut self, c: u8) -> bool {
        self.take(Token::Letter(c))
    }
    fn word(&mut self, w: &[u8]) -> bool {
        let hit = w
            .iter()
            .enumerate()
            .all(|(k, &c)| self.t.get(self.i + k) == Some(&Token::Letter(c)));
        if hit {
            self.i += w.len();
        }
        hit
    }
    /// A number, sign allowed.
    fn signed(&mut self) -> Option<i64> {
        match self.t.get(self.i) {
            Some(&Token::Number { value, .. }) => {
                self.i += 1;
                Some(value)
            }
            _ => None,
        }
    }
    /// A number written without a sign.
    fn unsigned(&mut self) -> Option<i64> {
        match self.t.get(self.i) {
            Some(&Token::Number {
                value,
                signed: false,
            }) => {
                self.i += 1;
                Some(value)
            }
            _ => None,
        }
    }
    fn channel(&mut self) -> Option<u8> {
        self.unsigned()
            .filter(|c| (0..CHANNELS).contains(c))
            .map(|c| c as u8)
    }
    fn at_end(&self) -> bool {
        self.i == self.t.len()
    }
}

/// One command line (without its CR); None if it is not a command.
pub fn parse_line(line: &[u8]) -> Option<Command> {
    let mut t = Tokens {
        t: tokens(line)?,
        i: 0,
    };
    let cmd = if t.next_is(Token::Hash) {
        hash_command(&mut t)?
    } else if t.word(b"VER") {
        Command::Version
    } else if t.word(b"STOP") {
        Command::Stop {
            channel: t.channel()?,
        }
    } else if t.word(b"QP") {
        let mut channels = Vec::new();
        while !t.at_end() {
            channels.push(t.channel()?);
        }
        if channels.is_empty() {
            return None;
        }
        Command::QueryPulse { channels }
    } else if t.letter(b'Q') {
        Command::QueryMovement
    } else {
        return None;
    };
    t.at_end().then_some(cmd)
}

/// `#…`: a group move or an offset.
fn hash_command(t: &mut Tokens) -> Option<Command> {
    let mut moves = Vec::new();
    let mut offset = None;
    while t.take(Token::Hash) {
        let channel = t.channel()?;
        if !t.letter(b'P') {
            return None;
        }
        if t.letter(b'O') {
            let v = t.signed().filter(|v| v.abs() <= MAX_OFFSET_US)?;
            if offset.is_some() {
                return None;
            }
            offset = Some(Command::Offset {
                channel,
                offset_us: v as i16,
            });
            continue;
        }
        let pulse_us = u16::try_from(t.unsigned()?).ok()?;
        let speed = if t.letter(b'S') {
            Some(u32::try_from(t.unsigned()?).ok()?)
        } else {
            None
        };
        moves.push(ChannelMove {
            channel,
            pulse_us,
            speed,
        });
    }
    match offset {
        // An offset stands alone, without moves or a time.
        Some(o) => moves.is_empty().then_some(o),
        None => {
            let time_ms = if t.letter(b'T') {
                let v = t.unsigned().filter(|v| *v <= MAX_TIME_MS)?;
                Some(v as u32)
            } else {
                None
            };
            Some(Command::GroupMove { moves, time_ms })
        }
    }
}

/// The board's input: bytes in (a command may arrive over several reads),
/// commands out at each CR; ESC drops the command being received; lines that
/// are no command are skipped and counted.
#[derive(Debug, Clone, Default)]
pub struct LineReader {
    line: Vec<u8>,
    /// The current line outgrew [`LINE_LIMIT`]: skipped at its CR.
    too_long: bool,
    /// Lines skipped as no command (too long, unknown, out of range).
    pub malformed: u64,
    /// Commands cancelled with ESC.
    pub cancelled: u64,
}

impl LineReader {
    pub fn read(&mut self, bytes: &[u8]) -> Vec<Command> {
        let mut out = Vec::new();
        for &b in bytes {
            match b {
                CR => {
                    let blank = self.line.iter().all(|c| matches!(c, b' ' | b'\t' | b'\n'));
                    if self.too_long {
                        self.malformed += 1;
                    } else if !blank {
                        match parse_line(&self.line) {
                            Some(c) => out.push(c),
                            None => self.malformed += 1,
                        }
                    }
                    self.line.clear();
                    self.too_long = false;
                }
                ESC => {
                    self.cancelled += 1;
                    self.line.clear();
                    self.too_long = false;
                }
                _ if self.line.len() >= LINE_LIMIT => self.too_long = true,
                _ => self.line.push(b),
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mv(channel: u8, pulse_us: u16, speed: Option<u32>) -> ChannelMove {
        ChannelMove {
            channel,
            pulse_us,
            speed,
        }
    }

    #[test]
    fn every_command_form_is_read() {
        let cases: [(&[u8], Command); 12] = [
            (
                b"#0P1500",
                Command::GroupMove {
                    moves: vec![mv(0, 1500, None)],
                    time_ms: None,
                },
            ),
            (
                b"#5P1600S750",
                Command::GroupMove {
                    moves: vec![mv(5, 1600, Some(750))],
                    time_ms: None,
                },
            ),
            (
                b"#0P1500#31P600S1000#2P0T20",
                Command::GroupMove {
                    moves: vec![mv(0, 1500, None), mv(31, 600, Some(1000)), mv(2, 0, None)],
                    time_ms: Some(20),
                },
            ),
            (
                b" #1 p1500 s200 #2P900 t65535",
                Command::GroupMove {
                    moves: vec![mv(1, 1500, Some(200)), mv(2, 900, None)],
                    time_ms: Some(65_535),
                },
            ),
            (
                b"#5PO-20",
                Command::Offset {
                    channel: 5,
                    offset_us: -20,
                },
            ),
            (
                b"#5 po 100",
                Command::Offset {
                    channel: 5,
                    offset_us: 100,
                },
            ),
            (b"STOP 7", Command::Stop { channel: 7 }),
            (b"stop3", Command::Stop { channel: 3 }),
            (b"Q", Command::QueryMovement),
            (
                b"QP 0 1\t2",
                Command::QueryPulse {
                    channels: vec![0, 1, 2],
                },
            ),
            (b"qp31", Command::QueryPulse { channels: vec![31] }),
            (b"ver", Command::Version),
        ];
        for (line, cmd) in cases {
            let text = String::from_utf8_lossy(line);
            assert_eq!(parse_line(line), Some(cmd.clone()), "{text}");
            let mut r = LineReader::default();
            let mut bytes = line.to_vec();
            bytes.push(CR);
            assert_eq!(r.read(&bytes), vec![cmd], "{text}");
            assert_eq!(r.malformed, 0);
        }
    }

    #[test]
    fn malformed_commands_are_refused() {
        for bad in [
            &b"#32P1500"[..], // channel out of range
            b"#-0P1500",      // signed channel
            b"#1",
            b"#1P",
            b"#1X1500",
            b"#1P-5",
            b"#1P65536",
            b"#1P1500S",
            b"#1P1500S-3",
            b"#1P1500T65536",
            b"#1P1500T",
            b"#1P1500T100#2P1000", // T ends the group
            b"#1P1500T10T10",
            b"#1PO101",
            b"#1PO",
            b"#0PO10#1PO20",
            b"#0PO10#1P1500",
            b"#0PO10T100",
            b"T100",
            b"HELLO",
            b"QP",
            b"QP +3",
            b"QP 32",
            b"Q Q",
            b"VER 1",
            b"STOP",
            b"STOP -1",
            b"#1P99999999999999999999",
            b"#1P1500\x00",
            b"\xff",
        ] {
            assert_eq!(parse_line(bad), None, "{}", String::from_utf8_lossy(bad));
        }
    }

    #[test]
    fn commands_split_across_reads_are_assembled() {
        let mut r = LineReader::default();
        let whole = b"#0P1500S100#1P900T250\rQP 0 1\r";
        let mut got = Vec::new();
        for chunk in whole.chunks(1) {
            got.extend(r.read(chunk));
        }
        assert_eq!(
            got,
            vec![
                Command::GroupMove {
                    moves: vec![mv(0, 1500, Some(100)), mv(1, 900, None)],
                    time_ms: Some(250),
                },
                Command::QueryPulse {
                    channels: vec![0, 1]
                },
            ]
        );
        // Nothing happens until the CR.
        assert!(r.read(b"#0P15").is_empty());
        assert!(r.read(b"00 T1").is_empty());
        assert_eq!(
            r.read(b"0\rVER"),
            vec![Command::GroupMove {
                moves: vec![mv(0, 1500, None)],
                time_ms: Some(10),
            }]
        );
        assert_eq!(r.read(b"\r"), vec![Command::Version]);
        assert_eq!((r.malformed, r.cancelled), (0, 0));
    }

    #[test]
    fn garbage_is_skipped_and_counted_and_esc_cancels() {
        let mut r = LineReader::default();
        let mut stream = b"\x00\xffjunk\r#0P1500\rVER\r#1P1000".to_vec();
        stream.push(ESC);
        stream.extend_from_slice(b"\r#40P1500\rQ\r\r \n\r");
        let got = r.read(&stream);
        assert_eq!(
            got,
            vec![
                Command::GroupMove {
                    moves: vec![mv(0, 1500, None)],
                    time_ms: None
                },
                Command::Version,
                Command::QueryMovement,
            ]
        );
        // "junk" and "#40…" are counted; the cancelled move is not run;
        // empty and blank lines are nothing at all.
        assert_eq!(r.malformed, 2);
        assert_eq!(r.cancelled, 1);
        // ESC in the middle of a line drops only what came before it.
        let mut line = b"#0P1".to_vec();
        line.push(ESC);
        line.extend_from_slice(b"Q\r");
        assert_eq!(r.read(&line), vec![Command::QueryMovement]);
        assert_eq!((r.malformed, r.cancelled), (2, 2));
    }

    #[test]
    fn a_line_too_long_is_skipped_without_growing_the_buffer() {
        let mut r = LineReader::default();
        r.read(&vec![b'1'; 100_000]);
        assert!(r.line.len() <= LINE_LIMIT);
        assert!(r.read(b"\r").is_empty());
        assert_eq!(r.malformed, 1);
        // A valid command hidden behind the limit is not taken.
        let mut long = b"#0P1500".to_vec();
        long.extend(vec![b' '; LINE_LIMIT]);
        long.extend_from_slice(b"#1P2000\r");
        assert!(r.read(&long).is_empty());
        assert_eq!(r.malformed, 2);
        // A line exactly at the limit is still read; the next line is fresh.
        let mut at_limit = vec![b' '; LINE_LIMIT - 1];
        at_limit.push(b'Q');
        at_limit.push(CR);
        at_limit.extend_from_slice(b"VER\r");
        assert_eq!(
            r.read(&at_limit),
            vec![Command::QueryMovement, Command::Version]
        );
        assert_eq!(r.malformed, 2);
    }
    #[test]
    fn the_daemons_encoding_is_read_as_it_means() {
        // A cross-check, not a borrowing: the daemon's encoder against this
        // reader, written separately.
        use aeromanip::ssc32 as d;
        let dm = |channel, pulse_us, speed| d::ServoMove {
            channel,
            pulse_us,
            speed,
        };
        let cases = [
            (
                d::Command::Move {
                    moves: vec![dm(0, 1500, None), dm(1, 1200, Some(900)), dm(2, 0, None)],
                    time_ms: Some(20),
                },
                Command::GroupMove {
                    moves: vec![mv(0, 1500, None), mv(1, 1200, Some(900)), mv(2, 0, None)],
                    time_ms: Some(20),
                },
            ),
            (
                d::Command::Move {
                    moves: vec![dm(4, 2500, None)],
                    time_ms: None,
                },
                Command::GroupMove {
                    moves: vec![mv(4, 2500, None)],
                    time_ms: None,
                },
            ),
            (
                d::Command::Offset {
                    channel: 3,
                    offset_us: -100,
                },
                Command::Offset {
                    channel: 3,
                    offset_us: -100,
                },
            ),
            (
                d::Command::Stop { channel: 9 },
                Command::Stop { channel: 9 },
            ),
            (d::Command::QueryMoving, Command::QueryMovement),
            (
                d::Command::QueryPulse {
                    channels: vec![0, 1, 2],
                },
                Command::QueryPulse {
                    channels: vec![0, 1, 2],
                },
            ),
            (d::Command::Version, Command::Version),
        ];
        let mut r = LineReader::default();
        for (sent, meant) in cases {
            let bytes = d::encode(&sent);
            assert_eq!(
                r.read(&bytes),
                vec![meant],
                "{}",
                String::from_utf8_lossy(&bytes)
            );
        }
        assert_eq!(r.malformed, 0);
    }
}
