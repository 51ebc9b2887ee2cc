//! aeromanip-sitl: the simulated vehicle for aeromanip — the coupled
//! quadrotor–arm plant, the offline closed-loop reproduction of the paper's
//! section VII, and the live SITL with its FCU and SSC-32 emulators.

pub mod fcu;
pub mod files;
pub mod live;
pub mod ned;
pub mod plant;
pub mod plot;
pub mod pty;
pub mod sim;
pub mod ssc32_board;
pub mod ssc32_line;
