//! Reads a recording back: the state and command streams that a replay needs.

use std::path::Path;

use gecko_msgs::{CommandSample, StateSample};

use crate::json::Record;
use crate::writer::topics;
use crate::{RecordError, SCHEMA_ENCODING};

/// The state and command streams of a recording, in the file's order.
#[derive(Debug, Clone, Default)]
pub struct Streams {
    /// `/state`.
    pub states: Vec<StateSample>,
    /// `/command` (empty if the recording has none).
    pub commands: Vec<CommandSample>,
    /// Every topic in the file, with its message count.
    pub topics: Vec<(String, u64)>,
}

/// Reads `path`.
pub fn read_file(path: &Path) -> Result<Streams, RecordError> {
    let bytes = std::fs::read(path).map_err(|e| RecordError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    read(&bytes)
}

fn check_schema(channel: &mcap::Channel<'_>, want: &str) -> Result<(), RecordError> {
    let ok = channel.message_encoding == "json"
        && channel
            .schema
            .as_ref()
            .is_some_and(|s| s.name == want && s.encoding == SCHEMA_ENCODING);
    if ok {
        Ok(())
    } else {
        Err(RecordError::Format(format!(
            "channel {} is not {want} as JSON (message encoding {:?}, schema {:?})",
            channel.topic,
            channel.message_encoding,
            channel.schema.as_ref().map(|s| (&s.name, &s.encoding)),
        )))
    }
}

/// Reads a recording from its bytes: a file that is not MCAP, is cut short or damaged, or
/// has no `/state` channel is an error that says so.
pub fn read(bytes: &[u8]) -> Result<Streams, RecordError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordError::Format(
            "not an MCAP file (it does not start with the MCAP magic bytes)".into(),
        ));
    }
    if bytes.len() < 2 * mcap::MAGIC.len() || !bytes.ends_with(mcap::MAGIC) {
        return Err(RecordError::Format(
            "the MCAP file is cut short (no end magic): the recorder did not close it".into(),
        ));
    }
    let mut s = Streams::default();
    let stream = mcap::MessageStream::new(bytes)
        .map_err(|e| RecordError::Format(format!("damaged MCAP file: {e}")))?;
    for (i, m) in stream.enumerate() {
        let m = m.map_err(|e| RecordError::Format(format!("damaged MCAP file: {e}")))?;
        let topic = m.channel.topic.as_str();
        match s.topics.iter_mut().find(|(t, _)| t == topic) {
            Some((_, n)) => *n += 1,
            None => s.topics.push((topic.to_string(), 1)),
        }
        let bad = |e: crate::json::DecodeError| {
            RecordError::Format(format!("message {i} on {topic} cannot be read: {e}"))
        };
        if topic == topics::STATE {
            check_schema(&m.channel, StateSample::SCHEMA_NAME)?;
            s.states.push(StateSample::from_json(&m.data).map_err(bad)?);
        } else if topic == topics::COMMAND {
            check_schema(&m.channel, CommandSample::SCHEMA_NAME)?;
            s.commands
                .push(CommandSample::from_json(&m.data).map_err(bad)?);
        }
    }
    if s.states.is_empty() {
        let have: Vec<String> = s.topics.iter().map(|(t, n)| format!("{t} ({n})")).collect();
        return Err(RecordError::Format(format!(
            "no messages on {}: nothing to replay (the file has {})",
            topics::STATE,
            if have.is_empty() {
                "no messages".to_string()
            } else {
                have.join(", ")
            }
        )));
    }
    Ok(s)
}
