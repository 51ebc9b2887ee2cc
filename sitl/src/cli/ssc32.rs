//! `aeromanip-sitl ssc32`: only the emulated SSC-32 on a pty, for a daemon
//! flying another FCU (PX4 SITL) that still needs its servo line.

use super::Failure;
use aeromanip_sitl::live::{install_signals, stopping};
use aeromanip_sitl::pty::Pty;
use aeromanip_sitl::ssc32_board::Board;
use anyhow::Context;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// Where the pty's slave is linked (the daemon's --servo-port).
    #[arg(long)]
    link: PathBuf,
}

/// The board's step, s (the servo rate is 50 Hz; replies come within it).
const STEP: f64 = 0.002;

pub fn run(a: Args) -> Result<(), Failure> {
    install_signals();
    let pty = Pty::open(&a.link).context("the SSC-32's pty")?;
    eprintln!(
        "ssc32: {} -> {}",
        a.link.display(),
        pty.slave_path.display()
    );
    let mut board = Board::default();
    let mut buf = vec![0u8; 4096];
    let mut last = Instant::now();
    while !stopping() {
        let n = pty.read_available(&mut buf);
        if n > 0 {
            let reply = board.input(&buf[..n]);
            if !reply.is_empty() {
                pty.write_all(&reply);
            }
        }
        let now = Instant::now();
        board.advance((now - last).as_secs_f64());
        last = now;
        std::thread::sleep(Duration::from_secs_f64(STEP));
    }
    eprintln!(
        "ssc32: {} commands, {} malformed",
        board.commands,
        board.malformed()
    );
    Ok(())
}
