//! The SSC-32 serial port, on a thread of its own (blocking I/O): writes the
//! moves it is given, polls QP at 2 Hz to know the board is alive (only a
//! whole, plausible reply counts: `ssc32::poll_monitor`), and holds the arm
//! where it is when told to stop.

use aeromanip::ssc32::poll_monitor::{reply_window, PollCounts, PollMonitor};
use aeromanip::ssc32::{encode, Command};
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub struct ServoPort {
    pub tx: mpsc::Sender<Command>,
    pub alive: Arc<AtomicBool>,
    /// Moves handled (written, or dropped with the port closed): lockstep
    /// waits for it so that a move reaches the port before the tick's answer.
    pub handled: Arc<AtomicU64>,
    /// Moves written to the port.
    pub written: Arc<AtomicU64>,
    /// What the polls found (telemetry `SERVO_BAD`, `SERVO_MISS`).
    pub polls: Arc<Mutex<PollCounts>>,
    pub handle: std::thread::JoinHandle<()>,
}

/// Open `path` and serve it until the sender is dropped.
pub fn spawn(path: String, baud: u32, channels: Vec<u8>) -> ServoPort {
    let (tx, rx) = mpsc::channel::<Command>();
    let alive = Arc::new(AtomicBool::new(false));
    let flag = alive.clone();
    let handled = Arc::new(AtomicU64::new(0));
    let count = handled.clone();
    let written = Arc::new(AtomicU64::new(0));
    let wrote = written.clone();
    let polls = Arc::new(Mutex::new(PollCounts::default()));
    let poll_counts = polls.clone();
    let handle = std::thread::spawn(move || {
        let clock = Instant::now();
        let mut monitor = PollMonitor::new(channels.len(), reply_window(baud, channels.len()));
        let mut port: Option<Box<dyn serialport::SerialPort>> = None;
        let mut last_poll = Instant::now() - Duration::from_secs(10);
        let mut last_try = Instant::now() - Duration::from_secs(10);
        loop {
            if port.is_none() && last_try.elapsed() > Duration::from_millis(500) {
                last_try = Instant::now();
                match serialport::new(&path, baud)
                    .timeout(Duration::from_millis(1))
                    .open()
                {
                    Ok(p) => {
                        tracing::info!(port = %path, baud, "servo controller port open");
                        port = Some(p);
                    }
                    Err(e) => tracing::debug!(port = %path, error = %e, "servo port not open yet"),
                }
            }
            // Take everything queued; only the newest move matters (a stale
            // target is never sent after a fresher one).
            let mut latest = match rx.recv_timeout(Duration::from_millis(5)) {
                Ok(c) => Some(c),
                Err(mpsc::RecvTimeoutError::Timeout) => None,
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            };
            let mut closed = false;
            loop {
                match rx.try_recv() {
                    Ok(c) => latest = Some(c),
                    Err(mpsc::TryRecvError::Empty) => break,
                    Err(mpsc::TryRecvError::Disconnected) => {
                        closed = true;
                        break;
                    }
                }
            }
            if let (Some(cmd), Some(p)) = (latest.as_ref(), port.as_mut()) {
                match p.write_all(&encode(cmd)) {
                    Ok(()) => {
                        wrote.fetch_add(1, Ordering::Release);
                        if let Command::Move { moves, .. } = cmd {
                            for m in moves {
                                if let Some(i) = channels.iter().position(|&c| c == m.channel) {
                                    monitor.target(i, m.pulse_us);
                                }
                            }
                        }
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "servo write failed; reopening");
                        port = None;
                    }
                }
            }
            if latest.is_some() {
                count.fetch_add(1, Ordering::Release);
            }
            if let Some(p) = port.as_mut() {
                let polled =
                    poll_and_read(p.as_mut(), &mut monitor, &mut last_poll, &channels, clock);
                if let Err(e) = polled {
                    tracing::warn!(error = %e, "servo line failed; reopening");
                    port = None;
                }
            }
            // A line that failed is silent now, not after the poll's timeout.
            let answering = port.is_some() && monitor.answering(clock.elapsed().as_secs_f64());
            flag.store(answering, Ordering::Relaxed);
            *poll_counts.lock().unwrap() = monitor.counts();
            if closed {
                break;
            }
        }
        tracing::info!("servo port closed");
    });
    ServoPort {
        tx,
        alive,
        handled,
        written,
        polls,
        handle,
    }
}

/// A QP poll when one is due, and whatever the board said. An I/O error,
/// or the end of the line (a hung-up tty reads 0 bytes), means the port
/// must be opened again: a USB adapter unplugged and back comes up anew.
fn poll_and_read(
    p: &mut dyn serialport::SerialPort,
    monitor: &mut PollMonitor,
    last_poll: &mut Instant,
    channels: &[u8],
    clock: Instant,
) -> std::io::Result<()> {
    if last_poll.elapsed() > Duration::from_millis(500) {
        *last_poll = Instant::now();
        p.write_all(&encode(&Command::QueryPulse {
            channels: channels.to_vec(),
        }))?;
        monitor.polled(clock.elapsed().as_secs_f64());
    }
    let mut buf = [0u8; 64];
    match p.read(&mut buf) {
        Ok(0) => Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            "the line hung up",
        )),
        Ok(n) => {
            monitor.received(clock.elapsed().as_secs_f64(), &buf[..n]);
            Ok(())
        }
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
            ) =>
        {
            Ok(())
        }
        Err(e) => Err(e),
    }
}
