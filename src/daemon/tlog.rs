//! Flight logs: every frame a link carries, both ways, as a .tlog (each
//! record an 8-byte big-endian Unix time in µs, then the frame as sent,
//! signature removed). pymavlink, MAVExplorer and QGC read them. A file is
//! rotated to the next index when it reaches the size limit; a new run
//! starts after the files an earlier one left. A companion's storage is
//! small and runs share one log directory, so a link's older files are
//! deleted, oldest first, to keep its logs under a total (mavlink-router's
//! MaxLogFiles idea, counted in bytes). The FCU's link carries its streams
//! at control rate (8 MB/min idle at 1 kHz, more in flight): its log may
//! keep each stream (message id of a system and component, each way) at a
//! lower rate (`tlog_fcu_max_hz`); commands, acknowledgements, texts and
//! parameters are always kept.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Never thinned: PARAM_VALUE, PARAM_SET, MISSION_ACK, COMMAND_INT,
/// COMMAND_LONG, COMMAND_ACK, STATUSTEXT.
const ALWAYS_KEPT: [u32; 7] = [22, 23, 47, 75, 76, 77, 253];

pub struct Tlog {
    dir: PathBuf,
    stem: String,
    index: u32,
    out: BufWriter<File>,
    size: u64,
    max: u64,
    /// Total bytes this link's files may take, the open one counted full;
    /// 0 keeps everything.
    keep: u64,
    pub records: u64,
    /// Per (outgoing, system, component, message id): at most this often.
    gate: aeromanip::mav::rate_gate::RateGate<(bool, u8, u8, u32)>,
    /// Frames left out by the gate.
    pub decimated: u64,
}

impl Tlog {
    pub fn path_of(dir: &Path, stem: &str, index: u32) -> PathBuf {
        dir.join(format!("{stem}-{index:03}.tlog"))
    }

    /// A new log after any left by earlier runs in `dir` (never
    /// overwritten); older files of this link beyond `keep_bytes` in all
    /// are deleted first.
    pub fn create(
        dir: &Path,
        stem: &str,
        max_bytes: u64,
        keep_bytes: u64,
    ) -> std::io::Result<Tlog> {
        std::fs::create_dir_all(dir)?;
        let index = Self::existing(dir, stem)?
            .last()
            .map_or(0, |&(n, _, _)| n + 1);
        let path = Self::path_of(dir, stem, index);
        let t = Tlog {
            dir: dir.to_path_buf(),
            stem: stem.to_string(),
            index,
            out: BufWriter::with_capacity(64 * 1024, File::create(path)?),
            size: 0,
            max: max_bytes.max(1024),
            keep: keep_bytes,
            records: 0,
            gate: aeromanip::mav::rate_gate::RateGate::new(0.0),
            decimated: 0,
        };
        t.prune();
        Ok(t)
    }

    /// This link's files in `dir`: (index, path, bytes), by index.
    fn existing(dir: &Path, stem: &str) -> std::io::Result<Vec<(u32, PathBuf, u64)>> {
        let prefix = format!("{stem}-");
        let mut found = Vec::new();
        for e in std::fs::read_dir(dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(n) = name
                .strip_prefix(&prefix)
                .and_then(|r| r.strip_suffix(".tlog"))
                .and_then(|n| n.parse::<u32>().ok())
            {
                found.push((n, e.path(), e.metadata()?.len()));
            }
        }
        found.sort_unstable_by_key(|&(n, _, _)| n);
        Ok(found)
    }

    /// Deletes this link's oldest closed files until they and the open one,
    /// counted at its full size, fit in `keep`. Best effort: a file that
    /// cannot be listed or deleted is reported and recording goes on.
    fn prune(&self) {
        if self.keep == 0 {
            return;
        }
        let old: Vec<_> = match Self::existing(&self.dir, &self.stem) {
            Ok(found) => found
                .into_iter()
                .filter(|&(n, _, _)| n < self.index)
                .collect(),
            Err(e) => {
                tracing::warn!(dir = %self.dir.display(), error = %e, "tlog directory not listed; old logs not deleted");
                return;
            }
        };
        let mut total: u64 = self.max + old.iter().map(|&(_, _, b)| b).sum::<u64>();
        for (_, path, bytes) in old {
            if total <= self.keep {
                break;
            }
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    total -= bytes;
                    tracing::info!(file = %path.display(), bytes, keep = self.keep, "tlog deleted to keep the link's logs under the limit");
                }
                Err(e) => {
                    tracing::warn!(file = %path.display(), error = %e, "old tlog not deleted")
                }
            }
        }
    }

    /// Keep each message id, each way, at most `max_hz` times a second (0: all).
    pub fn decimated_to(mut self, max_hz: f64) -> Self {
        self.gate = aeromanip::mav::rate_gate::RateGate::new(max_hz);
        self
    }

    /// One frame, through the decimation gate; `now` is the daemon's
    /// monotonic clock (s), so a step of the wall clock thins nothing.
    pub fn write_frame(
        &mut self,
        unix_us: u64,
        now: f64,
        f: &aeromanip::mav::frame::RawFrame,
        outgoing: bool,
    ) -> std::io::Result<()> {
        let id = f.message_id();
        let key = (outgoing, f.system_id(), f.component_id(), id);
        if !ALWAYS_KEPT.contains(&id) && !self.gate.pass(key, now) {
            self.decimated += 1;
            return Ok(());
        }
        self.write(unix_us, &f.bytes)
    }

    pub fn path(&self) -> PathBuf {
        Self::path_of(&self.dir, &self.stem, self.index)
    }

    pub fn write(&mut self, unix_us: u64, frame: &[u8]) -> std::io::Result<()> {
        let n = 8 + frame.len() as u64;
        if self.size + n > self.max {
            self.out.flush()?;
            self.index += 1;
            self.out = BufWriter::with_capacity(64 * 1024, File::create(self.path())?);
            self.size = 0;
            tracing::info!(file = %self.path().display(), "tlog rotated");
            self.prune();
        }
        self.out.write_all(&unix_us.to_be_bytes())?;
        self.out.write_all(frame)?;
        self.size += n;
        self.records += 1;
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aeromanip::mav::dialect::MavSeverity;
    use aeromanip::mav::frame::{encode_frame, FrameSplitter};
    use aeromanip::mav::{status_text, MavHeader};

    #[test]
    fn the_fcu_log_keeps_each_id_each_way_at_its_rate() {
        let dir = tempfile::tempdir().unwrap();
        let frame = |text: &str| {
            encode_frame(
                MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: 0,
                },
                &status_text(MavSeverity::MAV_SEVERITY_INFO, text),
            )
        };
        let hb = encode_frame(
            MavHeader::default(),
            &aeromanip::mav::MavMessage::HEARTBEAT(Default::default()),
        );
        let mut t = Tlog::create(dir.path(), "fcu", 1 << 20, 0)
            .unwrap()
            .decimated_to(50.0);
        let t0 = 1_700_000_000_000_000u64;
        let s = |i: u64| i as f64 * 1e-3;
        // One second at 1 kHz of a heartbeat stream in and out, and a text
        // every 0.1 s (texts, commands, acks, parameters are always kept).
        for i in 0..1000 {
            t.write_frame(t0 + i * 1000, s(i), &hb, false).unwrap();
            t.write_frame(t0 + i * 1000, s(i), &hb, true).unwrap();
            if i % 100 == 0 {
                t.write_frame(t0 + i * 1000, s(i), &frame("kept"), false)
                    .unwrap();
            }
        }
        assert_eq!(t.records, 50 + 50 + 10);
        assert_eq!(t.decimated, 2 * 950);
    }

    #[test]
    fn records_read_back_and_files_rotate_at_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let f = encode_frame(
            MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: 0,
            },
            &status_text(MavSeverity::MAV_SEVERITY_INFO, "logged"),
        );
        let per = 8 + f.bytes.len() as u64;
        let mut t = Tlog::create(dir.path(), "gcs0", 1024, 0).unwrap();
        let n = 2 * (1024 / per) + 3;
        for i in 0..n {
            t.write(1_700_000_000_000_000 + i, &f.bytes).unwrap();
        }
        t.flush().unwrap();
        let mut total = 0;
        for idx in 0..3 {
            let b = std::fs::read(Tlog::path_of(dir.path(), "gcs0", idx)).unwrap();
            assert!(b.len() as u64 <= 1024);
            assert_eq!(b.len() as u64 % per, 0);
            for rec in b.chunks(per as usize) {
                let us = u64::from_be_bytes(rec[..8].try_into().unwrap());
                assert!(us >= 1_700_000_000_000_000);
                let got = FrameSplitter::default().push_datagram(&rec[8..]);
                assert_eq!(got, vec![f.clone()]);
                total += 1;
            }
        }
        assert_eq!(total, n);
        // A second run's log starts after the first run's files.
        let t2 = Tlog::create(dir.path(), "gcs0", 1024, 0).unwrap();
        assert_eq!(t2.path(), Tlog::path_of(dir.path(), "gcs0", 3));
        assert!(Tlog::path_of(dir.path(), "gcs0", 0).exists());
    }

    fn frame() -> Vec<u8> {
        let h = MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        };
        encode_frame(h, &status_text(MavSeverity::MAV_SEVERITY_INFO, "kept")).bytes
    }

    fn indices(dir: &Path, stem: &str) -> Vec<u32> {
        Tlog::existing(dir, stem)
            .unwrap()
            .into_iter()
            .map(|(n, _, _)| n)
            .collect()
    }

    #[test]
    fn a_links_old_files_are_deleted_oldest_first_to_keep_the_total() {
        let dir = tempfile::tempdir().unwrap();
        let f = frame();
        // Room for three files of 1 kB: the open one and the two newest.
        let mut t = Tlog::create(dir.path(), "fcu", 1024, 3 * 1024).unwrap();
        let per = 8 + f.len() as u64;
        for i in 0..(6 * (1024 / per)) {
            t.write(i, &f).unwrap();
        }
        t.flush().unwrap();
        assert_eq!(t.index, 5);
        assert_eq!(indices(dir.path(), "fcu"), vec![3, 4, 5]);
        // Another link's files in the same directory are not this link's.
        std::fs::write(dir.path().join("gcs0-000.tlog"), vec![0u8; 4096]).unwrap();
        // A new run: the open file counted full, two old ones fit.
        let t2 = Tlog::create(dir.path(), "fcu", 1024, 3 * 1024).unwrap();
        assert_eq!(t2.path(), Tlog::path_of(dir.path(), "fcu", 6));
        assert_eq!(indices(dir.path(), "fcu"), vec![4, 5, 6]);
        assert_eq!(indices(dir.path(), "gcs0"), vec![0]);
        // Limit 0 keeps everything.
        let t3 = Tlog::create(dir.path(), "fcu", 1024, 0).unwrap();
        assert_eq!(t3.index, 7);
        assert_eq!(indices(dir.path(), "fcu"), vec![4, 5, 6, 7]);
    }
}
