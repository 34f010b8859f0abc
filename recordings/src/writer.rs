//! Writing MCAP files: chunked, zstd-compressed, one channel per key expression.

use crate::{RecordingError, Result};
use messages::FILE_DESCRIPTOR_SET;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// An open MCAP file. Call [`McapLog::finish`] to write its summary; a dropped log is
/// finished by the MCAP writer's own `Drop` as far as it can.
pub struct McapLog {
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    path: String,
}

impl std::fmt::Debug for McapLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapLog")
            .field("path", &self.path)
            .field("channels", &self.channels.len())
            .finish()
    }
}

/// A log shared by the threads of one process (node callbacks, the episode loop). Cloning
/// shares it; [`SharedLog::finish`] closes it for every holder.
#[derive(Clone, Debug)]
pub struct SharedLog(Arc<Mutex<Option<McapLog>>>);

impl SharedLog {
    fn with<T>(&self, f: impl FnOnce(&mut McapLog) -> Result<T>) -> Result<T> {
        let mut guard = self
            .0
            .lock()
            .map_err(|_| RecordingError::Invalid("recording lock poisoned".into()))?;
        match guard.as_mut() {
            Some(log) => f(log),
            None => Err(RecordingError::Invalid("recording already finished".into())),
        }
    }

    /// [`McapLog::write`] through the lock.
    pub fn write(
        &self,
        topic: &str,
        schema: &'static str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<()> {
        self.with(|l| l.write(topic, schema, payload, log_time_ns, publish_time_ns))
    }

    /// [`McapLog::metadata`] through the lock.
    pub fn metadata(&self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        self.with(|l| l.metadata(name, entries))
    }

    /// [`SharedLog::write`] for nodes that must not stop on a recording error: a failure is
    /// logged (the recording is a side channel of the control loop).
    pub fn write_or_log(
        &self,
        topic: &str,
        schema: &'static str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) {
        if let Err(e) = self.write(topic, schema, payload, log_time_ns, publish_time_ns) {
            tracing::error!(%topic, error = %e, "cannot record message");
        }
    }

    /// Finishes the file; later writes by any holder fail with an error.
    pub fn finish(&self) -> Result<()> {
        let log = self
            .0
            .lock()
            .map_err(|_| RecordingError::Invalid("recording lock poisoned".into()))?
            .take();
        match log {
            Some(log) => log.finish(),
            None => Ok(()),
        }
    }
}

impl McapLog {
    /// Creates `path` (and its parent folders) and writes the header.
    pub fn create(path: &Path) -> Result<Self> {
        let io = |source| RecordingError::Io {
            path: path.display().to_string(),
            source,
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let file = File::create(path).map_err(io)?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("qloop")
            .create(BufWriter::new(file))?;
        Ok(Self {
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            path: path.display().to_string(),
        })
    }

    /// This log shared between threads.
    pub fn shared(self) -> SharedLog {
        SharedLog(Arc::new(Mutex::new(Some(self))))
    }

    fn channel(&mut self, topic: &str, schema: &'static str) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema_id = match self.schemas.get(schema) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer
                    .add_schema(schema, "protobuf", FILE_DESCRIPTOR_SET)?;
                self.schemas.insert(schema, id);
                id
            }
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Writes one message on channel `topic` with schema `schema` (a `qloop.v1.*` name).
    pub fn write(
        &mut self,
        topic: &str,
        schema: &'static str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<()> {
        let channel_id = self.channel(topic, schema)?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.writer.write_to_known_channel(&header, payload)?;
        Ok(())
    }

    /// Writes a metadata record.
    pub fn metadata(&mut self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.into(),
            metadata: entries,
        })?;
        Ok(())
    }

    /// Writes the summary and flushes the file.
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish()?;
        Ok(())
    }
}
