//! `aeromanip`: the command-line entry point.

mod cli;
mod daemon;
mod files;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("aeromanip: {e:#}");
            ExitCode::from(cli::EXIT_BAD_INPUT)
        }
    }
}
