//! The companion's flight logic, pure and synchronous: everything the
//! daemon's control task decides, with time and the FCU's view as
//! arguments, so that it runs in memory on a simulated clock in tests.
//!
//! - [`companion`]: the tick (supervisor progress, FCU session, the control
//!   loop, servos, the log row) and the effects of each transition.
//! - [`session`]: the FCU handshake and landing requests per autopilot;
//!   [`profile`]: each autopilot's mode numbers.
//! - [`follow`]: what the loops follow in each state, the take-off climb;
//!   [`impact`]: an impact in flight, from the accelerometer;
//!   [`liftoff`]: the take-off's ground phase (spool-up, thrust ramp).
//! - [`cmd`]: one file per command; [`targets`]: streamed targets;
//!   [`demo_flight`]: the demo's flight, commands issued in the tick.
//! - [`fcu_params`]: the FCU parameters checked at connect (what it does
//!   when we stop); [`fcu_view`]: FCU telemetry in the paper's frame; [`telemetry`]: the
//!   companion's own; [`to_fcu`]: setpoints and commands to the FCU;
//!   [`log`]: daemon.csv rows; [`tick_clock`]: the control clock.

pub mod cmd;
pub mod companion;
pub mod demo_flight;
pub mod fcu_params;
pub mod fcu_view;
pub mod follow;
pub mod gcs_loss;
pub mod impact;
pub mod liftoff;
pub mod log;
pub mod profile;
pub mod session;
pub mod stall;
pub mod targets;
pub mod telemetry;
#[cfg(test)]
pub(crate) mod testing;
pub mod tick_clock;
pub mod to_fcu;

pub use companion::{Companion, Outbox, Tick};
pub use fcu_view::FcuView;
