//! gecko's MAVLink bridge: the controller's commands over iceoryx2 become
//! SET_ACTUATOR_CONTROL_TARGET (#139) frames to the autopilot, and the autopilot's
//! ATTITUDE_QUATERNION (#31) and LOCAL_POSITION_NED (#32) become gecko's state sample.
//!
//! Layout, from the wire inwards:
//! * [`transport`]: UDP, serial and pseudo-terminal links, non-blocking;
//! * [`codec`]: MAVLink 2 framing with counters (CRC, unknown ids, lost frames, signing);
//! * [`frames`]: the wall frame and body axes against NED and FRD;
//! * [`messages`]: gecko's values as MAVLink messages and back;
//! * [`bridge`]: the process loop and its watchdogs.
//!
//! The library is shared with `gecko-sim-autopilot`, the far end of the link in HIL.

pub mod bridge;
pub mod codec;
pub mod frames;
pub mod messages;
pub mod transport;

pub use bridge::{load_key, mavlink_params, preflight, run, BridgeError, BridgeReport};
pub use gecko_config::mavlink::BRIDGE_COMPONENT_ID;
