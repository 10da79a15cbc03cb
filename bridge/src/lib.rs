//! gecko's MAVLink bridge: the controller's commands over iceoryx2 become
//! SET_ACTUATOR_CONTROL_TARGET (#139) frames to the autopilot, and the autopilot's
//! ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) become gecko's state sample.
//!
//! The link, the framing, the frames and the messages are gecko-mavlink's (shared with
//! `gecko-sim-autopilot`, the far end of the link in HIL); this crate is the process.

pub mod bridge;

pub use bridge::{preflight, run, BridgeError, BridgeReport};
