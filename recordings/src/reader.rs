//! Reading MCAP files back, message by message, as far as they are readable.

use crate::{RecordingError, Result};
use messages::Wire;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One recorded message.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedMessage {
    /// The channel topic (the key expression).
    pub topic: String,
    /// The schema name (`qloop.v1.*`).
    pub schema: String,
    /// Receive (or write) time, ns since the Unix epoch.
    pub log_time: u64,
    /// The sender's publish time, ns since the Unix epoch.
    pub publish_time: u64,
    /// The protobuf payload.
    pub data: Vec<u8>,
}

/// The readable content of a recording.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// Metadata records: name and entries.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Why reading stopped early (a truncated or damaged file), if it did.
    pub damage: Option<String>,
}

impl Recording {
    /// Messages whose topic ends with `/leaf` (e.g. `measurement`), decoded as `T`.
    pub fn decode_leaf<T: Wire>(&self, leaf: &str) -> Result<Vec<(String, T)>> {
        let suffix = format!("/{leaf}");
        self.messages
            .iter()
            .filter(|m| m.topic.ends_with(&suffix))
            .map(|m| Ok((m.topic.clone(), T::decode_bytes(&m.data)?)))
            .collect()
    }

    /// Messages on exactly `topic`, decoded as `T`.
    pub fn decode_topic<T: Wire>(&self, topic: &str) -> Result<Vec<T>> {
        self.messages
            .iter()
            .filter(|m| m.topic == topic)
            .map(|m| Ok(T::decode_bytes(&m.data)?))
            .collect()
    }

    /// Topics with their schema and message count.
    pub fn channels(&self) -> BTreeMap<String, (String, usize)> {
        let mut out: BTreeMap<String, (String, usize)> = BTreeMap::new();
        for m in &self.messages {
            out.entry(m.topic.clone())
                .or_insert_with(|| (m.schema.clone(), 0))
                .1 += 1;
        }
        out
    }

    /// The entries of the first metadata record named `name`.
    pub fn metadata_named(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }
}

/// Reads every message and metadata record of `path`. A damaged or truncated file yields what
/// precedes the damage, with [`Recording::damage`] saying what stopped the reading.
pub fn read_recording(path: &Path) -> Result<Recording> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_bytes(&bytes)
}

/// [`read_recording`] on bytes in memory.
pub fn read_bytes(bytes: &[u8]) -> Result<Recording> {
    use mcap::records::Record;
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, (String, String)> = HashMap::new();
    let mut out = Recording::default();
    let reader = match mcap::read::ChunkFlattener::new(bytes) {
        Ok(r) => r,
        Err(e) => return Err(RecordingError::Invalid(format!("not an MCAP file: {e}"))),
    };
    for record in reader {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                out.damage = Some(e.to_string());
                break;
            }
        };
        match record {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                channels.insert(c.id, (c.topic, schema));
            }
            Record::Message { header, data } => {
                let Some((topic, schema)) = channels.get(&header.channel_id) else {
                    out.damage = Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                out.messages.push(RecordedMessage {
                    topic: topic.clone(),
                    schema: schema.clone(),
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: data.into_owned(),
                });
            }
            Record::Metadata(m) => out.metadata.push((m.name, m.metadata)),
            _ => {}
        }
    }
    Ok(out)
}
