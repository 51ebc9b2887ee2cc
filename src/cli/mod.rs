//! Sub-commands. Output is machine-readable (JSON lines, CSV); diagnostics go
//! to stderr. Exit codes: 0 success, 1 the trajectory cannot be tracked or
//! flown, 2 bad input or configuration.

mod check;
mod daemon;
mod keygen;
mod kin;
mod track;

use aeromanip::config::TrackerMethod;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;

pub const EXIT_NOT_FLYABLE: u8 = 1;
pub const EXIT_BAD_INPUT: u8 = 2;

#[derive(Debug, Parser)]
#[command(
    name = "aeromanip",
    version,
    about = "Companion-computer software for a quadrotor with a 2-link arm"
)]
pub struct Cli {
    /// Vehicle configuration (TOML); the embedded config/pelican.toml if omitted.
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Forward kinematics: q -> end-effector pose (JSON lines on stdin without --q).
    Fk {
        /// x,y,z,psi,theta,phi,th1,th2 (m, rad).
        #[arg(long, allow_hyphen_values = true)]
        q: Option<String>,
    },
    /// Inverse kinematics of single poses, JSON lines on stdin.
    Ik,
    /// Run the IK tracker over a trajectory and write a CSV.
    IkTrack {
        #[command(flatten)]
        run: TrackArgs,
        /// CSV output path.
        #[arg(long)]
        out: PathBuf,
    },
    /// Validate a trajectory (reachability, joint limits, tilt, thrust) without writing anything.
    DryRun {
        #[command(flatten)]
        run: TrackArgs,
    },
    /// The companion daemon: FCU link, GCS link, servos, control loop.
    Run(daemon::RunArgs),
    /// One command: the SITL, the daemon against it, a whole flight, metrics.
    Demo(daemon::DemoArgs),
    /// The companion's MAVLink parameters with this configuration's defaults (Markdown).
    Params,
    /// Validate a vehicle configuration, its gains and trajectories (planned
    /// as `run` would), and probe the FCU link and the servo port, without
    /// flying. One JSON line per check; exit 1 if one fails.
    Check(check::CheckArgs),
    /// A MAVLink 2 signing key: writes the key file (0600), prints the
    /// passphrase and how to give it to MAVProxy, QGC and pymavlink.
    Keygen {
        /// The key file to write.
        #[arg(long)]
        out: PathBuf,
        /// Use this passphrase (e.g. one the ground station has) instead of a random one.
        #[arg(long)]
        passphrase: Option<String>,
        /// Replace an existing key file.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Trajectory file (config/trajectories/*.toml).
    #[arg(long)]
    pub trajectory: PathBuf,
    /// Replay factor; overrides the file's `speed`.
    #[arg(long)]
    pub speed: Option<f64>,
    /// How the tracker differentiates; overrides ik.method.
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// Tracker step, s; overrides ik.dt.
    #[arg(long)]
    pub dt: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
pub enum MethodArg {
    Paper,
    Exact,
    /// The exact planner: σ over the whole trajectory at once
    /// (`aeromanip::planner`); dry-run also finds the highest speed.
    Bvp,
}

impl MethodArg {
    /// The step-by-step tracker's method (None: the planner).
    pub fn tracker(self) -> Option<TrackerMethod> {
        match self {
            MethodArg::Paper => Some(TrackerMethod::Paper),
            MethodArg::Exact => Some(TrackerMethod::Exact),
            MethodArg::Bvp => None,
        }
    }
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // Needs no configuration (and is how a refused one gets its key).
    if let Command::Keygen {
        out,
        passphrase,
        force,
    } = &cli.command
    {
        return keygen::keygen(out, passphrase.as_deref(), *force);
    }
    let cfg = crate::files::config(cli.config.as_deref())?;
    match cli.command {
        Command::Fk { q } => kin::fk(&cfg, q.as_deref()),
        Command::Ik => kin::ik(&cfg),
        Command::IkTrack { run, out } => track::ik_track(&cfg, &run, Some(&out)),
        Command::DryRun { run } => track::ik_track(&cfg, &run, None),
        Command::Run(a) => daemon::run(cfg, &cli.config, &a),
        Command::Demo(a) => daemon::demo(cfg, &cli.config, &a),
        Command::Params => daemon::params(cfg, &cli.config),
        Command::Check(a) => check::check(cfg, &cli.config, &a),
        Command::Keygen { .. } => unreachable!("handled before the configuration"),
    }
}
