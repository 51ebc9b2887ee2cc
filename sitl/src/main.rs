//! aeromanip-sitl: the simulated vehicle.
//!
//! Exit codes: 0 ok, 1 the run failed its own checks (diverged, stopped),
//! 2 bad input.

mod cli;

fn main() {
    std::process::exit(cli::main());
}
