//! MAVLink FTP (FILE_TRANSFER_PROTOCOL's payload, mavlink.io/en/services/ftp.html):
//! the packet codec, and a server over a [`FileSystem`] the caller supplies
//! (the daemon's maps a few directories; the tests' is in memory). Pure:
//! no files, no clock.
//!
//! Why the companion serves it: MAVProxy and QGroundControl try FTP first
//! (the parameter file `@PARAM/param.pck`) and wait ~11 s for an answer
//! before falling back to the parameter protocol; a prompt NAK ends that.
//! And it is how a ground station fetches the flight logs and the
//! parameter file, and puts trajectory files, over the MAVLink link alone.

/// Data bytes in one packet (251 − the 12-byte header).
pub const DATA_MAX: usize = 239;
/// Open files at once.
pub const MAX_SESSIONS: usize = 4;
/// Packets one BurstReadFile request answers at most (the client asks
/// again from where the burst ended).
pub const BURST_MAX: usize = 64;

pub mod opcode {
    pub const NONE: u8 = 0;
    pub const TERMINATE_SESSION: u8 = 1;
    pub const RESET_SESSIONS: u8 = 2;
    pub const LIST_DIRECTORY: u8 = 3;
    pub const OPEN_FILE_RO: u8 = 4;
    pub const READ_FILE: u8 = 5;
    pub const CREATE_FILE: u8 = 6;
    pub const WRITE_FILE: u8 = 7;
    pub const REMOVE_FILE: u8 = 8;
    pub const CREATE_DIRECTORY: u8 = 9;
    pub const REMOVE_DIRECTORY: u8 = 10;
    pub const OPEN_FILE_WO: u8 = 11;
    pub const TRUNCATE_FILE: u8 = 12;
    pub const RENAME: u8 = 13;
    pub const CALC_FILE_CRC32: u8 = 14;
    pub const BURST_READ_FILE: u8 = 15;
    pub const ACK: u8 = 128;
    pub const NAK: u8 = 129;
}

/// A NAK's reason (its data[0]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Nak {
    Fail = 1,
    /// data[1] is the errno.
    FailErrno = 2,
    InvalidDataSize = 3,
    InvalidSession = 4,
    NoSessionsAvailable = 5,
    Eof = 6,
    UnknownCommand = 7,
    FileExists = 8,
    FileProtected = 9,
    FileNotFound = 10,
}

/// One FTP packet: the payload's 12-byte header and its data.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Packet {
    pub seq: u16,
    pub session: u8,
    pub opcode: u8,
    pub req_opcode: u8,
    pub burst_complete: bool,
    pub offset: u32,
    pub data: Vec<u8>,
}

impl Packet {
    /// The packet in a payload; the size byte bounds the data (a size past
    /// the payload is clipped, never read beyond it).
    pub fn parse(p: &[u8; 251]) -> Packet {
        let size = usize::from(p[4]).min(DATA_MAX);
        Packet {
            seq: u16::from_le_bytes([p[0], p[1]]),
            session: p[2],
            opcode: p[3],
            req_opcode: p[5],
            burst_complete: p[6] != 0,
            offset: u32::from_le_bytes([p[8], p[9], p[10], p[11]]),
            data: p[12..12 + size].to_vec(),
        }
    }

    pub fn to_payload(&self) -> [u8; 251] {
        let mut p = [0u8; 251];
        let n = self.data.len().min(DATA_MAX);
        p[0..2].copy_from_slice(&self.seq.to_le_bytes());
        p[2] = self.session;
        p[3] = self.opcode;
        p[4] = n as u8;
        p[5] = self.req_opcode;
        p[6] = u8::from(self.burst_complete);
        p[8..12].copy_from_slice(&self.offset.to_le_bytes());
        p[12..12 + n].copy_from_slice(&self.data[..n]);
        p
    }

    /// The data as a path (up to its first NUL).
    pub fn path(&self) -> String {
        let end = self
            .data
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(self.data.len());
        String::from_utf8_lossy(&self.data[..end]).into_owned()
    }
}

/// An entry of a directory listing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Entry {
    File { name: String, size: u64 },
    Dir { name: String },
}

/// What the server needs of the files behind it. Paths are the client's,
/// `/`-separated; the implementation confines them to what it serves.
pub trait FileSystem {
    type File;
    fn list(&mut self, dir: &str) -> Result<Vec<Entry>, Nak>;
    fn open_read(&mut self, path: &str) -> Result<(Self::File, u64), Nak>;
    /// Create (or, with `truncate`, empty) a file to write; FileProtected
    /// where nothing may be written.
    fn open_write(&mut self, path: &str, truncate: bool) -> Result<Self::File, Nak>;
    fn read(&mut self, f: &mut Self::File, offset: u64, len: usize) -> Result<Vec<u8>, Nak>;
    fn write(&mut self, f: &mut Self::File, offset: u64, data: &[u8]) -> Result<(), Nak>;
    fn remove(&mut self, path: &str) -> Result<(), Nak>;
}

struct Session<F> {
    file: F,
    writable: bool,
}

/// The FTP server of one component: sessions, and the last answer per
/// client so that a retried request (same seq) gets the same answer and
/// is not done twice.
pub struct Server<Fs: FileSystem> {
    pub fs: Fs,
    sessions: Vec<Option<Session<Fs::File>>>,
    /// The last request and its answers: a retry is the same request
    /// again (a restarted client reusing the number asks something else).
    last: Option<((u8, u8), Packet, Vec<Packet>)>,
}

/// CRC-32 (IEEE 802.3, as PX4's CalcFileCRC32).
pub fn crc32(crc: u32, data: &[u8]) -> u32 {
    let mut c = !crc;
    for b in data {
        c ^= u32::from(*b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

impl<Fs: FileSystem> Server<Fs> {
    pub fn new(fs: Fs) -> Self {
        Server {
            fs,
            sessions: (0..MAX_SESSIONS).map(|_| None).collect(),
            last: None,
        }
    }

    /// The answers to one request from `client`; `trusted` is the
    /// ground-station policy's word for this client (docs/security.md): an
    /// untrusted peer (an unsigned one on a network endpoint, which only
    /// watches) is refused everything, reads included: the logs are the
    /// vehicle's history. The refusal is immediate, so a ground station
    /// still falls back to the parameter protocol at once.
    pub fn handle(&mut self, client: (u8, u8), req: &Packet, trusted: bool) -> Vec<Packet> {
        if let Some((c, last, answers)) = &self.last {
            if *c == client && last == req && req.opcode != opcode::BURST_READ_FILE {
                return answers.clone();
            }
        }
        let answers = match self.serve(req, trusted) {
            Ok(a) => a,
            Err(n) => vec![nak(req, n)],
        };
        self.last = Some((client, req.clone(), answers.clone()));
        answers
    }

    fn serve(&mut self, req: &Packet, trusted: bool) -> Result<Vec<Packet>, Nak> {
        use opcode::*;
        if !trusted {
            return Err(Nak::FileProtected);
        }
        Ok(vec![match req.opcode {
            NONE => ack(req, 0, vec![]),
            TERMINATE_SESSION => {
                let s = self.sessions.get_mut(usize::from(req.session));
                match s {
                    Some(s @ Some(_)) => *s = None,
                    _ => return Err(Nak::InvalidSession),
                }
                ack(req, req.session, vec![])
            }
            RESET_SESSIONS => {
                self.sessions.iter_mut().for_each(|s| *s = None);
                ack(req, 0, vec![])
            }
            LIST_DIRECTORY => self.list(req)?,
            OPEN_FILE_RO => {
                let (file, size) = self.fs.open_read(&req.path())?;
                let id = self.open(file, false)?;
                let size = u32::try_from(size).map_err(|_| Nak::Fail)?;
                ack(req, id, size.to_le_bytes().to_vec())
            }
            CREATE_FILE | OPEN_FILE_WO => {
                let file = self.fs.open_write(&req.path(), req.opcode == CREATE_FILE)?;
                let id = self.open(file, true)?;
                ack(req, id, vec![])
            }
            READ_FILE => {
                let data = self.read(req, req.offset, usize::from(req.data_len_asked()))?;
                let mut a = ack(req, req.session, data);
                a.offset = req.offset;
                a
            }
            BURST_READ_FILE => return self.burst(req),
            WRITE_FILE => {
                let s = session(&mut self.sessions, req.session)?;
                if !s.writable {
                    return Err(Nak::FileProtected);
                }
                self.fs
                    .write(&mut s.file, u64::from(req.offset), &req.data)?;
                let mut a = ack(req, req.session, vec![]);
                a.offset = req.offset;
                a
            }
            REMOVE_FILE => {
                self.fs.remove(&req.path())?;
                ack(req, 0, vec![])
            }
            CALC_FILE_CRC32 => {
                let (mut file, size) = self.fs.open_read(&req.path())?;
                let mut crc = 0;
                let mut at = 0u64;
                while at < size {
                    let chunk = self.fs.read(&mut file, at, 4096)?;
                    if chunk.is_empty() {
                        break;
                    }
                    crc = crc32(crc, &chunk);
                    at += chunk.len() as u64;
                }
                ack(req, 0, crc.to_le_bytes().to_vec())
            }
            _ => return Err(Nak::UnknownCommand),
        }])
    }

    fn open(&mut self, file: Fs::File, writable: bool) -> Result<u8, Nak> {
        let free = self.sessions.iter().position(Option::is_none);
        let i = free.ok_or(Nak::NoSessionsAvailable)?;
        self.sessions[i] = Some(Session { file, writable });
        Ok(i as u8)
    }

    fn read(&mut self, req: &Packet, offset: u32, len: usize) -> Result<Vec<u8>, Nak> {
        let s = session(&mut self.sessions, req.session)?;
        let data = self
            .fs
            .read(&mut s.file, u64::from(offset), len.min(DATA_MAX))?;
        if data.is_empty() {
            return Err(Nak::Eof);
        }
        Ok(data)
    }

    fn burst(&mut self, req: &Packet) -> Result<Vec<Packet>, Nak> {
        let mut out = Vec::new();
        let mut offset = req.offset;
        for _ in 0..BURST_MAX {
            match self.read(req, offset, DATA_MAX) {
                Ok(data) => {
                    let n = data.len() as u32;
                    let mut a = ack(req, req.session, data);
                    a.offset = offset;
                    out.push(a);
                    offset += n;
                }
                Err(Nak::Eof) if !out.is_empty() => break,
                Err(e) => return Err(e),
            }
        }
        if let Some(last) = out.last_mut() {
            last.burst_complete = true;
        }
        Ok(out)
    }

    fn list(&mut self, req: &Packet) -> Result<Packet, Nak> {
        let entries = self.fs.list(&req.path())?;
        let mut data = Vec::new();
        let mut listed = 0;
        for e in entries.iter().skip(req.offset as usize) {
            let text = match e {
                Entry::File { name, size } => format!("F{name}\t{size}"),
                Entry::Dir { name } => format!("D{name}"),
            };
            if data.len() + text.len() + 1 > DATA_MAX {
                break;
            }
            data.extend_from_slice(text.as_bytes());
            data.push(0);
            listed += 1;
        }
        if listed == 0 {
            return Err(Nak::Eof);
        }
        let mut a = ack(req, 0, data);
        a.offset = req.offset;
        Ok(a)
    }
}

impl Packet {
    /// A ReadFile's size: the bytes asked for (0 means as many as fit).
    fn data_len_asked(&self) -> u8 {
        match self.data.len() {
            0 => DATA_MAX as u8,
            n => n as u8,
        }
    }
}

fn session<F>(sessions: &mut [Option<Session<F>>], id: u8) -> Result<&mut Session<F>, Nak> {
    sessions
        .get_mut(usize::from(id))
        .and_then(Option::as_mut)
        .ok_or(Nak::InvalidSession)
}

fn ack(req: &Packet, session: u8, data: Vec<u8>) -> Packet {
    Packet {
        seq: req.seq.wrapping_add(1),
        session,
        opcode: opcode::ACK,
        req_opcode: req.opcode,
        burst_complete: false,
        offset: 0,
        data,
    }
}

fn nak(req: &Packet, why: Nak) -> Packet {
    Packet {
        seq: req.seq.wrapping_add(1),
        session: req.session,
        opcode: opcode::NAK,
        req_opcode: req.opcode,
        burst_complete: false,
        offset: req.offset,
        data: vec![why as u8],
    }
}

#[cfg(test)]
mod tests;
