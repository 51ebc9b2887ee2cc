//! Component 191's MAVLink FTP server on the disk: three directories,
//! nothing else. `/logs` (the tlogs and flight CSVs, read-only), `/params`
//! (the parameter file alone, read-only) and `/trajectories` (the state
//! directory's `trajectories/`, where a trusted ground station may put
//! trajectory files). Every path is confined: no `..`, no subdirectories
//! for writes, symlinks resolved and checked against their directory.
//! It runs on its own thread, so that file I/O never delays the control
//! loop (which shares a thread with the router when ticking on telemetry).

use aeromanip::mav::dialect::*;
use aeromanip::mav::ftp::{Entry, FileSystem, Nak, Packet, Server};
use aeromanip::mav::MavMessage;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use tokio::sync::mpsc;

/// An uploaded file may not grow past this (the disk is the vehicle's).
pub const UPLOAD_MAX: u64 = 1 << 20;

/// A FILE_TRANSFER_PROTOCOL for the companion.
#[derive(Debug)]
pub struct FtpRequest {
    pub payload: [u8; 251],
    pub from: (u8, u8),
    /// May write (the ground-station policy's word for the sender).
    pub trusted: bool,
}

#[derive(Debug, Clone)]
struct Mount {
    name: &'static str,
    root: PathBuf,
    writable: bool,
    /// The only file shown (the parameter file's directory holds others).
    only: Option<String>,
}

/// The directories served.
#[derive(Debug, Clone)]
pub struct Mounts {
    mounts: Vec<Mount>,
}

impl Mounts {
    pub fn new(log_dir: &Path, param_file: &Path, upload_dir: &Path) -> Self {
        let params_dir = param_file.parent().unwrap_or(Path::new(".")).to_path_buf();
        let only = param_file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned());
        Mounts {
            mounts: vec![
                Mount {
                    name: "logs",
                    root: log_dir.to_path_buf(),
                    writable: false,
                    only: None,
                },
                Mount {
                    name: "params",
                    root: params_dir,
                    writable: false,
                    only,
                },
                Mount {
                    name: "trajectories",
                    root: upload_dir.to_path_buf(),
                    writable: true,
                    only: None,
                },
            ],
        }
    }

    /// A client's path as (mount, the names under it); None for the root.
    /// Anything that could leave its directory is not found.
    fn resolve(&self, path: &str) -> Result<Option<(&Mount, Vec<String>)>, Nak> {
        let parts: Vec<&str> = path
            .split('/')
            .filter(|p| !p.is_empty() && *p != ".")
            .collect();
        if parts
            .iter()
            .any(|p| *p == ".." || p.contains('\\') || p.starts_with('@'))
        {
            return Err(Nak::FileNotFound);
        }
        let Some((first, rest)) = parts.split_first() else {
            return Ok(None);
        };
        let m = self
            .mounts
            .iter()
            .find(|m| m.name == *first)
            .ok_or(Nak::FileNotFound)?;
        if let (Some(only), Some(name)) = (&m.only, rest.first()) {
            if rest.len() > 1 || name != only {
                return Err(Nak::FileNotFound);
            }
        }
        Ok(Some((m, rest.iter().map(|s| s.to_string()).collect())))
    }

    /// The real path of a file, after symlinks, if it lies in its mount.
    fn existing(&self, path: &str) -> Result<(PathBuf, bool), Nak> {
        let (m, rest) = self.resolve(path)?.ok_or(Nak::FileNotFound)?;
        let p = rest.iter().fold(m.root.clone(), |p, n| p.join(n));
        let real = p.canonicalize().map_err(|_| Nak::FileNotFound)?;
        let root = m.root.canonicalize().map_err(|_| Nak::FileNotFound)?;
        if !real.starts_with(&root) {
            return Err(Nak::FileNotFound);
        }
        Ok((real, m.writable))
    }

    /// Where a file may be written: a plain name in a writable mount.
    fn writable(&self, path: &str) -> Result<PathBuf, Nak> {
        let (m, rest) = self.resolve(path)?.ok_or(Nak::FileProtected)?;
        if !m.writable || rest.len() != 1 {
            return Err(Nak::FileProtected);
        }
        std::fs::create_dir_all(&m.root).map_err(|_| Nak::Fail)?;
        let p = m.root.join(&rest[0]);
        // An existing symlink pointing out is not followed.
        if p.is_symlink() {
            return Err(Nak::FileProtected);
        }
        Ok(p)
    }
}

pub struct DiskFile {
    file: File,
    /// Writable files are bounded.
    writable: bool,
}

impl FileSystem for Mounts {
    type File = DiskFile;

    fn list(&mut self, dir: &str) -> Result<Vec<Entry>, Nak> {
        let Some((m, rest)) = self.resolve(dir)? else {
            return Ok(self
                .mounts
                .iter()
                .map(|m| Entry::Dir {
                    name: m.name.into(),
                })
                .collect());
        };
        if !rest.is_empty() {
            self.existing(dir)?;
        }
        let p = rest.iter().fold(m.root.clone(), |p, n| p.join(n));
        let Ok(read) = std::fs::read_dir(&p) else {
            // A directory not made yet (no flight logged, nothing uploaded) is empty.
            return if rest.is_empty() {
                Ok(vec![])
            } else {
                Err(Nak::FileNotFound)
            };
        };
        let mut out: Vec<Entry> = read
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                if m.only.as_ref().is_some_and(|o| *o != name) || name.starts_with('.') {
                    return None;
                }
                let meta = e.metadata().ok()?;
                Some(if meta.is_dir() {
                    Entry::Dir { name }
                } else {
                    Entry::File {
                        name,
                        size: meta.len(),
                    }
                })
            })
            .collect();
        out.sort_by(|a, b| entry_name(a).cmp(entry_name(b)));
        Ok(out)
    }

    fn open_read(&mut self, path: &str) -> Result<(DiskFile, u64), Nak> {
        let (real, _) = self.existing(path)?;
        let file = File::open(&real).map_err(|_| Nak::FileNotFound)?;
        let meta = file.metadata().map_err(|_| Nak::Fail)?;
        if !meta.is_file() {
            return Err(Nak::FileNotFound);
        }
        Ok((
            DiskFile {
                file,
                writable: false,
            },
            meta.len(),
        ))
    }

    fn open_write(&mut self, path: &str, truncate: bool) -> Result<DiskFile, Nak> {
        let p = self.writable(path)?;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .read(true)
            .truncate(truncate)
            .open(&p)
            .map_err(|_| Nak::Fail)?;
        Ok(DiskFile {
            file,
            writable: true,
        })
    }

    fn read(&mut self, f: &mut DiskFile, offset: u64, len: usize) -> Result<Vec<u8>, Nak> {
        let mut buf = vec![0u8; len];
        let n = f.file.read_at(&mut buf, offset).map_err(|_| Nak::Fail)?;
        buf.truncate(n);
        Ok(buf)
    }

    fn write(&mut self, f: &mut DiskFile, offset: u64, data: &[u8]) -> Result<(), Nak> {
        if !f.writable {
            return Err(Nak::FileProtected);
        }
        if offset + data.len() as u64 > UPLOAD_MAX {
            return Err(Nak::Fail);
        }
        f.file.write_all_at(data, offset).map_err(|_| Nak::Fail)?;
        f.file.sync_data().map_err(|_| Nak::Fail)
    }

    fn remove(&mut self, path: &str) -> Result<(), Nak> {
        let p = self.writable(path)?;
        std::fs::remove_file(p).map_err(|_| Nak::FileNotFound)
    }
}

fn entry_name(e: &Entry) -> &str {
    match e {
        Entry::File { name, .. } | Entry::Dir { name } => name,
    }
}

/// Serve FTP requests on a thread of its own until the router drops its end.
pub fn spawn(
    mounts: Mounts,
    mut requests: mpsc::Receiver<FtpRequest>,
    to_gcs: mpsc::Sender<MavMessage>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut server = Server::new(mounts);
        while let Some(r) = requests.blocking_recv() {
            let req = Packet::parse(&r.payload);
            for answer in server.handle(r.from, &req, r.trusted) {
                if answer.opcode == aeromanip::mav::ftp::opcode::NAK {
                    tracing::debug!(from = ?r.from, opcode = req.opcode, path = %req.path(), nak = answer.data[0], "FTP refused");
                }
                let m = MavMessage::FILE_TRANSFER_PROTOCOL(FILE_TRANSFER_PROTOCOL_DATA {
                    target_network: 0,
                    target_system: r.from.0,
                    target_component: r.from.1,
                    payload: answer.to_payload(),
                });
                if to_gcs.blocking_send(m).is_err() {
                    return;
                }
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("aeromanip-ftp-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("logs")).unwrap();
        std::fs::create_dir_all(d.join("state")).unwrap();
        d
    }

    #[test]
    fn only_the_three_directories_are_reachable_and_only_one_is_writable() {
        let d = tmp("confine");
        std::fs::write(d.join("logs/fcu-000.tlog"), b"tlog").unwrap();
        std::fs::write(d.join("state/aeromanip.params"), b"P").unwrap();
        std::fs::write(d.join("state/signing.replay"), b"secret-ish").unwrap();
        std::fs::write(d.join("outside"), b"x").unwrap();
        std::os::unix::fs::symlink(d.join("outside"), d.join("logs/link")).unwrap();
        let mut m = Mounts::new(
            &d.join("logs"),
            &d.join("state/aeromanip.params"),
            &d.join("state/trajectories"),
        );
        assert_eq!(m.list("/").unwrap().len(), 3);
        // The parameter file alone from the state directory.
        assert_eq!(
            m.list("/params").unwrap(),
            vec![Entry::File {
                name: "aeromanip.params".into(),
                size: 1
            }]
        );
        assert!(m.open_read("/params/signing.replay").is_err());
        assert_eq!(m.open_read("/logs/fcu-000.tlog").unwrap().1, 4);
        for escape in [
            "/logs/../outside",
            "/logs/link",
            "/../outside",
            "/logs/./../state/signing.replay",
            "@PARAM/param.pck",
        ] {
            assert!(m.open_read(escape).is_err(), "{escape}");
        }
        assert!(m.open_write("/logs/new", true).is_err());
        assert!(m.open_write("/trajectories/sub/new.toml", true).is_err());
        let mut f = m.open_write("/trajectories/new.toml", true).unwrap();
        m.write(&mut f, 0, b"duration = 5.0\n").unwrap();
        assert!(m.write(&mut f, UPLOAD_MAX, b"x").is_err());
        assert_eq!(
            std::fs::read(d.join("state/trajectories/new.toml")).unwrap(),
            b"duration = 5.0\n"
        );
        assert!(m.remove("/logs/fcu-000.tlog").is_err());
        m.remove("/trajectories/new.toml").unwrap();
        let _ = std::fs::remove_dir_all(&d);
    }
}
