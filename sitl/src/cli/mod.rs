//! Command-line front end.

mod open_loop;
mod plan_compare;
mod progress;
mod run;
mod sampling;
mod score;
mod sim;
mod ssc32;
mod sweep;
mod sweep_merge;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "aeromanip-sitl",
    version,
    about = "Simulated quadrotor-arm for aeromanip"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Integrate the plant under tabulated inputs (for checks against other tools).
    OpenLoop(open_loop::Args),
    /// The live SITL: a PX4-like FCU over MAVLink/UDP and an SSC-32 on a pty.
    Run(run::Args),
    /// The paper's section VII scenario, closed loop, offline.
    Sim(sim::SimArgs),
    /// The scenario flown many times against perturbed plants, in parallel.
    Sweep(sweep::Args),
    /// Merge the sweep.json files of a sharded sweep into the whole sweep.
    SweepMerge(sweep_merge::Args),
    /// The quasi-static tracker against the exact planner on one trajectory.
    PlanCompare(plan_compare::Args),
    /// The control rate below which each loop of a tuning goes unstable.
    Sampling(sampling::Args),
    /// Score a live flight: ground truth against the daemon's references.
    Score(score::Args),
    /// Only the emulated SSC-32 on a pty (the daemon flying another FCU).
    Ssc32(ssc32::Args),
}

/// The offline mixer's desaturation (`limits.desaturation` by default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MixerArg {
    /// Roll and pitch, then thrust, then yaw.
    Prioritised,
    /// Each rotor clipped on its own (the paper's mixer).
    Clip,
}

impl From<MixerArg> for aeromanip::control::Desaturation {
    fn from(m: MixerArg) -> Self {
        match m {
            MixerArg::Prioritised => aeromanip::control::Desaturation::Prioritised,
            MixerArg::Clip => aeromanip::control::Desaturation::Clip,
        }
    }
}

/// Failures that are the input's fault exit with 2, the run's with 1.
pub enum Failure {
    Input(anyhow::Error),
    Run(anyhow::Error),
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Self {
        Failure::Input(e)
    }
}

pub fn main() -> i32 {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::OpenLoop(a) => open_loop::run(a),
        Cmd::Run(a) => run::run(a),
        Cmd::Sim(a) => sim::run(a),
        Cmd::Sweep(a) => sweep::run(a),
        Cmd::SweepMerge(a) => sweep_merge::run(a),
        Cmd::Sampling(a) => sampling::run(a),
        Cmd::PlanCompare(a) => plan_compare::run(a),
        Cmd::Score(a) => score::run(a),
        Cmd::Ssc32(a) => ssc32::run(a),
    };
    match r {
        Ok(()) => 0,
        Err(Failure::Input(e)) => {
            eprintln!("error: {e:#}");
            2
        }
        Err(Failure::Run(e)) => {
            eprintln!("error: {e:#}");
            1
        }
    }
}
