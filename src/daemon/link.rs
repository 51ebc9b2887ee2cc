//! MAVLink endpoints, the transport layer: bytes in and out, nothing parsed.
//! - `udpin:host:port` binds and serves every peer that writes to it.
//! - `udpout:host:port` sends to that address from an ephemeral port
//!   (on loopback for a loopback address) and hears only that address.
//! - `udpbcast:host:port` like udpout, to a broadcast address; hears anyone.
//! - `serial:/dev/ttyX:baud` is a byte stream. Two threads do its blocking
//!   I/O; frames may span reads (the router's splitter keeps partial ones).
//!
//! A reader sends every datagram (or serial read) to the router as an
//! [`Inbound`]; the router writes through the [`LinkTx`].

use super::serial_queue::{Class, Pacer, SerialQueue};
use anyhow::{bail, Context, Result};
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};

/// The address a serial link's bytes appear to come from.
pub const SERIAL_PEER: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED), 0);

#[derive(Debug)]
pub struct Inbound {
    pub link: usize,
    pub peer: SocketAddr,
    pub bytes: Vec<u8>,
    /// A stream chunk (serial) rather than a whole datagram.
    pub stream: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Serves whoever writes to it; one port per peer.
    UdpIn,
    /// One fixed destination (udpout, udpbcast); one port.
    UdpOut,
    Serial,
}

#[derive(Clone)]
pub enum LinkTx {
    Udp(Arc<UdpSocket>),
    /// Bounded, own frames first (`serial_queue`): a slow radio drops
    /// frames (counted) instead of queueing stale setpoints without end.
    Serial(Arc<SerialQueue>),
}

impl LinkTx {
    /// `class`: what the frame is to a serial line's queue (its setpoint and
    /// its own frames go ahead of forwarded traffic).
    pub async fn send(&self, bytes: &[u8], to: SocketAddr, class: Class) -> bool {
        match self {
            // A connected udpout is told "refused" (an earlier datagram's
            // ICMP error) while nobody listens yet: not a drop of ours.
            LinkTx::Udp(s) => match s.send_to(bytes, to).await {
                Ok(_) => true,
                Err(e) => e.kind() == std::io::ErrorKind::ConnectionRefused,
            },
            LinkTx::Serial(q) => q.push(bytes.to_vec(), class),
        }
    }
}

pub struct Opened {
    pub tx: LinkTx,
    pub kind: Kind,
    /// The udpout/udpbcast destination.
    pub fixed: Option<SocketAddr>,
    pub description: String,
}

/// `host:port` as an address: a literal, or a name resolved once, now (the
/// first IPv4 address it has, else the first). `localhost` must resolve to
/// loopback, since the configuration took it for loopback (no key needed).
async fn resolve(addr: &str, host_port: &str) -> Result<SocketAddr> {
    if let Ok(a) = host_port.parse() {
        return Ok(a);
    }
    let (host, port) = host_port
        .rsplit_once(':')
        .with_context(|| format!("{addr}: expected host:port"))?;
    port.parse::<u16>()
        .with_context(|| format!("{addr}: port {port:?} is not a number in 0..65535"))?;
    let found: Vec<SocketAddr> = tokio::net::lookup_host(host_port)
        .await
        .with_context(|| format!("{addr}: cannot resolve {host:?}"))?
        .collect();
    let a = found
        .iter()
        .find(|a| a.is_ipv4())
        .or(found.first())
        .copied()
        .with_context(|| format!("{addr}: {host:?} has no address"))?;
    if aeromanip::config::names_loopback(host_port) && !a.ip().is_loopback() {
        bail!("{addr}: {host:?} resolves to {a}, not loopback");
    }
    tracing::info!(address = addr, resolved = %a, "endpoint name resolved");
    Ok(a)
}

/// Open an endpoint and start its reader.
pub async fn open(
    addr: &str,
    link: usize,
    inbound: mpsc::Sender<Inbound>,
    stop: watch::Receiver<bool>,
) -> Result<Opened> {
    let (kind, rest) = addr
        .split_once(':')
        .context("address needs a kind: udpin:, udpout:, udpbcast:, serial:")?;
    if kind == "serial" {
        return open_serial(addr, rest, link, inbound);
    }
    let target = resolve(addr, rest).await?;
    let (sock, kind, fixed, description) = match kind {
        "udpin" => {
            let sock = UdpSocket::bind(target)
                .await
                .with_context(|| format!("{addr}: cannot bind"))?;
            let local = sock.local_addr()?;
            (sock, Kind::UdpIn, None, format!("listening on udp {local}"))
        }
        "udpout" | "udpbcast" => {
            // A loopback destination is sent to from loopback: nothing off
            // this computer reaches the socket.
            let local: SocketAddr = match (target.ip().is_loopback(), target) {
                (true, SocketAddr::V4(_)) => "127.0.0.1:0".parse()?,
                (true, SocketAddr::V6(_)) => "[::1]:0".parse()?,
                (false, SocketAddr::V4(_)) => "0.0.0.0:0".parse()?,
                (false, SocketAddr::V6(_)) => "[::]:0".parse()?,
            };
            let sock = UdpSocket::bind(local)
                .await
                .context("cannot bind an ephemeral port")?;
            if kind == "udpbcast" {
                sock.set_broadcast(true)
                    .with_context(|| format!("{addr}: cannot enable broadcast"))?;
            } else {
                // Connected: the kernel drops datagrams from anyone but the
                // configured peer (a stranger is not "the ground station").
                sock.connect(target)
                    .await
                    .with_context(|| format!("{addr}: cannot connect"))?;
            }
            let local = sock.local_addr()?;
            (
                sock,
                Kind::UdpOut,
                Some(target),
                format!("sending to udp {target} from {local}"),
            )
        }
        _ => bail!("{addr}: unknown kind {kind:?} (udpin, udpout, udpbcast, serial)"),
    };
    let sock = Arc::new(sock);
    let rx = sock.clone();
    let mut stop = stop;
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65_536];
        loop {
            tokio::select! {
                r = rx.recv_from(&mut buf) => match r {
                    Ok((n, from)) => {
                        let m = Inbound { link, peer: from, bytes: buf[..n].to_vec(), stream: false };
                        if inbound.send(m).await.is_err() {
                            break;
                        }
                    }
                    // ICMP errors from a vanished peer: keep serving the others.
                    Err(_) => continue,
                },
                _ = stop.changed() => break,
            }
        }
    });
    Ok(Opened {
        tx: LinkTx::Udp(sock),
        kind,
        fixed,
        description,
    })
}

fn open_serial(
    addr: &str,
    rest: &str,
    link: usize,
    inbound: mpsc::Sender<Inbound>,
) -> Result<Opened> {
    // serial:/dev/ttyS1:921600, or …:921600:rtscts for hardware flow control
    // (an FCU telemetry port at 921600 drops bytes without it).
    let (rest, flow) = match rest.strip_suffix(":rtscts") {
        Some(r) => (r, serialport::FlowControl::Hardware),
        None => (rest, serialport::FlowControl::None),
    };
    let (path, baud) = rest
        .rsplit_once(':')
        .with_context(|| format!("{addr}: expected serial:/dev/…:baud[:rtscts]"))?;
    let baud: u32 = baud
        .parse()
        .with_context(|| format!("{addr}: baud {baud:?} is not a number"))?;
    let mut port = serialport::new(path, baud)
        .flow_control(flow)
        .timeout(std::time::Duration::from_millis(100))
        .open()
        .with_context(|| format!("{addr}: cannot open {path}"))?;
    let mut writer = port
        .try_clone()
        .with_context(|| format!("{addr}: cannot share the port"))?;
    let queue = Arc::new(SerialQueue::default());
    let to_write = queue.clone();
    std::thread::spawn(move || {
        use std::io::Read;
        let mut buf = [0u8; 4096];
        loop {
            match port.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    let m = Inbound {
                        link,
                        peer: SERIAL_PEER,
                        bytes: buf[..n].to_vec(),
                        stream: true,
                    };
                    if inbound.blocking_send(m).is_err() {
                        break;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                    if inbound.is_closed() {
                        break;
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "serial MAVLink link: read failed");
                    break;
                }
            }
        }
    });
    std::thread::spawn(move || {
        use std::io::Write;
        let mut pacer = Pacer::new(baud, std::time::Instant::now());
        loop {
            let free = pacer.free_in(std::time::Instant::now());
            if !free.is_zero() {
                std::thread::sleep(free);
            }
            let Some(b) = to_write.pop(std::time::Duration::from_millis(200)) else {
                // Nobody else holds the queue: the link is gone.
                if Arc::strong_count(&to_write) == 1 {
                    break;
                }
                continue;
            };
            pacer.sent(b.len());
            match writer.write_all(&b) {
                Ok(()) => {}
                // A write timeout loses this frame, not the link.
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    tracing::warn!(error = %e, "serial MAVLink link: write failed");
                    to_write.close();
                    break;
                }
            }
        }
    });
    Ok(Opened {
        tx: LinkTx::Serial(queue),
        kind: Kind::Serial,
        fixed: None,
        description: format!("serial {path} at {baud} baud"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use aeromanip::mav::dialect::*;
    use aeromanip::mav::frame::FrameSplitter;
    use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage};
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
    async fn a_named_endpoint_is_resolved_and_a_bad_one_is_named() {
        let peer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = peer.local_addr().unwrap().port();
        let (in_tx, _in_rx) = mpsc::channel(16);
        let (_stop_tx, stop_rx) = watch::channel(false);
        let ep = open(
            &format!("udpout:localhost:{port}"),
            1,
            in_tx.clone(),
            stop_rx.clone(),
        )
        .await
        .unwrap();
        assert_eq!(ep.fixed.map(|a| a.ip().is_loopback()), Some(true));
        match &ep.tx {
            LinkTx::Udp(s) => {
                s.send(b"hello").await.unwrap();
            }
            LinkTx::Serial(_) => panic!("a UDP link"),
        }
        peer.set_read_timeout(Some(std::time::Duration::from_secs(2)))
            .unwrap();
        let mut buf = [0u8; 16];
        assert_eq!(peer.recv(&mut buf).unwrap(), 5);
        for (bad, says) in [
            ("udpout:localhost:99999", "port \"99999\""),
            ("udpout:nohost", "expected host:port"),
            (
                "udpout:no-such-host.invalid:14550",
                "cannot resolve \"no-such-host.invalid\"",
            ),
        ] {
            let e = open(bad, 1, in_tx.clone(), stop_rx.clone())
                .await
                .err()
                .unwrap_or_else(|| panic!("{bad} opened"));
            assert!(format!("{e:#}").contains(says), "{bad}: {e:#}");
        }
    }

    #[tokio::test]
    async fn a_serial_link_carries_frames_both_ways_even_split_across_writes() {
        let (mut master, path) = pty();
        let (in_tx, mut in_rx) = mpsc::channel(16);
        let (_stop_tx, stop_rx) = watch::channel(false);
        let ep = open(&format!("serial:{path}:921600"), 3, in_tx, stop_rx)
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
        // The transport hands over bytes; the splitter reassembles the frame.
        let mut split = FrameSplitter::default();
        let mut got = Vec::new();
        while got.is_empty() {
            let m = tokio::time::timeout(std::time::Duration::from_secs(5), in_rx.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!((m.link, m.stream), (3, true));
            got.extend(split.push_stream(&m.bytes));
        }
        assert_eq!(got[0].decode().unwrap(), hb);
        assert!(split.errors.garbage_bytes >= 9);
        // And out the other way.
        let out_frame = encode(
            MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: 7,
            },
            &hb,
        );
        assert!(ep.tx.send(&out_frame, SERIAL_PEER, Class::Own).await);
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
