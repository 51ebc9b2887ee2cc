//! The offline closed-loop simulation (paper section VII) and its outputs.

pub mod closed_loop;
pub mod daemon_path;
pub mod log;
pub mod metrics;
pub mod noise;
pub mod sampling;
pub mod scenario;
pub mod sweep;
pub mod sweep_file;
