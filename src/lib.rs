//! aeromanip: inverse kinematics and control for a quadrotor carrying a 2-link
//! arm (Fanni & Khalifa, IEEE/ASME T-Mech 22(3), 2017).
//!
//! This library is pure and synchronous: time and measurements are arguments,
//! nothing here opens a socket or reads a clock. Frames are the paper's
//! (world NWU, body FLU, z up); [`frames`] is the only bridge to MAVLink's
//! NED/FRD.

pub mod config;
pub mod control;
pub mod dry_run;
pub mod flight;
pub mod frames;
pub mod kinematics;
pub mod mav;
pub mod params;
pub mod planner;
pub mod rotation;
pub mod servo;
pub mod ssc32;
pub mod supervisor;
pub mod tracker;
pub mod trajectory;
