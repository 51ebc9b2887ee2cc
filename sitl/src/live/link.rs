//! The FCU's link (UDP, or a serial line: `wire`): MAVLink frames to the
//! daemon (and every peer that wrote to us), frames from them into the
//! vehicle, and the lockstep wait for the answer to a sample.
//!
//! A tick's telemetry leaves as one datagram per peer (several frames, as
//! ArduPilot's packetised UDP and PX4's network buffer send them), so a
//! 1 kHz stream costs one send and one wake-up per tick, not one per message.

use super::link_faults::{FaultCounts, FaultyPipe, LinkFaults};
use super::lockstep::Lockstep;
use super::vehicle::Vehicle;
use super::wire::{SerialLine, Wire};
use aeromanip::flight::to_fcu;
use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage, AUTOPILOT_COMPONENT};
use anyhow::Result;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

pub struct Link {
    wire: Wire,
    target: SocketAddr,
    /// Peers that sent us something (replies go to them too).
    peers: Vec<SocketAddr>,
    seq: u8,
    sys: u8,
    pub decoder: Decoder,
    buf: Vec<u8>,
    /// This tick's telemetry, and where each frame in it ends.
    tick_frames: Vec<u8>,
    tick_ends: Vec<usize>,
    /// Injected faults, each way (None: a clean link).
    faults: Option<(FaultyPipe<Datagram>, FaultyPipe<Datagram>)>,
    started: Instant,
}

type Datagram = (Vec<u8>, SocketAddr);

impl Link {
    pub fn open(bind: &str, target: SocketAddr, sys: u8) -> Result<Link> {
        use anyhow::Context;
        let sock = UdpSocket::bind(bind).with_context(|| format!("bind {bind}"))?;
        sock.set_nonblocking(true)?;
        Ok(Link::on(Wire::Udp(sock), target, sys))
    }

    /// The link on a serial line (a pty) carrying `baud`.
    pub fn serial(line: crate::pty::Pty, baud: u32, sys: u8) -> Link {
        let wire = Wire::Serial(SerialLine::new(line, baud));
        Link::on(wire, super::wire::SERIAL_PEER, sys)
    }

    fn on(wire: Wire, target: SocketAddr, sys: u8) -> Link {
        Link {
            wire,
            target,
            peers: Vec::new(),
            seq: 0,
            sys,
            decoder: Decoder::default(),
            buf: vec![0u8; 4096],
            tick_frames: Vec::with_capacity(MAX_DATAGRAM),
            tick_ends: Vec::new(),
            faults: None,
            started: Instant::now(),
        }
    }

    /// Faults on both directions from now on.
    pub fn inject(&mut self, f: &LinkFaults) {
        self.faults = f
            .active()
            .then(|| (FaultyPipe::new(f.clone(), 1), FaultyPipe::new(f.clone(), 2)));
    }

    /// What the faults did: (to the daemon, from it).
    pub fn fault_counts(&self) -> Option<(FaultCounts, FaultCounts)> {
        self.faults.as_ref().map(|(o, i)| (o.counts, i.counts))
    }

    fn clock(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Delayed datagrams whose time has come.
    fn flush_out(&mut self) {
        let now = self.clock();
        if let Some((out, _)) = &mut self.faults {
            for (b, to) in out.due(now) {
                self.wire.send_to(&b, to);
            }
        }
    }

    /// Where the link is: its UDP address, or the serial line's pty.
    pub fn describe(&self) -> Result<String> {
        Ok(match &self.wire {
            Wire::Udp(s) => format!("udp {}", s.local_addr()?),
            Wire::Serial(l) => format!(
                "serial {} -> {}",
                l.pty.link.display(),
                l.pty.slave_path.display()
            ),
        })
    }

    /// The FCU rebooted: its MAVLink sequence starts again.
    pub fn restart_sequence(&mut self) {
        self.seq = 0;
    }

    fn frame(&mut self, msg: &MavMessage) -> Vec<u8> {
        let h = MavHeader {
            system_id: u32::from(self.sys),
            component_id: AUTOPILOT_COMPONENT,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        encode(h, msg)
    }

    fn send_to(&mut self, msg: &MavMessage, to: SocketAddr) {
        let bytes = self.frame(msg);
        self.send_bytes(bytes, to);
    }

    fn send_bytes(&mut self, bytes: Vec<u8>, to: SocketAddr) {
        let now = self.clock();
        match &mut self.faults {
            Some((out, _)) => {
                out.offer((bytes, to), |d| &mut d.0, now);
                self.flush_out();
            }
            None => self.wire.send_to(&bytes, to),
        }
    }

    /// A message to the daemon and every peer, sent with the rest of the
    /// tick's by [`Link::send_tick`].
    pub fn broadcast(&mut self, msg: &MavMessage) {
        let bytes = self.frame(msg);
        self.tick_frames.extend_from_slice(&bytes);
        self.tick_ends.push(self.tick_frames.len());
    }

    /// The tick's frames, in datagrams of at most MAX_DATAGRAM bytes cut
    /// at frame boundaries, to the daemon and every peer.
    pub fn send_tick(&mut self) {
        let frames = std::mem::take(&mut self.tick_frames);
        let ends = std::mem::take(&mut self.tick_ends);
        let mut start = 0;
        for (i, &end) in ends.iter().enumerate() {
            if ends
                .get(i + 1)
                .is_none_or(|&next| next - start > MAX_DATAGRAM)
            {
                let d = frames[start..end].to_vec();
                for to in self.destinations() {
                    self.send_bytes(d.clone(), to);
                }
                start = end;
            }
        }
        self.tick_frames = frames;
        self.tick_frames.clear();
        self.tick_ends = ends;
        self.tick_ends.clear();
    }

    fn destinations(&self) -> Vec<SocketAddr> {
        let mut to = vec![self.target];
        to.extend(self.peers.iter().filter(|p| **p != self.target));
        to
    }

    /// One datagram into the vehicle; the replies go back to its sender.
    /// Returns the time_boot_ms of the last setpoint in it.
    /// Also the highest servo-move count in it.
    fn deliver(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        t: f64,
        v: &mut Vehicle,
    ) -> (Option<u32>, u64) {
        if !self.peers.contains(&from) {
            self.peers.push(from);
        }
        let mut answered = None;
        let mut moves = 0;
        for (h, msg) in self.decoder.decode(bytes) {
            match &msg {
                MavMessage::SET_ATTITUDE_TARGET(d) => answered = Some(d.time_boot_ms),
                MavMessage::NAMED_VALUE_INT(d) if to_fcu::is_lockstep_answer(d) => {
                    answered = Some(d.time_boot_ms);
                    moves = moves.max(d.value.max(0) as u64);
                }
                // Not an answer: the setpoint that follows is.
                MavMessage::NAMED_VALUE_INT(d) if to_fcu::is_servo_moves(d) => {
                    moves = moves.max(d.value.max(0) as u64);
                }
                _ => {}
            }
            // ArduPilot's stream requests set the rates of the link they
            // arrive on: only the daemon's is streamed here.
            v.fcu.on_streamed_link = from == self.target;
            for reply in v.receive(t, (h.system_id as u8, h.component_id), &msg) {
                self.send_to(&reply, from);
            }
        }
        (answered, moves)
    }

    /// Everything that has arrived. Returns whether an answer to sample
    /// `ms` (or a later one) was among it.
    pub fn drain(&mut self, t: f64, ms: u32, v: &mut Vehicle, ls: &mut Lockstep) -> bool {
        let mut arrived = Vec::new();
        while let Some(d) = self.wire.recv(&mut self.buf) {
            arrived.push(d);
        }
        let mut answered = false;
        let now = self.clock();
        if let Some((_, inbound)) = &mut self.faults {
            for d in arrived.drain(..) {
                inbound.offer(d, |d| &mut d.0, now);
            }
            arrived = inbound.due(now);
        }
        for (b, from) in arrived {
            let (got, moves) = self.deliver(&b, from, t, v);
            ls.moves_due = ls.moves_due.max(moves);
            if let Some(got) = got {
                ls.answer(got, Instant::now());
                answered |= got >= ms;
            }
        }
        self.flush_out();
        answered
    }

    /// Lockstep: wait (up to `limit`) for the answer to sample `ms`, and
    /// for the servo moves written before it (`servos` reads the SSC-32
    /// line and returns the moves the board has taken). False when they
    /// did not come in time (or a stop was asked for).
    #[allow(clippy::too_many_arguments)]
    pub fn wait_answer(
        &mut self,
        t: f64,
        ms: u32,
        limit: Duration,
        v: &mut Vehicle,
        ls: &mut Lockstep,
        servos: &mut dyn FnMut(&mut Vehicle) -> u64,
        servo_fd: std::os::fd::RawFd,
        stop: &dyn Fn() -> bool,
    ) -> bool {
        let deadline = Instant::now() + limit;
        // The sample has only just gone: wait before reading anything.
        // Each side is read only when the poll says it has something (a
        // read that finds nothing is a syscall of a 1 ms tick's ~60 µs).
        let mut ready = Ready::default();
        loop {
            if ready.socket {
                self.drain(t, ms, v, ls);
            }
            if ready.other {
                servos(v);
            }
            if ls.answered(ms) && v.servo_moves_taken() >= ls.moves_due {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || stop() {
                return false;
            }
            // One poll per wake-up, on the socket (left non-blocking: no
            // mode switches) and the servo line (a pty hands its bytes to
            // the reader after the write returns, so a move may come after
            // the answer); a short slice so that a stop is seen.
            ready = self.readable(servo_fd, left.min(Duration::from_millis(100)));
        }
    }

    /// Waits until a datagram (or the `also` fd) can be read or `limit`
    /// passes, and says which.
    pub fn readable(&self, also: std::os::fd::RawFd, limit: Duration) -> Ready {
        let mut p = [self.wire.fd(), also].map(|fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        });
        let ms = limit.as_millis().clamp(1, i32::MAX as u128) as i32;
        // SAFETY: two valid pollfds for fds we own; EINTR is a wake-up.
        let n = unsafe { libc::poll(p.as_mut_ptr(), 2, ms) };
        if n < 0 {
            // Interrupted: look at both.
            return Ready {
                socket: true,
                other: true,
            };
        }
        let ready = |i: usize| p[i].revents != 0;
        Ready {
            socket: ready(0),
            other: ready(1),
        }
    }
}

/// What a poll found readable (or in error: a read then says what).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Ready {
    pub socket: bool,
    pub other: bool,
}

/// Datagrams stay under a path MTU with IP and UDP headers.
const MAX_DATAGRAM: usize = 1400;
