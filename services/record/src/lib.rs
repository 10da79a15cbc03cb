//! gecko's recordings in MCAP, the format Foxglove Studio and the ROS 2 tools open.
//!
//! Every topic of a run is a channel (`/state`, `/command`, `/truth`, `/health`, `/link`,
//! and in HIL `/rig/state`, `/rig/truth`) whose messages are the wire types of gecko-msgs as
//! JSON, each channel with its type's JSON Schema (schema encoding `jsonschema`, message
//! encoding `json`): Foxglove shows and plots every field without a plugin. Chunks are LZ4.
//! log_time is when the recorder took the sample (in `gecko sim`, the simulated tick time),
//! publish_time the sample's own stamp where it has one.
//!
//! [`writer`] writes (bounded memory), [`reader`] reads the state and command streams back
//! with clear errors for bad files, [`replay`] feeds a recorded state stream through the
//! controller node and compares its commands with the recorded ones.

pub mod json;
pub mod reader;
pub mod replay;
pub mod sim;
pub mod writer;

pub use writer::{topics, McapWriter, RunRecorder};

/// The MCAP schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// Why a recording could not be written, read or replayed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The reason.
        source: std::io::Error,
    },
    /// The MCAP library refused.
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A schema could not be serialised.
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The file is not a recording that can be replayed.
    #[error("{0}")]
    Format(String),
    /// The controller could not be built or failed.
    #[error("controller: {0}")]
    Controller(String),
}

#[cfg(test)]
mod tests;
