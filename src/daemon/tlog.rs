//! Flight logs: every frame a link carries, both ways, as a .tlog (each
//! record an 8-byte big-endian Unix time in µs, then the frame as sent,
//! signature removed). pymavlink, MAVExplorer and QGC read them. A file is
//! rotated to the next index when it reaches the size limit; a new run
//! starts after the files an earlier one left.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub struct Tlog {
    dir: PathBuf,
    stem: String,
    index: u32,
    out: BufWriter<File>,
    size: u64,
    max: u64,
    pub records: u64,
}

impl Tlog {
    pub fn path_of(dir: &Path, stem: &str, index: u32) -> PathBuf {
        dir.join(format!("{stem}-{index:03}.tlog"))
    }

    /// A new log after any left by earlier runs in `dir` (never overwritten).
    pub fn create(dir: &Path, stem: &str, max_bytes: u64) -> std::io::Result<Tlog> {
        std::fs::create_dir_all(dir)?;
        let prefix = format!("{stem}-");
        let mut index = 0;
        for e in std::fs::read_dir(dir)? {
            let name = e?.file_name().to_string_lossy().into_owned();
            if let Some(n) = name
                .strip_prefix(&prefix)
                .and_then(|r| r.strip_suffix(".tlog"))
                .and_then(|n| n.parse::<u32>().ok())
            {
                index = index.max(n + 1);
            }
        }
        let path = Self::path_of(dir, stem, index);
        Ok(Tlog {
            dir: dir.to_path_buf(),
            stem: stem.to_string(),
            index,
            out: BufWriter::with_capacity(64 * 1024, File::create(path)?),
            size: 0,
            max: max_bytes.max(1024),
            records: 0,
        })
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
    use aeromanip::mav::frame::{encode_frame, FrameSplitter};
    use aeromanip::mav::{status_text, MavHeader};
    use mavlink::dialects::common::MavSeverity;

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
        let mut t = Tlog::create(dir.path(), "gcs0", 1024).unwrap();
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
        let t2 = Tlog::create(dir.path(), "gcs0", 1024).unwrap();
        assert_eq!(t2.path(), Tlog::path_of(dir.path(), "gcs0", 3));
        assert!(Tlog::path_of(dir.path(), "gcs0", 0).exists());
    }
}
