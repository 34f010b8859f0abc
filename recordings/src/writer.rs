//! Writing MCAP files: chunked, zstd-compressed, one channel per key expression.
//!
//! A chunk is closed (and, with the message indexes after it, handed to the operating system)
//! once its first message is [`CHUNK_INTERVAL`] old, or when it reaches the MCAP writer's size
//! target: a process killed without warning (SIGKILL) leaves a file whose complete chunks
//! [`crate::recover`] copies, so it loses about the last second. A [`SharedLog`] also closes an
//! idle chunk from a background thread.

use crate::{RecordingError, Result};
use messages::FILE_DESCRIPTOR_SET;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

/// How long a message may wait in an open chunk before the chunk is closed and written out.
pub const CHUNK_INTERVAL: Duration = Duration::from_secs(1);

/// An open MCAP file. Call [`McapLog::finish`] to write its summary; a dropped log is
/// finished by the MCAP writer's own `Drop` as far as it can.
pub struct McapLog {
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    path: String,
    chunk_interval: Duration,
    /// When the first message not yet written out was written (None: nothing pending).
    pending_since: Option<Instant>,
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
/// shares it; [`SharedLog::finish`] closes it for every holder. A background thread closes
/// the open chunk once its first message is the log's chunk interval old, also when no new
/// message comes.
#[derive(Clone, Debug)]
pub struct SharedLog {
    log: Arc<Mutex<Option<McapLog>>>,
    path: Arc<str>,
}

impl SharedLog {
    fn new(log: McapLog) -> Self {
        let interval = log.chunk_interval;
        let path: Arc<str> = log.path.as_str().into();
        let log = Arc::new(Mutex::new(Some(log)));
        let weak = Arc::downgrade(&log);
        let spawned = std::thread::Builder::new()
            .name("mcap-flush".into())
            .spawn(move || flush_while_open(&weak, interval));
        if let Err(e) = spawned {
            tracing::warn!(%path, error = %e, "no chunk-closing thread: idle chunks stay open until the next message");
        }
        Self { log, path }
    }

    fn with<T>(&self, f: impl FnOnce(&mut McapLog) -> Result<T>) -> Result<T> {
        let mut guard = self
            .log
            .lock()
            .map_err(|_| RecordingError::Invalid("recording lock poisoned".into()))?;
        match guard.as_mut() {
            Some(log) => f(log),
            None => Err(RecordingError::Finished {
                path: self.path.to_string(),
            }),
        }
    }

    /// The file being written.
    pub fn path(&self) -> &str {
        &self.path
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
        match self.write(topic, schema, payload, log_time_ns, publish_time_ns) {
            Ok(()) => {}
            // Finished under a running node (a signal handler closed the file): expected.
            Err(e @ RecordingError::Finished { .. }) => {
                tracing::debug!(%topic, error = %e, "message not recorded");
            }
            Err(e) => tracing::error!(%topic, error = %e, "cannot record message"),
        }
    }

    /// Finishes the file; later writes by any holder fail with [`RecordingError::Finished`].
    pub fn finish(&self) -> Result<()> {
        let log = self
            .log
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
            chunk_interval: CHUNK_INTERVAL,
            pending_since: None,
        })
    }

    /// This log with chunks closed once their first message is `interval` old (instead of
    /// [`CHUNK_INTERVAL`]).
    pub fn with_chunk_interval(mut self, interval: Duration) -> Self {
        self.chunk_interval = interval;
        self
    }

    /// This log shared between threads.
    pub fn shared(self) -> SharedLog {
        SharedLog::new(self)
    }

    /// Closes the open chunk, if any, and writes it (with its message indexes) through to the
    /// operating system: a process killed after this loses none of the messages before it.
    pub fn flush(&mut self) -> Result<()> {
        if self.pending_since.take().is_some() {
            self.writer.flush()?;
        }
        Ok(())
    }

    /// [`McapLog::flush`] once the oldest message not written out is the chunk interval old.
    fn flush_if_due(&mut self) -> Result<()> {
        if self
            .pending_since
            .is_some_and(|t| t.elapsed() >= self.chunk_interval)
        {
            self.flush()?;
        }
        Ok(())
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
        self.pending_since.get_or_insert_with(Instant::now);
        self.flush_if_due()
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

/// The body of a [`SharedLog`]'s chunk-closing thread: every tenth of the interval (at most
/// 100 ms), closes the open chunk if it is due; ends when the log is finished or dropped.
fn flush_while_open(log: &Weak<Mutex<Option<McapLog>>>, interval: Duration) {
    let tick = (interval / 10).clamp(Duration::from_millis(1), Duration::from_millis(100));
    loop {
        std::thread::sleep(tick);
        let Some(log) = log.upgrade() else { return };
        let Ok(mut guard) = log.lock() else { return };
        let Some(open) = guard.as_mut() else { return };
        if let Err(e) = open.flush_if_due() {
            tracing::error!(path = %open.path, error = %e, "cannot write out the open chunk");
        }
    }
}
