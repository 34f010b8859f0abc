//! Reading MCAP files back, message by message, up to their first damage.

use crate::damage::Damage;
use crate::scan::{Flow, Mode, Visitor, not_mcap, scan};
use crate::{RecordingError, Result};
use mcap::records::Record;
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
    /// Where and why reading stopped early (a truncated or damaged file), if it did: the
    /// messages and metadata are those before it.
    pub damage: Option<Damage>,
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

/// Reads every message and metadata record of `path`, checking every CRC the file carries. A
/// damaged or truncated file yields what precedes its first damage, with
/// [`Recording::damage`] saying what and where it is; input that is not MCAP at all (empty,
/// text, another format) is an error naming the file.
pub fn read_recording(path: &Path) -> Result<Recording> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: name.clone(),
        source,
    })?;
    read_named(&bytes, &name)
}

/// [`read_recording`] on bytes in memory.
pub fn read_bytes(bytes: &[u8]) -> Result<Recording> {
    read_named(bytes, "the bytes given")
}

fn read_named(bytes: &[u8], name: &str) -> Result<Recording> {
    if let Some(e) = not_mcap(name, bytes) {
        return Err(e);
    }
    let mut collect = Collect::default();
    let scanned = scan(bytes, Mode::StopAtDamage, &mut collect)?;
    collect.out.damage = scanned.stopped;
    Ok(collect.out)
}

/// Gathers the messages and metadata of the records a scan hands over.
#[derive(Default)]
struct Collect {
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, (String, String)>,
    out: Recording,
}

impl Visitor for Collect {
    fn record(&mut self, record: Record<'_>) -> Result<Flow> {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                self.channels.insert(c.id, (c.topic, schema));
            }
            Record::Message { header, data } => {
                let Some((topic, schema)) = self.channels.get(&header.channel_id) else {
                    return Ok(Flow::Stop(format!(
                        "message on channel {}, which no channel record before it defines",
                        header.channel_id
                    )));
                };
                self.out.messages.push(RecordedMessage {
                    topic: topic.clone(),
                    schema: schema.clone(),
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: data.into_owned(),
                });
            }
            Record::Metadata(m) => self.out.metadata.push((m.name, m.metadata)),
            _ => {}
        }
        Ok(Flow::Continue)
    }
}
