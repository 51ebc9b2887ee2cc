//! The FCU's UDP link: MAVLink frames to the daemon (and every peer that
//! wrote to us), frames from them into the vehicle, and the lockstep wait
//! for the setpoint that answers a sample.

use super::link_faults::{FaultCounts, FaultyPipe, LinkFaults};
use super::lockstep::Lockstep;
use super::vehicle::Vehicle;
use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage, AUTOPILOT_COMPONENT};
use anyhow::Result;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

pub struct Link {
    sock: UdpSocket,
    target: SocketAddr,
    /// Peers that sent us something (replies go to them too).
    peers: Vec<SocketAddr>,
    seq: u8,
    sys: u8,
    pub decoder: Decoder,
    buf: Vec<u8>,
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
        Ok(Link {
            sock,
            target,
            peers: Vec::new(),
            seq: 0,
            sys,
            decoder: Decoder::default(),
            buf: vec![0u8; 4096],
            faults: None,
            started: Instant::now(),
        })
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
                let _ = self.sock.send_to(&b, to);
            }
        }
    }

    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.sock.local_addr()?)
    }

    fn send_to(&mut self, msg: &MavMessage, to: SocketAddr) {
        let h = MavHeader {
            system_id: u32::from(self.sys),
            component_id: AUTOPILOT_COMPONENT,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let bytes = encode(h, msg);
        let now = self.clock();
        match &mut self.faults {
            Some((out, _)) => {
                out.offer((bytes, to), |d| &mut d.0, now);
                self.flush_out();
            }
            None => {
                let _ = self.sock.send_to(&bytes, to);
            }
        }
    }

    pub fn broadcast(&mut self, msg: &MavMessage) {
        let target = self.target;
        self.send_to(msg, target);
        for p in self.peers.clone() {
            if p != target {
                self.send_to(msg, p);
            }
        }
    }

    /// One datagram into the vehicle; the replies go back to its sender.
    /// Returns the time_boot_ms of the last setpoint in it.
    fn deliver(&mut self, bytes: &[u8], from: SocketAddr, t: f64, v: &mut Vehicle) -> Option<u32> {
        if !self.peers.contains(&from) {
            self.peers.push(from);
        }
        let mut answered = None;
        for (h, msg) in self.decoder.decode(bytes) {
            if let MavMessage::SET_ATTITUDE_TARGET(d) = &msg {
                answered = Some(d.time_boot_ms);
            }
            // ArduPilot's stream requests set the rates of the link they
            // arrive on: only the daemon's is streamed here.
            v.fcu.on_streamed_link = from == self.target;
            for reply in v.receive(t, (h.system_id as u8, h.component_id), &msg) {
                self.send_to(&reply, from);
            }
        }
        answered
    }

    /// Everything that has arrived.
    pub fn drain(&mut self, t: f64, v: &mut Vehicle, ls: &mut Lockstep) {
        let mut arrived = Vec::new();
        while let Ok((n, from)) = self.sock.recv_from(&mut self.buf) {
            arrived.push((self.buf[..n].to_vec(), from));
        }
        let now = self.clock();
        if let Some((_, inbound)) = &mut self.faults {
            for d in arrived.drain(..) {
                inbound.offer(d, |d| &mut d.0, now);
            }
            arrived = inbound.due(now);
        }
        for (b, from) in arrived {
            if let Some(ms) = self.deliver(&b, from, t, v) {
                ls.setpoint(ms, Instant::now());
            }
        }
        self.flush_out();
    }

    /// Lockstep: wait (up to `limit`) for the setpoint answering sample
    /// `ms`. False when none came: the stream has stopped.
    pub fn wait_answer(
        &mut self,
        t: f64,
        ms: u32,
        limit: Duration,
        v: &mut Vehicle,
        ls: &mut Lockstep,
        stop: &dyn Fn() -> bool,
    ) -> Result<bool> {
        let deadline = Instant::now() + limit;
        self.sock.set_nonblocking(false)?;
        let mut answered = false;
        while !answered && !stop() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            self.sock.set_read_timeout(Some(left))?;
            let Ok((n, from)) = self.sock.recv_from(&mut self.buf) else {
                break;
            };
            let bytes = self.buf[..n].to_vec();
            if let Some(got) = self.deliver(&bytes, from, t, v) {
                answered = ls.setpoint(got, Instant::now()) && got >= ms;
            }
        }
        self.sock.set_nonblocking(true)?;
        Ok(answered)
    }
}
