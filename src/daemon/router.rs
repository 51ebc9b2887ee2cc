//! The router task: every link's bytes come here, become checked frames
//! (signatures, allow-list), are logged to the link's .tlog, feed the FCU
//! view, reach the companion's own services when addressed to it, and are
//! forwarded between links as mavlink-router does (see
//! [`aeromanip::mav::routing`]). The companion's own messages leave here
//! too, signed per link.

use super::control::Snapshot;
use super::heartbeat_cadence::GcsHeartbeat;
use super::link::{Inbound, Kind, Opened, SERIAL_PEER};
use super::serial_queue::Class;
use super::tlog::Tlog;
use super::{CommandRequest, Shared, TargetUpdate};
use aeromanip::config::Reach;
use aeromanip::flight::to_fcu;
use aeromanip::mav::dialect::*;
use aeromanip::mav::frame::{encode_frame, FrameSplitter, RawFrame};
use aeromanip::mav::gcs_policy::{self, Refusal, Sender};
use aeromanip::mav::peers::{Admission, PeerTable};
use aeromanip::mav::routing::RouteTable;
use aeromanip::mav::sequencer::Sequencer;
use aeromanip::mav::signing::{
    timestamp_from_unix_us, Policy, ReplayTable, SigningClock, SigningKey, Verifier,
};
use aeromanip::mav::stream_budget::{self, Budget};
use aeromanip::mav::throttle::Throttle;
use aeromanip::mav::{MavHeader, MavMessage, COMPANION_COMPONENT};
use mavlink::{Message, MessageData};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// SET_ATTITUDE_TARGET's id: the companion's setpoint.
const SET_ATTITUDE_TARGET: u32 = 82;
use tokio::sync::{mpsc, watch};

/// One peer on one link.
pub type Port = (usize, SocketAddr);

/// A udpin endpoint serves at most this many peers.
const MAX_PEERS: usize = 32;
/// A udpin peer silent this long is forgotten.
const PEER_TIMEOUT: Duration = Duration::from_secs(10);
/// One warning line (and STATUSTEXT) per reason this often, s.
const WARN_EVERY: f64 = 5.0;
/// The signing clock is saved this often; a restart adds as much.
const CLOCK_SAVE_EVERY: Duration = Duration::from_secs(10);
/// The link counters go to the ground stations this often, s.
const LINK_STATS_EVERY: u64 = 5;

/// Whether the companion asks the FCU for this stream (the control
/// streams and the landed state, as `to_fcu::stream_requests` sends them).
fn ours(id: u32) -> bool {
    to_fcu::CONTROL_STREAMS.contains(&id) || id == to_fcu::LANDED_STATE
}
/// The companion's messages that also go toward the FCU while a ground
/// station talks to us through it. Never its telemetry: PX4 could take the
/// end-effector's ODOMETRY for the vehicle's.
const TOWARD_FCU: [u32; 6] = [
    HEARTBEAT_DATA::ID,
    PARAM_VALUE_DATA::ID,
    COMMAND_ACK_DATA::ID,
    AUTOPILOT_VERSION_DATA::ID,
    STATUSTEXT_DATA::ID,
    FILE_TRANSFER_PROTOCOL_DATA::ID,
];

/// Where a checked frame came from, for routing it on.
struct Origin {
    link: usize,
    port: Port,
    /// From a system behind the FCU (a radio PX4 forwards).
    remote: bool,
    /// Verified-signed on a link that signs.
    verified: bool,
    /// May command (docs/security.md): verified, or on a loopback or
    /// insecure endpoint.
    trusted: bool,
}

/// What the checks found out about a frame's sender.
struct Checked {
    remote: bool,
    verified: bool,
    trusted: bool,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct LinkStats {
    pub rx: u64,
    pub tx: u64,
    /// Frames that decoded to no message of the dialect.
    pub parse_errors: u64,
    /// Addressed to a system no link has seen.
    pub unroutable: u64,
    /// A full queue to a companion service.
    pub dropped: u64,
    /// FCU stream frames not forwarded to ground stations (rate limit).
    pub thinned: u64,
    /// The vehicle's own frames arriving on a ground-station link.
    pub looped: u64,
    /// Refused by the ground-station policy (read-only peer, companion
    /// flying, a control stream).
    pub refused: u64,
    /// Over a peer's rate, or no room for a new peer.
    pub flood: u64,
    /// Frames of message ids the dialect lacks (passed on unchecked).
    pub unknown: u64,
}

pub struct Link {
    pub name: String,
    pub opened: Opened,
    pub is_fcu: bool,
    peers: PeerTable<SocketAddr>,
    /// Loopback endpoints' peers are this computer's processes.
    reach: Reach,
    /// Every peer may command (the config's explicit opt-out).
    insecure: bool,
    splitter: FrameSplitter,
    verifier: Verifier,
    /// The FCU link's check of ground stations behind the FCU (the
    /// ground-station policy and allow-list).
    remote: Option<Verifier>,
    link_id: u8,
    tlog: Option<Tlog>,
    pub stats: LinkStats,
}

impl Link {
    pub fn new(
        name: &str,
        opened: Opened,
        is_fcu: bool,
        link_id: u8,
        verifier: Verifier,
        tlog: Option<Tlog>,
    ) -> Self {
        Link {
            name: name.into(),
            opened,
            is_fcu,
            peers: PeerTable::new(MAX_PEERS, PEER_TIMEOUT.as_secs_f64()),
            reach: Reach::Network,
            insecure: false,
            splitter: FrameSplitter::default(),
            verifier,
            remote: None,
            link_id,
            tlog,
            stats: LinkStats::default(),
        }
    }

    /// Signature drops of the link, ground stations behind the FCU included.
    fn signature_counts(&self) -> aeromanip::mav::signing::SignatureCounts {
        let mut c = self.verifier.counts;
        if let Some(r) = &self.remote {
            c.unsigned += r.counts.unsigned;
            c.bad_signature += r.counts.bad_signature;
            c.replay += r.counts.replay;
            c.stale += r.counts.stale;
            c.not_allowed += r.counts.not_allowed;
        }
        c
    }

    pub fn set_remote(&mut self, v: Verifier) {
        self.remote = Some(v);
    }

    /// Who can reach the endpoint, and whether its unsigned peers command.
    pub fn set_exposure(&mut self, reach: Reach, insecure: bool) {
        self.reach = reach;
        self.insecure = insecure;
    }

    fn ports(&self, i: usize) -> Vec<Port> {
        match self.opened.kind {
            Kind::UdpIn => self.peers.addrs().map(|a| (i, *a)).collect(),
            Kind::UdpOut => self.opened.fixed.map(|a| (i, a)).into_iter().collect(),
            Kind::Serial => vec![(i, SERIAL_PEER)],
        }
    }

    /// The port a datagram from `peer` arrived on.
    fn port_of(&self, i: usize, peer: SocketAddr) -> Port {
        match (self.opened.kind, self.opened.fixed) {
            (Kind::UdpOut, Some(f)) => (i, f),
            (Kind::Serial, _) => (i, SERIAL_PEER),
            _ => (i, peer),
        }
    }

    /// Frames dropped for CRC, truncation or garbage.
    pub fn bad_frames(&self) -> u64 {
        let e = &self.splitter.errors;
        e.bad_crc + e.truncated + e.unknown_flags + self.stats.parse_errors
    }
}

/// Where the companion's own outgoing messages are queued.
pub struct Channels {
    pub commands: mpsc::Sender<CommandRequest>,
    pub targets: mpsc::Sender<TargetUpdate>,
    pub params: mpsc::Sender<super::ParamRequest>,
    pub ftp: mpsc::Sender<super::ftp_service::FtpRequest>,
}

pub struct Router {
    pub links: Vec<Link>,
    table: RouteTable<Port>,
    shared: Arc<Shared>,
    own_sys: Arc<std::sync::Mutex<u8>>,
    forward: bool,
    /// The FCU's control-rate streams toward ground stations, per id.
    /// Each ground-station peer's message rates (its endpoint's, or what it asked).
    budget: Budget<Port>,
    seconds: u64,
    out: Channels,
    key: Option<SigningKey>,
    clock: SigningClock,
    clock_file: Option<PathBuf>,
    seq: u8,
    sequencer: Sequencer<Port>,
    /// When the companion's heartbeat goes to the ground stations.
    gcs_heartbeat: GcsHeartbeat,
    /// While set, `send` holds its bytes per port instead of sending them;
    /// the next datagram to that port carries them first (`held`).
    holding: bool,
    held: Vec<(Port, Vec<u8>)>,
    state: watch::Receiver<Snapshot>,
    /// When a ground station's heartbeat last came through the FCU link.
    gcs_behind_fcu: Option<Instant>,
    started: Instant,
    /// Every link's signed streams: one table, saved to `replay_file`.
    replay: ReplayTable,
    replay_file: Option<PathBuf>,
    /// The generation last written (a write holds it), the last rendered,
    /// and whether a write failed.
    replay_saving: Arc<std::sync::Mutex<u64>>,
    replay_generation: u64,
    replay_failed: Arc<std::sync::atomic::AtomicBool>,
    /// The FCU's own address once its heartbeat is heard, and when last:
    /// the vehicle's id from anywhere else on the FCU link is a spoofer.
    fcu_port: Option<(Port, Instant)>,
    warn: Throttle,
    /// Refusal texts, per reason and port: each sender hears its reason.
    refusal_texts: Throttle<(&'static str, Port)>,
    policy: Security,
}

/// The ground-station policy's settings (docs/security.md).
#[derive(Debug, Clone, Copy, Default)]
pub struct Security {
    /// A ground station behind the FCU commands unsigned too.
    pub insecure_behind_fcu: bool,
    /// Trusted flight commands reach the FCU while the companion flies.
    pub fcu_commands_while_flying: bool,
}

fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// The saved replay table, if any; a damaged file refuses the start.
pub fn load_replay(path: &std::path::Path) -> anyhow::Result<ReplayTable> {
    match std::fs::read_to_string(path) {
        Ok(t) => ReplayTable::parse(&t).map_err(|e| {
            anyhow::anyhow!(
                "{}:{}: signing replay table is damaged: {} (remove it; replays within 60 s are then accepted once)",
                path.display(),
                e.line,
                e.why
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(ReplayTable::default()),
        Err(e) => Err(anyhow::anyhow!("{}: {e}", path.display())),
    }
}

/// The saved signing clock, if any; a damaged file refuses the start.
pub fn load_clock(path: &std::path::Path) -> anyhow::Result<u64> {
    match std::fs::read_to_string(path) {
        Ok(t) => t.trim().parse::<u64>().map_err(|_| {
            anyhow::anyhow!(
                "{}: signing timestamp file is damaged ({:?} is not a number); remove it to start from the clock",
                path.display(),
                t.trim()
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(anyhow::anyhow!("{}: {e}", path.display())),
    }
}

/// The key and what signing keeps across runs.
/// The FCU's control-rate streams toward ground stations: the default
/// rate, and each endpoint's own (by link index).
pub struct StreamRates {
    pub default_hz: f64,
    pub per_link: Vec<(usize, f64)>,
}

pub struct Signing {
    pub key: Option<SigningKey>,
    pub clock_file: Option<PathBuf>,
    pub saved_clock: u64,
    pub replay: ReplayTable,
    pub replay_file: Option<PathBuf>,
}

impl Router {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        links: Vec<Link>,
        shared: Arc<Shared>,
        own_sys: Arc<std::sync::Mutex<u8>>,
        forward: bool,
        streams: StreamRates,
        out: Channels,
        signing: Signing,
        policy: Security,
        state: watch::Receiver<Snapshot>,
    ) -> Self {
        let Signing {
            key,
            clock_file,
            saved_clock,
            replay,
            replay_file,
        } = signing;
        Router {
            links,
            table: RouteTable::default(),
            shared,
            own_sys,
            forward,
            budget: Budget::with_rates(streams.default_hz, &streams.per_link),
            seconds: 0,
            out,
            key,
            // Cover whatever was sent between the last save and the end of that run.
            clock: SigningClock::resume(saved_clock, 2 * CLOCK_SAVE_EVERY.as_micros() as u64 / 10),
            clock_file,
            seq: 0,
            sequencer: Sequencer::default(),
            gcs_heartbeat: GcsHeartbeat::default(),
            holding: false,
            held: Vec::new(),
            state,
            gcs_behind_fcu: None,
            started: Instant::now(),
            replay,
            replay_file,
            replay_saving: Arc::default(),
            replay_generation: 0,
            replay_failed: Arc::default(),
            fcu_port: None,
            warn: Throttle::new(WARN_EVERY),
            refusal_texts: Throttle::new(WARN_EVERY),
            policy,
        }
    }

    fn own(&self) -> u8 {
        *self.own_sys.lock().unwrap()
    }

    fn gcs_ports(&self) -> Vec<Port> {
        let mut v = Vec::new();
        for (i, l) in self.links.iter().enumerate() {
            if !l.is_fcu {
                v.extend(l.ports(i));
            }
        }
        v
    }

    fn fcu_ports(&self) -> Vec<Port> {
        let mut v = Vec::new();
        for (i, l) in self.links.iter().enumerate() {
            if l.is_fcu {
                v.extend(l.ports(i));
            }
        }
        v
    }

    fn all_ports(&self) -> Vec<Port> {
        let mut v = Vec::new();
        for (i, l) in self.links.iter().enumerate() {
            v.extend(l.ports(i));
        }
        v
    }

    pub async fn run(
        mut self,
        mut inbound: mpsc::Receiver<Inbound>,
        mut to_fcu: mpsc::Receiver<MavMessage>,
        mut to_gcs: mpsc::Receiver<MavMessage>,
        mut stop: watch::Receiver<bool>,
    ) {
        let mut second = tokio::time::interval(Duration::from_secs(1));
        let mut last_save = Instant::now();
        self.save_clock(true);
        for i in 0..self.links.len() {
            // udpin peers are told as they arrive (admit_peer).
            if self.links[i].insecure && self.links[i].opened.kind != Kind::UdpIn {
                let text = format!("{}: insecure, any peer commands", self.links[i].name);
                let m = aeromanip::mav::status_text(MavSeverity::MAV_SEVERITY_WARNING, &text);
                self.send_own_to_gcs(&m).await;
            }
        }
        loop {
            tokio::select! {
                Some(m) = inbound.recv() => {
                    self.on_inbound(m).await;
                    self.flush_held().await;
                }
                Some(m) = to_fcu.recv() => {
                    let f = self.own_frame(&m);
                    let ports = self.fcu_ports();
                    self.send(&ports, &f).await;
                }
                Some(m) = to_gcs.recv() => self.send_own_to_gcs(&m).await,
                _ = second.tick() => {
                    self.save_replay(false);
                    self.heartbeat().await;
                    self.seconds += 1;
                    if self.seconds % LINK_STATS_EVERY == 1 {
                        self.link_stats().await;
                    }
                    self.expire_peers();
                    for l in &mut self.links {
                        if let Some(t) = &mut l.tlog {
                            let _ = t.flush();
                        }
                    }
                    if last_save.elapsed() >= CLOCK_SAVE_EVERY {
                        last_save = Instant::now();
                        self.save_clock(false);
                    }
                }
                _ = stop.changed() => break,
            }
        }
        self.save_clock(true);
        self.save_replay(true);
        for l in &mut self.links {
            let mut decimated = 0;
            if let Some(t) = &mut l.tlog {
                let _ = t.flush();
                decimated = t.decimated;
            }
            let c = l.signature_counts();
            tracing::info!(
                link = %l.name,
                rx = l.stats.rx,
                tx = l.stats.tx,
                bad = l.bad_frames(),
                signature_rejected = c.rejected(),
                not_allowed = c.not_allowed,
                unroutable = l.stats.unroutable,
                dropped = l.stats.dropped,
                thinned = l.stats.thinned,
                looped = l.stats.looped,
                refused = l.stats.refused,
                flood = l.stats.flood,
                unknown_ids = l.stats.unknown,
                tlog_decimated = decimated,
                "link closed"
            );
        }
    }

    fn save_clock(&self, blocking: bool) {
        let (Some(path), Some(_)) = (&self.clock_file, &self.key) else {
            return;
        };
        // Never behind the wall clock: the next run starts at least here.
        let v = self.clock.last().max(timestamp_from_unix_us(unix_us()));
        let path = path.clone();
        let write = move || {
            if let Err(e) =
                super::param_service::write_atomically(&path, format!("{v}\n").as_bytes())
            {
                tracing::warn!(file = %path.display(), error = %e, "cannot save the signing timestamp");
            }
        };
        if blocking {
            write();
        } else {
            // fsync off the router: setpoints pass through here.
            tokio::task::spawn_blocking(write);
        }
    }

    /// The replay table, when it changed: off the router once a second,
    /// in place at the end.
    fn save_replay(&mut self, blocking: bool) {
        let Some(path) = self.replay_file.clone() else {
            return;
        };
        // A write that failed is tried again.
        if self.replay_failed.swap(false, Ordering::Relaxed) {
            self.replay.dirty = true;
        }
        // The last save always writes; a periodic one only what changed, and
        // not while the previous write still runs.
        if !blocking && (!self.replay.dirty || self.replay_saving.try_lock().is_err()) {
            return;
        }
        if self.replay.is_empty() && !self.replay.dirty {
            return;
        }
        self.replay_generation += 1;
        let generation = self.replay_generation;
        let text = self.replay.render();
        let (lock, failed) = (self.replay_saving.clone(), self.replay_failed.clone());
        let write = move || {
            // Writes share a temporary file: one at a time, and never an
            // older table over a newer one.
            let mut written = lock.lock().unwrap_or_else(|e| e.into_inner());
            if generation <= *written {
                return;
            }
            match super::param_service::write_atomically(&path, text.as_bytes()) {
                Ok(()) => *written = generation,
                Err(e) => {
                    failed.store(true, Ordering::Relaxed);
                    tracing::warn!(file = %path.display(), error = %e, "cannot save the signing replay table");
                }
            }
        };
        if blocking {
            write();
        } else {
            tokio::task::spawn_blocking(write);
        }
    }

    /// A warning line, at most one per reason every WARN_EVERY seconds.
    fn warn_once(&mut self, reason: &'static str) -> Option<u64> {
        self.warn.allow(reason, self.shared.now())
    }

    async fn on_inbound(&mut self, m: Inbound) {
        let now = Instant::now();
        let arrived = self.shared.now();
        let li = m.link;
        let frames = {
            let l = &mut self.links[li];
            if m.stream {
                l.splitter.push_stream(&m.bytes)
            } else {
                l.splitter.push_datagram(&m.bytes)
            }
        };
        if frames.is_empty() {
            return;
        }
        let us = unix_us();
        let sign_now = timestamp_from_unix_us(us);
        let port = self.links[li].port_of(li, m.peer);
        for f in frames {
            let Some(c) = self.check(li, port, &f, sign_now) else {
                continue;
            };
            // Only a peer that passed the checks is served, and at its rate.
            if !self.admit_peer(li, m.peer, c.verified, arrived).await {
                return;
            }
            let l = &mut self.links[li];
            // The FCU streams at control rate, and this computer's own
            // processes are the operator's: only network peers are held to one.
            if !l.is_fcu
                && l.reach == Reach::Network
                && l.opened.kind == Kind::UdpIn
                && !l.peers.take(&m.peer, arrived)
            {
                l.stats.flood += 1;
                if let Some(held) = self.warn_once("peer over its rate") {
                    tracing::warn!(link = %self.links[li].name, peer = %m.peer, held_back = held, "peer over its rate: frames dropped");
                }
                continue;
            }
            let from = Origin {
                link: li,
                port,
                remote: c.remote,
                verified: c.verified,
                trusted: c.trusted,
            };
            self.take_frame(&from, f, us, arrived, now).await;
        }
    }

    /// Signing, the allow-list and loops: whether a frame may be taken in,
    /// and how far its sender is trusted.
    fn check(&mut self, li: usize, port: Port, f: &RawFrame, sign_now: u64) -> Option<Checked> {
        let (sys, comp) = (f.system_id(), f.component_id());
        let own = self.own();
        let own_known = self.shared.view.lock().unwrap().system_id.is_some();
        let l = &mut self.links[li];
        // Another system on the FCU link is a ground station behind the
        // FCU (PX4 forwarding a radio): it is checked like one.
        let remote = l.is_fcu && own_known && sys != own;
        let verifier = match (&mut l.remote, remote) {
            (Some(v), true) => v,
            _ => &mut l.verifier,
        };
        if let Err(why) = verifier.check(f, sign_now, &mut self.replay) {
            let name = l.name.clone();
            match (self.warn_once("frame dropped"), remote) {
                (Some(held), false) => {
                    tracing::warn!(link = %name, system = sys, component = comp, msg = f.message_id(), ?why, held_back = held, "frame dropped")
                }
                (Some(held), true) => {
                    tracing::warn!(link = %name, system = sys, component = comp, msg = f.message_id(), ?why, held_back = held, "frame from behind the FCU dropped")
                }
                (None, _) => {}
            }
            return None;
        }
        let verified = f.is_signed() && verifier.policy().signs();
        let is_fcu = l.is_fcu;
        if is_fcu && !remote && own_known && !self.is_fcu_port(port) {
            if let Some(held) = self.warn_once("vehicle id elsewhere on the FCU link") {
                tracing::warn!(peer = %port.1, system = sys, component = comp, held_back = held, "the vehicle's id from another address on the FCU link: dropped");
            }
            self.links[li].stats.looped += 1;
            return None;
        }
        let l = &self.links[li];
        if !l.is_fcu
            && sys == own
            && (comp == COMPANION_COMPONENT || self.heard_on_fcu_link(own, comp))
        {
            // Our own vehicle's frames coming back on a ground-station
            // link: a loop (or a spoofer). Never forwarded, never learnt.
            let l = &mut self.links[li];
            l.stats.looped += 1;
            if l.stats.looped == 1 {
                tracing::warn!(link = %l.name, system = sys, component = comp, "vehicle frames arrive on a ground-station link (a loop?): dropped");
            }
            return None;
        }
        // Behind a loopback FCU link is an FCU on this computer (SITL) and
        // its own local ground stations.
        let trusted = verified
            || if remote {
                self.policy.insecure_behind_fcu || l.reach == Reach::Loopback
            } else {
                l.insecure || l.reach == Reach::Loopback
            };
        Some(Checked {
            remote,
            verified,
            trusted,
        })
    }

    /// A checked frame: logged, into the FCU view, to the companion's
    /// services, and on to the other links.
    async fn take_frame(
        &mut self,
        from: &Origin,
        f: RawFrame,
        us: u64,
        arrived: f64,
        now: Instant,
    ) {
        let (li, remote) = (from.link, from.remote);
        let (sys, comp) = (f.system_id(), f.component_id());
        self.sequencer.arrived((sys, comp), f.sequence());

        if MavMessage::default_message_from_id(f.message_id()).is_none() {
            self.take_unknown(from, f, us, arrived).await;
            return;
        }
        let f = if f.is_signed() { f.stripped() } else { f };
        let l = &mut self.links[li];
        let is_fcu = l.is_fcu;
        l.stats.rx += 1;
        let msg = match f.decode() {
            Ok(m) => m,
            Err(_) => {
                l.stats.parse_errors += 1;
                return;
            }
        };
        let setup_signing = matches!(msg, MavMessage::SETUP_SIGNING(_));
        if let (Some(t), false) = (&mut l.tlog, setup_signing) {
            // SETUP_SIGNING carries a secret key: never written down.
            let _ = t.write_frame(us, arrived, &f, false);
        }
        // The vehicle's own frames only: a forwarded heartbeat of another
        // system must not become "the FCU".
        if is_fcu && !remote {
            self.observe_fcu(&f, &msg, arrived);
        }
        let own = self.own();
        if is_fcu && !remote && self.shared.view.lock().unwrap().system_id.is_some() {
            // The vehicle lives on the FCU link only, whatever was
            // heard elsewhere before its first heartbeat.
            self.table.claim(sys, comp, from.port);
            if matches!(msg, MavMessage::HEARTBEAT(_)) {
                self.fcu_port = Some((from.port, now));
                self.heartbeat_before_fcus().await;
            }
        } else if !(sys == own && comp == COMPANION_COMPONENT) {
            self.table.learn(sys, comp, from.port);
        }
        let target = match (msg.target_system_id(), msg.target_component_id()) {
            (Some(s), c) => Some((s, c.unwrap_or(0))),
            (None, _) => None,
        };
        let only_ours = target == Some((own, COMPANION_COMPONENT));
        // A ground station is heard by its heartbeat, as PX4 counts one
        // (not by a radio's RADIO_STATUS or a script's commands).
        if let MavMessage::HEARTBEAT(h) = &msg {
            let gcs = h.mavtype == MavType::MAV_TYPE_GCS;
            if gcs && from.trusted && (!is_fcu || remote) {
                *self.shared.gcs_heard.lock().unwrap() = Some(arrived);
            }
            if gcs && remote {
                // PX4 forwarding a telemetry radio to its companion port.
                if self.gcs_behind_fcu.is_none() {
                    tracing::info!(
                        system = sys,
                        component = comp,
                        "a ground station is heard through the FCU link: serving it there too"
                    );
                }
                self.gcs_behind_fcu = Some(now);
            }
        }
        if setup_signing && (!is_fcu || remote) {
            // Keys are set on the companion's disk (`aeromanip keygen`):
            // refused, said to the sender and counted, never silently.
            self.links[li].stats.refused += 1;
            let why = Refusal::SetupSigning;
            self.refuse(&msg, why, (sys, comp), from.port).await;
            return;
        }
        // The vehicle's own messages are not requests to us.
        if (!is_fcu || remote) && self.serve(&msg, target, (sys, comp), from).await {
            // Refused (and answered) once: not forwarded to be refused again.
            return;
        }
        if !self.forward || only_ours || setup_signing {
            return;
        }
        self.forward(from, &f, &msg, target).await;
    }

    /// A frame of a message id this dialect lacks: not decoded, not served,
    /// logged and passed on as it came (as MAVLink routers do) to the other
    /// links that do not sign: its CRC cannot be redone without the id's
    /// CRC_EXTRA, so it can be neither signed nor stripped of a signature.
    /// From a ground station, only if the sender may command.
    async fn take_unknown(&mut self, from: &Origin, f: RawFrame, us: u64, arrived: f64) {
        let li = from.link;
        let l = &mut self.links[li];
        l.stats.rx += 1;
        l.stats.unknown += 1;
        if let Some(t) = &mut l.tlog {
            let _ = t.write_frame(us, arrived, &f, false);
        }
        let from_vehicle = l.is_fcu && !from.remote;
        if !self.forward || f.is_signed() || !(from_vehicle || from.trusted) {
            l.stats.dropped += 1;
            return;
        }
        // What it does is unknown: toward the FCU it is a flight message
        // (gcs_policy's Flight class), kept from the FCU while we fly.
        let flying = self.state.borrow().state.streams();
        let to_fcu = from_vehicle || !flying || self.policy.fcu_commands_while_flying;
        let dests: Vec<Port> = self
            .table
            .destinations(Some(from.port), None, &self.all_ports())
            .into_iter()
            .filter(|(lj, _)| *lj != li && self.links[*lj].verifier.policy() == Policy::Off)
            .filter(|(lj, _)| to_fcu || !self.links[*lj].is_fcu)
            .collect();
        self.send(&dests, &f).await;
    }

    /// A frame of the vehicle's own on the FCU link, into the FCU view;
    /// `arrived` is when its datagram was taken in (the daemon's clock).
    fn observe_fcu(&self, f: &RawFrame, msg: &MavMessage, arrived: f64) {
        let sample = {
            let mut v = self.shared.view.lock().unwrap();
            let first = v.system_id.is_none();
            let s = v.update(&f.header(), msg, arrived);
            if first && v.system_id.is_some() {
                let sys = f.system_id();
                tracing::info!(system = sys, "FCU heartbeat: vehicle system id learnt");
                *self.own_sys.lock().unwrap() = sys;
            }
            s
        };
        if sample {
            self.shared.sample.notify_one();
        }
    }

    /// Route a checked frame on to the other links.
    async fn forward(
        &mut self,
        from: &Origin,
        f: &RawFrame,
        msg: &MavMessage,
        target: Option<(u8, u8)>,
    ) {
        let li = from.link;
        let is_fcu = self.links[li].is_fcu;
        let mut dests = self
            .table
            .destinations(Some(from.port), target, &self.all_ports());
        if dests.is_empty() && target.is_some_and(|(s, _)| s != 0) {
            self.links[li].stats.unroutable += 1;
            return;
        }
        // No laundering: a frame that was not verified-signed (or from
        // the FCU) is not signed by us into a link that requires signing.
        if !((is_fcu && !from.remote) || from.verified) {
            let before = dests.len();
            dests.retain(|(lj, _)| self.links[*lj].verifier.policy() != Policy::Require);
            self.links[li].stats.dropped += (before - dests.len()) as u64;
        }
        // Anything not from the FCU itself (a ground station, or another
        // system on the FCU link) meets the policy on its way to the FCU.
        if (!is_fcu || from.remote) && dests.iter().any(|(lj, _)| self.links[*lj].is_fcu) {
            let flying = self.state.borrow().state.streams();
            let sender = Sender {
                trusted: from.trusted,
            };
            let verdict = gcs_policy::to_fcu(
                msg,
                sender,
                flying,
                self.policy.fcu_commands_while_flying,
                ours,
            );
            if let Err(why) = verdict {
                dests.retain(|(lj, _)| !self.links[*lj].is_fcu);
                if why != Refusal::Quiet {
                    self.links[li].stats.refused += 1;
                }
                self.refuse(msg, why, (f.system_id(), f.component_id()), from.port)
                    .await;
            }
        }
        self.send(&dests, f).await;
    }

    /// Whether the vehicle may speak from `port`: the address its heartbeat
    /// comes from, or any while none has come for 3 s (an FCU restarted on
    /// another port is taken again).
    fn is_fcu_port(&self, port: Port) -> bool {
        match self.fcu_port {
            Some((p, t)) => p == port || t.elapsed() > Duration::from_secs(3),
            None => true,
        }
    }

    /// Whether (sys, comp) has been heard on the FCU link.
    fn heard_on_fcu_link(&self, sys: u8, comp: u8) -> bool {
        let fcu = self.fcu_ports();
        self.table
            .ports_of(sys, comp)
            .iter()
            .any(|p| fcu.contains(p))
    }

    /// Remember a udpin peer (after its first good frame); false when the
    /// link has no room for it. A signed newcomer may take an unsigned
    /// peer's place; a silent peer's place goes to anyone.
    async fn admit_peer(&mut self, li: usize, peer: SocketAddr, signed: bool, now: f64) -> bool {
        let l = &mut self.links[li];
        if l.opened.kind != Kind::UdpIn {
            return true;
        }
        match l.peers.admit(&peer, signed, now) {
            Admission::Known => return true,
            Admission::Full => {
                l.stats.flood += 1;
                if let Some(held) = self.warn_once("no room for a peer") {
                    tracing::warn!(link = %self.links[li].name, peer = %peer, signed, held_back = held, "no room for a new peer: dropped");
                }
                return false;
            }
            Admission::Evicted(old) => {
                tracing::info!(link = %l.name, peer = %peer, evicted = %old, signed, "new peer, in an older one's place");
                self.table.forget_port((li, old));
                self.sequencer.forget((li, old));
                self.budget.forget((li, old));
            }
            Admission::New => tracing::info!(link = %l.name, peer = %peer, signed, "new peer"),
        }
        if self.links[li].insecure {
            let text = format!("{}: insecure, any peer commands", self.links[li].name);
            tracing::warn!(link = %self.links[li].name, "insecure endpoint: a new peer may command the vehicle unsigned");
            let m = aeromanip::mav::status_text(MavSeverity::MAV_SEVERITY_WARNING, &text);
            self.send_own_to_gcs(&m).await;
        }
        true
    }

    /// A ground station's message the policy stops: a command to the
    /// companion is answered DENIED, to the port it came from only (its
    /// sender id could be anyone's); the reason goes there in a STATUSTEXT,
    /// and to the log, at most once per reason every WARN_EVERY seconds.
    async fn refuse(&mut self, msg: &MavMessage, why: Refusal, to: (u8, u8), port: Port) {
        if why == Refusal::Quiet {
            return;
        }
        let command = gcs_policy::command(msg).map(|(c, _, _)| c);
        // Only the addressed component answers a command: one for the FCU
        // (or for everybody) gets no COMMAND_ACK from us, only the reason.
        let ours = msg.target_component_id() == Some(COMPANION_COMPONENT);
        if let (Some(command), true) = (command, ours) {
            let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command,
                result: MavResult::MAV_RESULT_DENIED,
                progress: 0,
                result_param2: 0,
                target_system: to.0,
                target_component: to.1,
            });
            let f = self.own_frame(&ack);
            self.send(&[port], &f).await;
        }
        let what = gcs_policy::what(msg);
        if let Some(held) = self.warn_once(why.reason()) {
            tracing::warn!(from = ?to, port = %port.1, message = %what, reason = why.reason(), held_back = held, "ground-station message refused");
        }
        // The reason to each sender once per period: a retrying operator
        // hears it even while a flood elsewhere has the same reason.
        let now = self.shared.now();
        if self
            .refusal_texts
            .allow((why.reason(), port), now)
            .is_some()
        {
            let text =
                aeromanip::mav::status_text(MavSeverity::MAV_SEVERITY_WARNING, &why.text(&what));
            let f = self.own_frame(&text);
            self.send(&[port], &f).await;
        }
    }

    /// A peer's SET_MESSAGE_INTERVAL for itself: taken (ACCEPTED) or not
    /// (DENIED, with the reason in a STATUSTEXT to it).
    async fn pace(&mut self, msg: &MavMessage, from: (u8, u8), port: Port) {
        let (p1, p2) = match msg {
            MavMessage::COMMAND_LONG(c) => (c.param1, c.param2),
            MavMessage::COMMAND_INT(c) => (c.param1, c.param2),
            _ => return,
        };
        let (result, text) = match stream_budget::parse_request(p1, p2) {
            Ok((id, asked)) => {
                self.budget.ask(port, id, asked);
                tracing::info!(peer = %port.1, message = id, interval_us = p2, "a ground station's rate for a message");
                (MavResult::MAV_RESULT_ACCEPTED, None)
            }
            Err(stream_budget::Refused::NotAnId) => (
                MavResult::MAV_RESULT_DENIED,
                Some(format!("SET_MESSAGE_INTERVAL: {p1} is no message id")),
            ),
            Err(stream_budget::Refused::BadInterval) => (
                MavResult::MAV_RESULT_DENIED,
                Some(format!("SET_MESSAGE_INTERVAL: {p2} us is no interval")),
            ),
        };
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            result,
            progress: 0,
            result_param2: 0,
            target_system: from.0,
            target_component: from.1,
        });
        let f = self.own_frame(&ack);
        self.send(&[port], &f).await;
        if let Some(t) = text {
            let m = aeromanip::mav::status_text(MavSeverity::MAV_SEVERITY_WARNING, &t);
            let f = self.own_frame(&m);
            self.send(&[port], &f).await;
        }
    }

    /// Hand what is addressed to the companion to its services; true when
    /// the policy refused it.
    async fn serve(
        &mut self,
        msg: &MavMessage,
        target: Option<(u8, u8)>,
        from: (u8, u8),
        origin: &Origin,
    ) -> bool {
        let li = origin.link;
        let own = self.own();
        let to_us = |t: Option<(u8, u8)>, all_ok: bool| match t {
            Some((s, c)) => {
                (s == own || s == 0) && (c == COMPANION_COMPONENT || (all_ok && c == 0))
            }
            None => false,
        };
        // A ground station behind the FCU asking for a message that never
        // goes that way is told no, not ACCEPTED and sent nothing.
        let request = match msg {
            MavMessage::COMMAND_LONG(c) => Some((c.command, c.param1)),
            MavMessage::COMMAND_INT(c) => Some((c.command, c.param1)),
            _ => None,
        };
        // SET_MESSAGE_INTERVAL to the companion from a ground-station peer:
        // that peer's own budget, whoever sends the message (docs/mavlink.md).
        if let (Some((MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, _)), true, false) =
            (request, to_us(target, false), self.links[li].is_fcu)
        {
            self.pace(msg, from, origin.port).await;
            return true;
        }
        if let Some((MavCmd::MAV_CMD_REQUEST_MESSAGE, id)) = request {
            let sent_there = id.fract() == 0.0 && TOWARD_FCU.contains(&(id as u32));
            if to_us(target, false) && self.links[li].is_fcu && !sent_there {
                self.refuse(msg, Refusal::NotThatWay(id), from, origin.port)
                    .await;
                return true;
            }
        }
        let for_us = match msg {
            MavMessage::COMMAND_LONG(_)
            | MavMessage::COMMAND_INT(_)
            | MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)
            | MavMessage::SET_ATTITUDE_TARGET(_) => to_us(target, false),
            MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_SET(_) => to_us(target, true),
            _ => false,
        };
        let sender = Sender {
            trusted: origin.trusted,
        };
        if let (true, Err(why)) = (for_us, gcs_policy::to_companion(msg, sender)) {
            self.links[li].stats.refused += 1;
            self.refuse(msg, why, from, origin.port).await;
            return true;
        }
        let full = match msg {
            MavMessage::COMMAND_LONG(c) if to_us(target, false) => self
                .out
                .commands
                .try_send(CommandRequest {
                    cmd: c.clone(),
                    from,
                    reply: None,
                    int: false,
                })
                .is_err(),
            MavMessage::COMMAND_INT(c) if to_us(target, false) => {
                let long = aeromanip::mav::command_int_as_long(c);
                self.out
                    .commands
                    .try_send(CommandRequest {
                        cmd: long,
                        from,
                        reply: None,
                        int: true,
                    })
                    .is_err()
            }
            MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_SET(_)
                if to_us(target, true) =>
            {
                self.out
                    .params
                    .try_send(super::ParamRequest {
                        msg: msg.clone(),
                        from,
                        done: None,
                    })
                    .is_err()
            }
            MavMessage::FILE_TRANSFER_PROTOCOL(f) if to_us(target, false) => self
                .out
                .ftp
                .try_send(super::ftp_service::FtpRequest {
                    payload: f.payload,
                    from,
                    trusted: origin.trusted,
                })
                .is_err(),
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::SET_ATTITUDE_TARGET(_)
                if to_us(target, false) =>
            {
                self.out
                    .targets
                    .try_send(TargetUpdate {
                        msg: msg.clone(),
                        from,
                    })
                    .is_err()
            }
            _ => false,
        };
        if full {
            self.links[li].stats.dropped += 1;
        }
        false
    }

    fn own_frame(&mut self, m: &MavMessage) -> RawFrame {
        let h = MavHeader {
            system_id: u32::from(self.own()),
            component_id: COMPANION_COMPONENT,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        encode_frame(h, m)
    }

    /// The companion's own messages: to the addressed ground station, else
    /// to all of them. Telemetry never goes to the FCU; the protocol
    /// messages do when a ground station talks to us through it.
    async fn send_own_to_gcs(&mut self, m: &MavMessage) {
        let f = self.own_frame(m);
        let mut gcs = self.gcs_ports();
        let protocol = TOWARD_FCU.contains(&m.message_id());
        let behind = self
            .gcs_behind_fcu
            .is_some_and(|t| t.elapsed() < PEER_TIMEOUT);
        if protocol && behind {
            gcs.extend(self.fcu_ports());
        }
        let ports = match (m.target_system_id(), m.target_component_id()) {
            (Some(s), c) if s != 0 => {
                self.table
                    .destinations(None, Some((s, c.unwrap_or(0))), &gcs)
            }
            _ => gcs,
        };
        self.send(&ports, &f).await;
    }

    /// Send one (unsigned) frame to ports: logged once per link as it came,
    /// renumbered in each peer's sequence for its sender, signed per link.
    async fn send(&mut self, ports: &[Port], f: &RawFrame) {
        let us = unix_us();
        let now = self.shared.now();
        let from = (f.system_id(), f.component_id());
        let id = f.message_id();
        let class = match (from == (self.own(), COMPANION_COMPONENT), id) {
            (true, SET_ATTITUDE_TARGET) => Class::Setpoint,
            (true, _) => Class::Own,
            (false, _) => Class::Forwarded,
        };
        // An addressed frame (an answer) is never held back. Only frames for a
        // ground station are looked at (not the setpoints to the FCU). Ours
        // held for the FCU's heartbeat goes with it, or not at all: it must
        // not take the HEARTBEAT budget the FCU's needs.
        let paced = !self.holding
            && ports.iter().any(|p| !self.links[p.0].is_fcu)
            && MavMessage::default_message_from_id(id).is_some()
            && f.decode()
                .is_ok_and(|m| m.target_system_id().is_none_or(|s| s == 0));
        let instance = stream_budget::instance(id, f.payload());
        let mut logged: Vec<usize> = Vec::new();
        for &port in ports {
            let li = port.0;
            if paced && !self.links[li].is_fcu && !self.budget.pass(port, id, instance, now) {
                self.links[li].stats.thinned += 1;
                // Ours held for this frame would go alone, and be the latest.
                self.held.retain(|(p, _)| *p != port);
                continue;
            }
            let bytes = self.frame_for(port, f, us);
            if !logged.contains(&li) {
                logged.push(li);
                if let Some(t) = &mut self.links[li].tlog {
                    let _ = t.write_frame(us, now, f, true);
                }
            }
            if self.holding {
                self.held.push((port, bytes));
                continue;
            }
            let bytes = self.join_held(port, bytes);
            let l = &mut self.links[li];
            if l.opened.tx.send(&bytes, port.1, class).await {
                l.stats.tx += 1;
            } else {
                l.stats.dropped += 1;
            }
        }
    }

    /// The frame's bytes for one port: renumbered in that peer's sequence
    /// for its sender, signed for that link.
    fn frame_for(&mut self, port: Port, f: &RawFrame, us: u64) -> Vec<u8> {
        // An unknown message's CRC cannot be redone: it goes as it came.
        let known = MavMessage::default_message_from_id(f.message_id()).is_some();
        let seq = if known {
            self.sequencer
                .next(port, (f.system_id(), f.component_id()), f.sequence())
        } else {
            f.sequence()
        };
        let renumbered;
        let g = if seq == f.sequence() {
            f
        } else {
            renumbered = f.with_sequence(seq);
            &renumbered
        };
        match (&self.key, self.links[port.0].verifier.policy()) {
            (Some(k), p) if p != Policy::Off => {
                let ts = self.clock.next(timestamp_from_unix_us(us));
                k.sign(g, self.links[port.0].link_id, ts).bytes
            }
            _ => g.bytes.clone(),
        }
    }

    /// Bytes held for `port` (ours, ahead of the FCU's heartbeat) go first,
    /// in the same datagram.
    fn join_held(&mut self, port: Port, bytes: Vec<u8>) -> Vec<u8> {
        match self.held.iter().position(|(p, _)| *p == port) {
            Some(i) => {
                let (_, mut first) = self.held.swap_remove(i);
                first.extend_from_slice(&bytes);
                self.links[port.0].stats.tx += 1;
                first
            }
            None => bytes,
        }
    }

    /// The companion's heartbeat, each second: to the FCU, and to the
    /// ground stations only while the FCU's is missing (`heartbeat_cadence`).
    async fn heartbeat(&mut self) {
        let f = self.own_frame(&self.own_heartbeat());
        let mut ports = self.fcu_ports();
        if self.gcs_heartbeat.on_timer(Instant::now()) {
            ports.extend(self.gcs_ports());
        }
        self.send(&ports, &f).await;
    }

    /// Called as the FCU's heartbeat arrives, before it is forwarded: ours
    /// goes in the same datagram, just ahead, so that a ground station that
    /// has read all that arrived never has ours as the latest.
    async fn heartbeat_before_fcus(&mut self) {
        if self.gcs_heartbeat.before_fcus(Instant::now()) {
            let f = self.own_frame(&self.own_heartbeat());
            let ports = self.gcs_ports();
            self.holding = true;
            self.send(&ports, &f).await;
            self.holding = false;
        }
    }

    /// Held bytes that no forwarded frame took (a port the FCU's heartbeat
    /// does not go to) go on their own.
    async fn flush_held(&mut self) {
        for (port, bytes) in std::mem::take(&mut self.held) {
            let l = &mut self.links[port.0];
            if l.opened.tx.send(&bytes, port.1, Class::Own).await {
                l.stats.tx += 1;
            } else {
                l.stats.dropped += 1;
            }
        }
    }

    fn own_heartbeat(&self) -> MavMessage {
        let s = *self.state.borrow();
        let status = if s.state.streams() {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        // The FCU hears it too: ArduPilot's companion watch
        // (scripts/ardupilot/companion_watch.lua) lands on its silence, and
        // PX4 lists the onboard computer among its link's components.
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: aeromanip::flight::telemetry::state_number(s.state) as u32,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: status,
            mavlink_version: 3,
        })
    }

    /// Per-link counters as NAMED_VALUE_INT `L<i>RX`, `L<i>TX`, `L<i>BAD`,
    /// `L<i>SIG`, `L<i>DROP`, `L<i>POL`, `L<i>FLOOD`, `L<i>UNK` (and
    /// `L<i>STALE` on a serial line), every
    /// LINK_STATS_EVERY seconds.
    async fn link_stats(&mut self) {
        let ms = self.started.elapsed().as_millis() as u32;
        let mut vals = Vec::new();
        for (i, l) in self.links.iter().enumerate() {
            let c = l.signature_counts();
            vals.push((format!("L{i}RX"), l.stats.rx));
            vals.push((format!("L{i}TX"), l.stats.tx));
            vals.push((format!("L{i}BAD"), l.bad_frames()));
            vals.push((format!("L{i}SIG"), c.rejected()));
            vals.push((
                format!("L{i}DROP"),
                l.stats.unroutable + l.stats.dropped + l.stats.looped + c.not_allowed,
            ));
            // Setpoints a serial line's queue let a newer one replace.
            if let super::link::LinkTx::Serial(q) = &l.opened.tx {
                vals.push((format!("L{i}STALE"), q.stale()));
            }
            vals.push((format!("L{i}POL"), l.stats.refused));
            vals.push((format!("L{i}FLOOD"), l.stats.flood));
            vals.push((format!("L{i}UNK"), l.stats.unknown));
        }
        for (name, v) in vals {
            let m = MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA {
                time_boot_ms: ms,
                value: v.min(i32::MAX as u64) as i32,
                name: name.as_str().into(),
            });
            self.send_own_to_gcs(&m).await;
        }
    }

    fn expire_peers(&mut self) {
        let now = self.shared.now();
        for (i, l) in self.links.iter_mut().enumerate() {
            for a in l.peers.expire(now) {
                tracing::info!(link = %l.name, peer = %a, "peer silent: forgotten");
                self.table.forget_port((i, a));
                self.sequencer.forget((i, a));
                self.budget.forget((i, a));
            }
        }
    }
}
