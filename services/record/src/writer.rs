//! The MCAP writer: one channel per topic, added when its first message comes, each with
//! its wire type's JSON Schema.
//!
//! Memory is bounded: messages go into a chunk of [`CHUNK_BYTES`] that is compressed (LZ4)
//! and written out when full; what stays in memory for the summary is a few records per
//! chunk and per channel.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use mcap::records::MessageHeader;

use crate::json::Record;
use crate::{RecordError, SCHEMA_ENCODING};

/// Uncompressed size of a chunk \[bytes\].
pub const CHUNK_BYTES: u64 = 1 << 20;

/// The channels of a recording: `/` and the iceoryx2 service name under the stack's prefix.
pub mod topics {
    /// The state the controller reads (the plant's; in `gecko hil`, the bridge's).
    pub const STATE: &str = "/state";
    /// The controller's commands.
    pub const COMMAND: &str = "/command";
    /// The plant's truth.
    pub const TRUTH: &str = "/truth";
    /// Every process's health.
    pub const HEALTH: &str = "/health";
    /// The MAVLink bridge's link health.
    pub const LINK: &str = "/link";
    /// `gecko hil`: the simulated autopilot's true state.
    pub const RIG_STATE: &str = "/rig/state";
    /// `gecko hil`: the simulated autopilot's truth.
    pub const RIG_TRUTH: &str = "/rig/truth";
}

struct Channel {
    topic: &'static str,
    id: u16,
    sequence: u32,
}

/// Writes a recording to an MCAP file.
pub struct McapWriter<W: Write + Seek = BufWriter<File>> {
    out: mcap::Writer<W>,
    channels: Vec<Channel>,
    buf: Vec<u8>,
    messages: u64,
}

impl McapWriter<BufWriter<File>> {
    /// Creates (or truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|e| RecordError::Io {
            path: path.display().to_string(),
            source: e,
        })?;
        Self::new(BufWriter::new(file))
    }
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a recording on `w`.
    pub fn new(w: W) -> Result<Self, RecordError> {
        let out = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .create(w)?;
        Ok(McapWriter {
            out,
            channels: Vec::new(),
            buf: Vec::with_capacity(1024),
            messages: 0,
        })
    }

    /// A metadata record (name and key/value pairs), e.g. what made the recording.
    pub fn metadata(&mut self, name: &str, pairs: &[(&str, &str)]) -> Result<(), RecordError> {
        let metadata = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        self.out.write_metadata(&mcap::records::Metadata {
            name: name.into(),
            metadata,
        })?;
        Ok(())
    }

    fn channel<T: Record>(&mut self, topic: &'static str) -> Result<usize, RecordError> {
        if let Some(i) = self.channels.iter().position(|c| c.topic == topic) {
            return Ok(i);
        }
        let schema = serde_json::to_vec(&T::schema())?;
        let schema_id = self
            .out
            .add_schema(T::SCHEMA_NAME, SCHEMA_ENCODING, &schema)?;
        let id = self
            .out
            .add_channel(schema_id, topic, "json", &BTreeMap::new())?;
        self.channels.push(Channel {
            topic,
            id,
            sequence: 0,
        });
        Ok(self.channels.len() - 1)
    }

    /// Writes `msg` on `topic`, logged at `log_time_ns`; its publish time is the sample's own
    /// stamp where it has one, else the log time.
    pub fn write<T: Record>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let i = self.channel::<T>(topic)?;
        let c = &mut self.channels[i];
        c.sequence = c.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id: c.id,
            sequence: c.sequence,
            log_time: log_time_ns,
            publish_time: msg.stamp_ns().unwrap_or(log_time_ns),
        };
        self.buf.clear();
        msg.to_json(&mut self.buf);
        self.out.write_to_known_channel(&header, &self.buf)?;
        self.messages += 1;
        Ok(())
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the last chunk and the summary (indexes, statistics) and flushes: the file is
    /// complete. Returns the output.
    pub fn finish(mut self) -> Result<W, RecordError> {
        self.out.finish()?;
        let mut w = self.out.into_inner();
        w.flush().map_err(|e| RecordError::Io {
            path: "the recording".into(),
            source: e,
        })?;
        Ok(w)
    }
}

/// A recording made beside a run (`gecko run`, `gecko hil`, `gecko record`): a write error
/// (a full disk) does not stop the run in the middle; it ends the recording, is logged once,
/// and [`RunRecorder::finish`] returns it.
pub struct RunRecorder<W: Write + Seek = BufWriter<File>> {
    w: Option<McapWriter<W>>,
    failed: Option<RecordError>,
    messages: u64,
}

impl RunRecorder<BufWriter<File>> {
    /// Creates `path` with a `gecko` metadata record of `pairs`.
    pub fn create(path: &Path, pairs: &[(&str, &str)]) -> Result<Self, RecordError> {
        Self::new(McapWriter::create(path)?, pairs)
    }
}

impl<W: Write + Seek> RunRecorder<W> {
    /// Records to `w`, after a `gecko` metadata record of `pairs`.
    pub fn new(mut w: McapWriter<W>, pairs: &[(&str, &str)]) -> Result<Self, RecordError> {
        w.metadata("gecko", pairs)?;
        Ok(RunRecorder {
            w: Some(w),
            failed: None,
            messages: 0,
        })
    }

    /// [`McapWriter::write`], unless the recording has already failed.
    pub fn write<T: Record>(&mut self, topic: &'static str, log_time_ns: u64, msg: &T) {
        let Some(w) = &mut self.w else {
            return;
        };
        match w.write(topic, log_time_ns, msg) {
            Ok(()) => self.messages += 1,
            Err(e) => {
                tracing::error!("the MCAP recording stopped: {e}");
                self.failed = Some(e);
                self.w = None;
            }
        }
    }

    /// The recording failed (a write error); the file has what came before it.
    pub fn failed(&self) -> bool {
        self.failed.is_some()
    }

    /// Messages written.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Closes the file; the first write error, if there was one.
    pub fn finish(self) -> Result<u64, RecordError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        if let Some(w) = self.w {
            w.finish()?;
        }
        Ok(self.messages)
    }
}
