//! gecko's MAVLink library, from the wire inwards:
//!
//! * [`transport`]: UDP, serial and pseudo-terminal links, non-blocking;
//! * [`codec`]: MAVLink 2 framing with counters (CRC, unknown ids, lost frames, signing);
//! * [`signing_state`]: the signing timestamps kept across restarts;
//! * [`frames`]: the wall frame and body axes against NED and FRD;
//! * [`messages`]: gecko's values as MAVLink messages and back;
//! * [`peer`]: whose frames a link end believes (the configured peer, at its address);
//! * [`endpoint`]: one end's codec, peer gate and signing state, read through one path;
//! * [`px4`]: PX4's flight modes in HEARTBEAT and MAV_CMD_DO_SET_MODE.
//!
//! Both ends of gecko's link use it: the bridge (gecko-bridge) and the simulated autopilot
//! of HIL runs (gecko-sim-autopilot). It has no iceoryx2 and no process loop.

pub mod codec;
pub mod endpoint;
pub mod frames;
pub mod messages;
pub mod peer;
pub mod px4;
pub mod setup;
pub mod signing_state;
pub mod transport;

pub use setup::{keygen, load_key, mavlink_params, Key, SetupError, SigningSetup};

pub use gecko_config::mavlink::BRIDGE_COMPONENT_ID;
