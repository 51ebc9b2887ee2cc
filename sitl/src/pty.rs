//! A pseudo-terminal for the emulated SSC-32: the SITL keeps the master, the
//! daemon opens the slave through a symlink, exactly as it opens /dev/ttyUSB0.

use anyhow::{bail, Context, Result};
use std::ffi::CStr;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};

pub struct Pty {
    pub master: OwnedFd,
    /// Held open so that the master never reads EIO between daemon sessions.
    _slave: OwnedFd,
    pub slave_path: PathBuf,
    pub link: PathBuf,
}

impl Pty {
    /// Open a raw pty and link its slave at `link` (replacing a stale link).
    pub fn open(link: &Path) -> Result<Pty> {
        let (mut m, mut s) = (0, 0);
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: openpty writes two fds and a NUL-terminated name into the
        // buffers we pass; the null termios/winsize pointers are allowed.
        let rc = unsafe {
            libc::openpty(
                &mut m,
                &mut s,
                name.as_mut_ptr(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        if rc != 0 {
            bail!("openpty failed: {}", std::io::Error::last_os_error());
        }
        // SAFETY: both fds were just returned by openpty and are owned here.
        let (master, slave) = unsafe { (OwnedFd::from_raw_fd(m), OwnedFd::from_raw_fd(s)) };
        // SAFETY: `name` is NUL-terminated by openpty.
        let slave_path = PathBuf::from(
            unsafe { CStr::from_ptr(name.as_ptr()) }
                .to_string_lossy()
                .into_owned(),
        );
        // SAFETY: termios is plain data; tcgetattr fills it for a valid fd.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(slave.as_raw_fd(), &mut t) == 0 {
                libc::cfmakeraw(&mut t);
                libc::tcsetattr(slave.as_raw_fd(), libc::TCSANOW, &t);
            }
            let flags = libc::fcntl(master.as_raw_fd(), libc::F_GETFL);
            libc::fcntl(master.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK);
        }
        if let Some(dir) = link.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("{}: cannot create", dir.display()))?;
            }
        }
        if link.symlink_metadata().is_ok() {
            std::fs::remove_file(link)
                .with_context(|| format!("{}: cannot replace", link.display()))?;
        }
        std::os::unix::fs::symlink(&slave_path, link).with_context(|| {
            format!(
                "{} -> {}: cannot link",
                link.display(),
                slave_path.display()
            )
        })?;
        Ok(Pty {
            master,
            _slave: slave,
            slave_path,
            link: link.to_path_buf(),
        })
    }

    /// Whatever is waiting, without blocking.
    /// The master's fd, to wait on.
    pub fn fd(&self) -> std::os::fd::RawFd {
        self.master.as_raw_fd()
    }

    pub fn read_available(&self, buf: &mut [u8]) -> usize {
        // SAFETY: reading into a valid buffer from an fd we own.
        let n = unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n > 0 {
            n as usize
        } else {
            0
        }
    }

    pub fn write_all(&self, bytes: &[u8]) {
        let mut off = 0;
        while off < bytes.len() {
            // SAFETY: writing from a valid buffer to an fd we own.
            let n = unsafe {
                libc::write(
                    self.master.as_raw_fd(),
                    bytes[off..].as_ptr().cast(),
                    bytes.len() - off,
                )
            };
            if n <= 0 {
                break;
            }
            off += n as usize;
        }
    }
}

/// The servo line's pty, which a scripted hangup closes and links again
/// (`[[faults.servo]] kind = "hangup"`). Closed, it reads nothing, takes
/// nothing, and has no fd to wait on (-1, which poll ignores).
pub struct Line {
    link: PathBuf,
    pty: Option<Pty>,
}

impl Line {
    pub fn open(link: &Path) -> Result<Line> {
        Ok(Line {
            link: link.to_path_buf(),
            pty: Some(Pty::open(link)?),
        })
    }

    pub fn slave_path(&self) -> Option<&Path> {
        self.pty.as_ref().map(|p| p.slave_path.as_path())
    }

    pub fn fd(&self) -> std::os::fd::RawFd {
        self.pty.as_ref().map_or(-1, Pty::fd)
    }

    pub fn read_available(&self, buf: &mut [u8]) -> usize {
        self.pty.as_ref().map_or(0, |p| p.read_available(buf))
    }

    pub fn write_all(&self, bytes: &[u8]) {
        if let Some(p) = &self.pty {
            p.write_all(bytes);
        }
    }

    /// Hung up or linked: returns whether that changed.
    pub fn set_hung_up(&mut self, hung: bool) -> Result<bool> {
        match (&self.pty, hung) {
            (Some(_), true) => self.pty = None,
            (None, false) => self.pty = Some(Pty::open(&self.link)?),
            _ => return Ok(false),
        }
        Ok(true)
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.link);
    }
}
