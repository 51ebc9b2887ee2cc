//! MAVLink endpoints.
//! - `udpin:host:port` binds and answers the peers that wrote to it.
//! - `udpout:host:port` sends to that address from an ephemeral port.
//! - `serial:/dev/ttyX:baud` is a byte stream. Two threads do its blocking
//!   I/O: the reader keeps partial frames between reads, and the writer
//!   writes whole frames.

use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage};
use anyhow::{bail, Context, Result};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

enum Transport {
    Udp(UdpSocket),
    Serial {
        rx: mpsc::Receiver<(MavHeader, MavMessage)>,
        tx: std::sync::mpsc::Sender<Vec<u8>>,
        errors: Arc<AtomicU64>,
    },
}

pub struct Endpoint {
    transport: Transport,
    /// Fixed destination (udpout) or none until a peer writes (udpin).
    pub fixed: Option<SocketAddr>,
    pub peers: Vec<SocketAddr>,
    pub decoder: Decoder,
    pub description: String,
}

/// The address a serial link's messages appear to come from.
const SERIAL_PEER: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED), 0);

impl Endpoint {
    pub async fn open(addr: &str) -> Result<Endpoint> {
        let (kind, rest) = addr
            .split_once(':')
            .context("address needs a kind: udpin:, udpout:, serial:")?;
        if kind == "serial" {
            return Self::open_serial(addr, rest);
        }
        let target: SocketAddr = rest
            .parse()
            .with_context(|| format!("{addr}: not host:port"))?;
        let (sock, fixed, description) = match kind {
            "udpin" => {
                let sock = UdpSocket::bind(target)
                    .await
                    .with_context(|| format!("{addr}: cannot bind"))?;
                let local = sock.local_addr()?;
                (sock, None, format!("listening on udp {local}"))
            }
            "udpout" => {
                let sock = UdpSocket::bind("0.0.0.0:0")
                    .await
                    .context("cannot bind an ephemeral port")?;
                let local = sock.local_addr()?;
                (
                    sock,
                    Some(target),
                    format!("sending to udp {target} from {local}"),
                )
            }
            _ => bail!("{addr}: unknown kind {kind:?} (udpin, udpout, serial)"),
        };
        Ok(Endpoint {
            transport: Transport::Udp(sock),
            fixed,
            peers: Vec::new(),
            decoder: Decoder::default(),
            description,
        })
    }

    fn open_serial(addr: &str, rest: &str) -> Result<Endpoint> {
        let (path, baud) = rest
            .rsplit_once(':')
            .with_context(|| format!("{addr}: expected serial:/dev/…:baud"))?;
        let baud: u32 = baud
            .parse()
            .with_context(|| format!("{addr}: baud {baud:?} is not a number"))?;
        let port = serialport::new(path, baud)
            .timeout(std::time::Duration::from_millis(100))
            .open()
            .with_context(|| format!("{addr}: cannot open {path}"))?;
        let mut writer = port
            .try_clone()
            .with_context(|| format!("{addr}: cannot share the port"))?;
        let (msg_tx, msg_rx) = mpsc::channel(1024);
        let (byte_tx, byte_rx) = std::sync::mpsc::channel::<Vec<u8>>();
        let errors = Arc::new(AtomicU64::new(0));
        let errs = errors.clone();
        std::thread::spawn(move || {
            let mut reader = mavlink::MavlinkReader::new(port);
            loop {
                match reader.read_any_message::<MavMessage>() {
                    Ok(m) => {
                        if msg_tx.blocking_send(m).is_err() {
                            break;
                        }
                    }
                    Err(mavlink::error::MessageReadError::Io(e))
                        if e.kind() == std::io::ErrorKind::TimedOut =>
                    {
                        if msg_tx.is_closed() {
                            break;
                        }
                    }
                    Err(mavlink::error::MessageReadError::Io(e)) => {
                        tracing::warn!(error = %e, "serial MAVLink link: read failed");
                        break;
                    }
                    Err(_) => {
                        errs.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        });
        std::thread::spawn(move || {
            use std::io::Write;
            while let Ok(b) = byte_rx.recv() {
                if writer.write_all(&b).is_err() {
                    break;
                }
            }
        });
        Ok(Endpoint {
            transport: Transport::Serial {
                rx: msg_rx,
                tx: byte_tx,
                errors,
            },
            fixed: None,
            peers: Vec::new(),
            decoder: Decoder::default(),
            description: format!("serial {path} at {baud} baud"),
        })
    }

    /// Frames the link could not parse (serial) or datagrams without a frame (UDP).
    pub fn errors(&self) -> u64 {
        match &self.transport {
            Transport::Udp(_) => self.decoder.bad_datagrams,
            Transport::Serial { errors, .. } => errors.load(Ordering::Relaxed),
        }
    }

    /// The next datagram's (or serial frame's) messages; remembers UDP senders.
    pub async fn recv(
        &mut self,
        buf: &mut [u8],
    ) -> std::io::Result<(SocketAddr, Vec<(MavHeader, MavMessage)>)> {
        match &mut self.transport {
            Transport::Udp(sock) => {
                let (n, from) = sock.recv_from(buf).await?;
                if !self.peers.contains(&from) {
                    tracing::info!(peer = %from, link = %self.description, "new peer");
                    self.peers.push(from);
                }
                Ok((from, self.decoder.decode(&buf[..n])))
            }
            Transport::Serial { rx, .. } => match rx.recv().await {
                Some(m) => {
                    self.decoder.frames += 1;
                    Ok((SERIAL_PEER, vec![m]))
                }
                None => {
                    // The reader thread ended: nothing more will come.
                    std::future::pending::<()>().await;
                    unreachable!()
                }
            },
        }
    }

    /// Send to the fixed destination and every peer heard from (UDP), or
    /// down the line (serial).
    pub async fn send(&self, header: MavHeader, msg: &MavMessage) {
        let bytes = encode(header, msg);
        match &self.transport {
            Transport::Udp(sock) => {
                if let Some(t) = self.fixed {
                    let _ = sock.send_to(&bytes, t).await;
                }
                for p in &self.peers {
                    if Some(*p) != self.fixed {
                        let _ = sock.send_to(&bytes, p).await;
                    }
                }
            }
            Transport::Serial { tx, .. } => {
                let _ = tx.send(bytes);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;
    use std::io::{Read, Write};
    use std::os::fd::{FromRawFd, OwnedFd};

    /// A pty pair: (master as a File, slave path).
    fn pty() -> (std::fs::File, String) {
        let (mut m, mut s) = (0, 0);
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: openpty fills two fds and a NUL-terminated name.
        let rc = unsafe {
            libc::openpty(
                &mut m,
                &mut s,
                name.as_mut_ptr(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        assert_eq!(rc, 0);
        // SAFETY: the fds are ours; the slave is kept open by leaking it so
        // the master never reads EIO while the test runs.
        let master = unsafe { std::fs::File::from(OwnedFd::from_raw_fd(m)) };
        std::mem::forget(unsafe { OwnedFd::from_raw_fd(s) });
        // SAFETY: openpty NUL-terminated the name.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        // SAFETY: plain termios calls on a valid fd.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            libc::tcgetattr(s, &mut t);
            libc::cfmakeraw(&mut t);
            libc::tcsetattr(s, libc::TCSANOW, &t);
        }
        (master, path)
    }

    #[tokio::test]
    async fn a_serial_link_carries_frames_both_ways_even_split_across_writes() {
        let (mut master, path) = pty();
        let mut ep = Endpoint::open(&format!("serial:{path}:921600"))
            .await
            .unwrap();
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0006_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        });
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let bytes = encode(h, &hb);
        // Garbage, then a frame in two pieces.
        master.write_all(b"\x00\x11garbage").unwrap();
        master.write_all(&bytes[..5]).unwrap();
        master.flush().unwrap();
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        master.write_all(&bytes[5..]).unwrap();
        let mut buf = [0u8; 16];
        let (_, got) = tokio::time::timeout(std::time::Duration::from_secs(5), ep.recv(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(got[0].1, hb);
        // And out the other way.
        ep.send(
            MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: 7,
            },
            &hb,
        )
        .await;
        let mut out = vec![0u8; bytes.len()];
        let mut n = 0;
        let end = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while n < out.len() && std::time::Instant::now() < end {
            n += master.read(&mut out[n..]).unwrap_or(0);
        }
        let mut d = Decoder::default();
        let back = d.decode(&out);
        assert_eq!(back.len(), 1);
        assert_eq!((back[0].0.component_id, &back[0].1), (191, &hb));
    }
}
