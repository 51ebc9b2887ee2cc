use super::*;
use std::collections::BTreeMap;

/// Files in memory: `/logs` read-only, `/trajectories` writable.
#[derive(Default)]
struct MemFs {
    files: BTreeMap<String, Vec<u8>>,
}

impl FileSystem for MemFs {
    type File = String;
    fn list(&mut self, dir: &str) -> Result<Vec<Entry>, Nak> {
        let dir = dir.trim_end_matches('/');
        if dir.is_empty() {
            return Ok(vec![
                Entry::Dir {
                    name: "logs".into(),
                },
                Entry::Dir {
                    name: "trajectories".into(),
                },
            ]);
        }
        let prefix = format!("{dir}/");
        let v: Vec<Entry> = self
            .files
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix(&prefix).map(|n| Entry::File {
                    name: n.into(),
                    size: v.len() as u64,
                })
            })
            .collect();
        if v.is_empty() && dir != "/trajectories" {
            return Err(Nak::FileNotFound);
        }
        Ok(v)
    }
    fn open_read(&mut self, path: &str) -> Result<(String, u64), Nak> {
        let f = self.files.get(path).ok_or(Nak::FileNotFound)?;
        Ok((path.into(), f.len() as u64))
    }
    fn open_write(&mut self, path: &str, truncate: bool) -> Result<String, Nak> {
        if !path.starts_with("/trajectories/") || path.contains("..") {
            return Err(Nak::FileProtected);
        }
        let f = self.files.entry(path.into()).or_default();
        if truncate {
            f.clear();
        }
        Ok(path.into())
    }
    fn read(&mut self, f: &mut String, offset: u64, len: usize) -> Result<Vec<u8>, Nak> {
        let data = &self.files[f.as_str()];
        let start = (offset as usize).min(data.len());
        Ok(data[start..(start + len).min(data.len())].to_vec())
    }
    fn write(&mut self, f: &mut String, offset: u64, bytes: &[u8]) -> Result<(), Nak> {
        let data = self.files.get_mut(f.as_str()).ok_or(Nak::Fail)?;
        let end = offset as usize + bytes.len();
        if data.len() < end {
            data.resize(end, 0);
        }
        data[offset as usize..end].copy_from_slice(bytes);
        Ok(())
    }
    fn remove(&mut self, path: &str) -> Result<(), Nak> {
        if !path.starts_with("/trajectories/") {
            return Err(Nak::FileProtected);
        }
        self.files.remove(path).map(|_| ()).ok_or(Nak::FileNotFound)
    }
}

const GCS: (u8, u8) = (255, 190);

fn req(seq: u16, op: u8, session: u8, offset: u32, data: &[u8]) -> Packet {
    Packet {
        seq,
        session,
        opcode: op,
        offset,
        data: data.to_vec(),
        ..Default::default()
    }
}

fn server() -> Server<MemFs> {
    let mut fs = MemFs::default();
    let log: Vec<u8> = (0..1000u32).map(|i| (i % 251) as u8).collect();
    fs.files.insert("/logs/fcu-000.tlog".into(), log);
    Server::new(fs)
}

fn nak_of(p: &[Packet]) -> Option<u8> {
    match p {
        [p] if p.opcode == opcode::NAK => Some(p.data[0]),
        _ => None,
    }
}

#[test]
fn a_payload_round_trips_and_a_lying_size_is_clipped() {
    let p = req(513, opcode::WRITE_FILE, 2, 70_000, b"hello");
    let back = Packet::parse(&p.to_payload());
    assert_eq!(back, p);
    let mut raw = p.to_payload();
    raw[4] = 255;
    assert_eq!(Packet::parse(&raw).data.len(), DATA_MAX);
}

#[test]
fn a_file_is_listed_opened_and_read_to_the_end_then_eof() {
    let mut s = server();
    let l = s.handle(GCS, &req(0, opcode::LIST_DIRECTORY, 0, 0, b"/logs"), true);
    assert_eq!(l[0].opcode, opcode::ACK);
    assert_eq!(l[0].data, b"Ffcu-000.tlog\t1000\0");
    assert_eq!(l[0].seq, 1);
    // Past the last entry: EOF.
    let end = s.handle(GCS, &req(2, opcode::LIST_DIRECTORY, 0, 1, b"/logs"), true);
    assert_eq!(nak_of(&end), Some(Nak::Eof as u8));
    let o = s.handle(
        GCS,
        &req(4, opcode::OPEN_FILE_RO, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    assert_eq!(
        (o[0].opcode, o[0].data.clone()),
        (opcode::ACK, 1000u32.to_le_bytes().to_vec())
    );
    let session = o[0].session;
    let mut got = Vec::new();
    let mut seq = 6;
    loop {
        let r = s.handle(
            GCS,
            &req(seq, opcode::READ_FILE, session, got.len() as u32, &[0; 200]),
            true,
        );
        seq += 2;
        if nak_of(&r) == Some(Nak::Eof as u8) {
            break;
        }
        assert!(r[0].data.len() <= 200);
        got.extend_from_slice(&r[0].data);
    }
    assert_eq!(got, s.fs.files["/logs/fcu-000.tlog"]);
    // The CRC the client checks against.
    let c = s.handle(
        GCS,
        &req(seq, opcode::CALC_FILE_CRC32, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    assert_eq!(c[0].data, crc32(0, &got).to_le_bytes());
    assert_eq!(crc32(0, b"123456789"), 0xCBF4_3926);
}

#[test]
fn a_burst_reads_the_whole_file_and_marks_its_end() {
    let mut s = server();
    let o = s.handle(
        GCS,
        &req(0, opcode::OPEN_FILE_RO, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    let b = s.handle(
        GCS,
        &req(2, opcode::BURST_READ_FILE, o[0].session, 0, &[]),
        true,
    );
    let data: Vec<u8> = b.iter().flat_map(|p| p.data.clone()).collect();
    assert_eq!(data, s.fs.files["/logs/fcu-000.tlog"]);
    assert!(b.last().unwrap().burst_complete && b.iter().rev().skip(1).all(|p| !p.burst_complete));
    assert_eq!(b[1].offset, DATA_MAX as u32);
}

#[test]
fn an_upload_writes_where_allowed_and_a_retry_is_not_done_twice() {
    let mut s = server();
    let c = s.handle(
        GCS,
        &req(0, opcode::CREATE_FILE, 0, 0, b"/trajectories/new.toml"),
        true,
    );
    assert_eq!(c[0].opcode, opcode::ACK);
    let w = req(2, opcode::WRITE_FILE, c[0].session, 0, b"duration = 5.0\n");
    assert_eq!(s.handle(GCS, &w, true)[0].opcode, opcode::ACK);
    // The same request again (its ACK was lost): the same answer, once written.
    assert_eq!(s.handle(GCS, &w, true)[0].seq, 3);
    assert_eq!(s.fs.files["/trajectories/new.toml"], b"duration = 5.0\n");
    let t = s.handle(
        GCS,
        &req(4, opcode::TERMINATE_SESSION, c[0].session, 0, &[]),
        true,
    );
    assert_eq!(t[0].opcode, opcode::ACK);
    // Nothing is written outside the writable directory, nor by a read-only peer.
    let bad = s.handle(GCS, &req(6, opcode::CREATE_FILE, 0, 0, b"/logs/evil"), true);
    assert_eq!(nak_of(&bad), Some(Nak::FileProtected as u8));
    // An untrusted (watch-only) peer: refused everything, at once.
    for (seq, op, path) in [
        (8, opcode::CREATE_FILE, &b"/trajectories/x.toml"[..]),
        (30, opcode::OPEN_FILE_RO, b"/logs/fcu-000.tlog"),
        (32, opcode::LIST_DIRECTORY, b"/"),
    ] {
        let ro = s.handle(GCS, &req(seq, op, 0, 0, path), false);
        assert_eq!(nak_of(&ro), Some(Nak::FileProtected as u8));
    }
    let rm = s.handle(
        GCS,
        &req(10, opcode::REMOVE_FILE, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    assert_eq!(nak_of(&rm), Some(Nak::FileProtected as u8));
}

#[test]
fn unknown_files_sessions_and_opcodes_are_refused_by_name() {
    let mut s = server();
    // What QGroundControl and MAVProxy ask first: answered at once.
    let p = s.handle(
        GCS,
        &req(0, opcode::OPEN_FILE_RO, 0, 0, b"@PARAM/param.pck"),
        true,
    );
    assert_eq!(nak_of(&p), Some(Nak::FileNotFound as u8));
    let r = s.handle(GCS, &req(2, opcode::READ_FILE, 3, 0, &[]), true);
    assert_eq!(nak_of(&r), Some(Nak::InvalidSession as u8));
    let u = s.handle(GCS, &req(4, 77, 0, 0, &[]), true);
    assert_eq!(nak_of(&u), Some(Nak::UnknownCommand as u8));
    // Sessions run out, and a reset frees them.
    for i in 0..MAX_SESSIONS as u16 {
        let o = s.handle(
            GCS,
            &req(6 + 2 * i, opcode::OPEN_FILE_RO, 0, 0, b"/logs/fcu-000.tlog"),
            true,
        );
        assert_eq!(o[0].opcode, opcode::ACK);
    }
    let full = s.handle(
        GCS,
        &req(20, opcode::OPEN_FILE_RO, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    assert_eq!(nak_of(&full), Some(Nak::NoSessionsAvailable as u8));
    s.handle(GCS, &req(22, opcode::RESET_SESSIONS, 0, 0, &[]), true);
    let again = s.handle(
        GCS,
        &req(24, opcode::OPEN_FILE_RO, 0, 0, b"/logs/fcu-000.tlog"),
        true,
    );
    assert_eq!(again[0].opcode, opcode::ACK);
}
