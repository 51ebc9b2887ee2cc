//! What the FCU's MAVLink link runs on: a UDP socket, or a serial line (a
//! pty the daemon opens as it opens /dev/ttyS1) read at the line's rate, as
//! a UART delivers it: `baud / 10` bytes per second (8N1). A daemon that
//! writes faster finds the line full, as on a real one.

use crate::pty::Pty;
use aeromanip::mav::frame::FrameSplitter;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::{AsRawFd, RawFd};
use std::time::Instant;

/// The address a serial line's bytes appear to come from.
pub const SERIAL_PEER: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED), 0);

/// What the line may have carried while the loop was late, bytes: the
/// receiving tty's buffer (4 KiB), as a UART keeps receiving while its
/// reader is busy. Less would slow the line below its baud on a loaded
/// machine.
const BURST: f64 = 4096.0;

pub enum Wire {
    Udp(UdpSocket),
    Serial(SerialLine),
}

pub struct SerialLine {
    pub pty: Pty,
    bytes_per_s: f64,
    /// Bytes the line has carried but not yet delivered.
    budget: f64,
    at: Instant,
    splitter: FrameSplitter,
}

impl SerialLine {
    pub fn new(pty: Pty, baud: u32) -> Self {
        SerialLine {
            pty,
            bytes_per_s: f64::from(baud) / 10.0,
            budget: BURST,
            at: Instant::now(),
            splitter: FrameSplitter::default(),
        }
    }

    /// The whole frames among the bytes the line has carried since the
    /// last read; None when it carried nothing.
    fn read(&mut self, buf: &mut [u8]) -> Option<Vec<u8>> {
        let now = Instant::now();
        self.budget = (self.budget + self.bytes_per_s * (now - self.at).as_secs_f64()).min(BURST);
        self.at = now;
        let k = (self.budget as usize).min(buf.len());
        if k == 0 {
            return None;
        }
        let n = self.pty.read_available(&mut buf[..k]);
        if n == 0 {
            return None;
        }
        self.budget -= n as f64;
        let frames = self.splitter.push_stream(&buf[..n]);
        Some(frames.into_iter().flat_map(|f| f.bytes).collect())
    }
}

impl Wire {
    pub fn send_to(&self, bytes: &[u8], to: SocketAddr) {
        match self {
            Wire::Udp(s) => {
                let _ = s.send_to(bytes, to);
            }
            Wire::Serial(l) => l.pty.write_all(bytes),
        }
    }

    /// One datagram (a serial line: the whole frames it carried), and who
    /// sent it; None when nothing is waiting.
    pub fn recv(&mut self, buf: &mut [u8]) -> Option<(Vec<u8>, SocketAddr)> {
        match self {
            Wire::Udp(s) => s
                .recv_from(buf)
                .ok()
                .map(|(n, from)| (buf[..n].to_vec(), from)),
            Wire::Serial(l) => l.read(buf).map(|b| (b, SERIAL_PEER)),
        }
    }

    pub fn fd(&self) -> RawFd {
        match self {
            Wire::Udp(s) => s.as_raw_fd(),
            Wire::Serial(l) => l.pty.fd(),
        }
    }
}
