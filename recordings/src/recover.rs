//! Repairing a damaged or truncated MCAP file: a new, properly finished copy (chunks, summary,
//! footer) of everything readable in it.
//!
//! "Readable" means what [`crate::read_recording`] reads: the records in file order up to the
//! first damage, chunks flattened as the MCAP reader streams them. A chunk cut off by a
//! truncation therefore still gives the complete records that decompress from its present bytes
//! (counted apart in [`RecoveryReport::partial_chunk_messages`]; that chunk's CRC cannot be
//! checked). Chunk CRCs are not checked, as by the reader. Schema, channel and message ids,
//! sequence numbers, times and payloads are copied unchanged; a `qloop-recovery` metadata
//! record at the end names the source and the damage.

use crate::{RecordingError, Result};
use mcap::records::{self, Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

/// Where reading stopped and what could not be copied.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Damage {
    /// Byte offset of the first record that could not be read whole.
    pub offset: u64,
    /// What is wrong there.
    pub reason: String,
    /// Bytes from `offset` to the end of the input, not copied as such.
    pub lost_bytes: u64,
    /// Log-time range `[start, end]` (ns) of the damaged chunk's messages, when its header was
    /// readable: the messages of that range not recovered are lost.
    pub chunk_log_time: Option<[u64; 2]>,
    /// Whether the damage lies after the data section (only the summary and footer are lost).
    pub in_summary: bool,
}

/// What [`recover`] read from its input and wrote to the copy.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RecoveryReport {
    /// Size of the input in bytes.
    pub input_bytes: u64,
    /// Size of the repaired copy in bytes.
    pub output_bytes: u64,
    /// Schemas copied.
    pub schemas: usize,
    /// Channels copied.
    pub channels: usize,
    /// Messages copied.
    pub messages: u64,
    /// Of those, messages decoded from the chunk where reading stopped (the present part of a
    /// truncated chunk, or a damaged chunk up to its damage; its CRC cannot be relied on).
    pub partial_chunk_messages: u64,
    /// Messages copied per channel topic.
    pub topics: BTreeMap<String, u64>,
    /// Log-time range `[first, last]` (ns) of the copied messages.
    pub log_time: Option<[u64; 2]>,
    /// Metadata records copied.
    pub metadata: usize,
    /// Attachments copied.
    pub attachments: usize,
    /// Complete chunks read.
    pub chunks: usize,
    /// The input was whole (footer and end magic read, no damage): nothing was lost.
    pub complete: bool,
    /// Where reading stopped, if it stopped early.
    pub damage: Option<Damage>,
}

/// Writes to `output` a repaired copy of the MCAP file `input`: every record readable before
/// the first damage, then a new summary and footer. The copy is written beside `output` and
/// renamed onto it when finished; `output` must not be `input`.
pub fn recover(input: &Path, output: &Path) -> Result<RecoveryReport> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| RecordingError::Io { path, source }
    };
    if output.exists() && same_file(input, output) {
        return Err(RecordingError::Invalid(format!(
            "{}: the repaired copy must not overwrite its input",
            output.display()
        )));
    }
    let bytes = std::fs::read(input).map_err(io(input))?;
    if let Some(parent) = output.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    let name = output.file_name().map_or_else(
        || "recovered.mcap".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let partial = output.with_file_name(format!(".{name}.partial"));
    let result = File::create(&partial)
        .map_err(io(&partial))
        .and_then(|file| {
            let source = input.display().to_string();
            let mut out = BufWriter::new(file);
            let report = copy_readable(&bytes, &source, &mut out)?;
            out.into_inner()
                .map_err(|e| io(&partial)(e.into_error()))?
                .sync_all()
                .map_err(io(&partial))?;
            Ok(report)
        });
    let mut report = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&partial);
            return Err(e);
        }
    };
    std::fs::rename(&partial, output).map_err(io(output))?;
    report.output_bytes = std::fs::metadata(output).map_err(io(output))?.len();
    Ok(report)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// [`recover`] from bytes in memory into any seekable writer (`source` names the input in the
/// recovery metadata).
fn copy_readable<W: Write + Seek>(bytes: &[u8], source: &str, out: W) -> Result<RecoveryReport> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::Invalid(format!(
            "{source}: not an MCAP file (no MCAP magic at the start)"
        )));
    }
    let mut copier = Copier {
        out: Some(out),
        writer: None,
        schema_ids: HashSet::new(),
        topics: HashMap::new(),
        report: RecoveryReport {
            input_bytes: bytes.len() as u64,
            ..Default::default()
        },
    };
    walk(bytes, &mut copier)?;
    let mut provenance = BTreeMap::new();
    provenance.insert("source".to_string(), source.to_string());
    provenance.insert("source_bytes".to_string(), bytes.len().to_string());
    provenance.insert(
        "recovered_messages".to_string(),
        copier.report.messages.to_string(),
    );
    provenance.insert(
        "damage".to_string(),
        copier.report.damage.as_ref().map_or_else(
            || "none".to_string(),
            |d| format!("at byte {}: {}", d.offset, d.reason),
        ),
    );
    let writer = copier.writer()?;
    writer.write_metadata(&records::Metadata {
        name: "qloop-recovery".into(),
        metadata: provenance,
    })?;
    writer.finish()?;
    Ok(copier.report)
}

/// Walks the top-level records of `bytes` (after the magic), handing each readable record to
/// `copier` in file order, and notes in its report where and why reading stopped.
fn walk<W: Write + Seek>(bytes: &[u8], copier: &mut Copier<W>) -> Result<()> {
    const OPCODE_AND_LENGTH: usize = 9;
    let len = bytes.len();
    let mut pos = mcap::MAGIC.len();
    let mut data_end = false;
    let damage = |offset: usize, reason: String, chunk_log_time, in_summary| Damage {
        offset: offset as u64,
        reason,
        lost_bytes: (len - offset) as u64,
        chunk_log_time,
        in_summary,
    };
    loop {
        let Some(head) = bytes.get(pos..pos + OPCODE_AND_LENGTH) else {
            let reason = if pos == len {
                "the file ends without a footer".to_string()
            } else {
                format!("the file ends inside a record header ({} bytes)", len - pos)
            };
            copier.report.damage = Some(damage(pos, reason, None, data_end));
            return Ok(());
        };
        let opcode = head[0];
        let body_len = u64::from_le_bytes(le8(&head[1..]));
        let body = &bytes[pos + OPCODE_AND_LENGTH..];
        let whole = body_len <= body.len() as u64;
        let end = if whole {
            pos + OPCODE_AND_LENGTH + body_len as usize
        } else {
            len
        };
        let before = copier.report.messages;
        // A cut-off chunk still yields the records that decompress from its present bytes.
        let stopped = if whole || opcode == op::CHUNK {
            flatten(&bytes[pos..end], copier)?
        } else {
            None
        };
        if !whole || stopped.is_some() {
            let reason = if whole {
                format!(
                    "{} record: {}",
                    opcode_name(opcode),
                    stopped.unwrap_or_default()
                )
            } else {
                format!(
                    "{} record truncated: {} of its {body_len} bytes present",
                    opcode_name(opcode),
                    body.len()
                )
            };
            let chunk_log_time = (opcode == op::CHUNK)
                .then(|| body.get(..16))
                .flatten()
                .map(|b| [u64::from_le_bytes(le8(b)), u64::from_le_bytes(le8(&b[8..]))]);
            if opcode == op::CHUNK {
                copier.report.partial_chunk_messages = copier.report.messages - before;
            }
            copier.report.damage = Some(damage(pos, reason, chunk_log_time, data_end));
            return Ok(());
        }
        match opcode {
            op::CHUNK => copier.report.chunks += 1,
            op::DATA_END => data_end = true,
            op::FOOTER => {
                if bytes[end..].starts_with(mcap::MAGIC) {
                    copier.report.complete = true;
                } else {
                    let reason = "the footer is not followed by the MCAP magic".to_string();
                    copier.report.damage = Some(damage(end, reason, None, true));
                }
                return Ok(());
            }
            _ => {}
        }
        pos = end;
    }
}

/// The first 8 bytes of `b` (callers pass at least 8).
fn le8(b: &[u8]) -> [u8; 8] {
    let mut out = [0; 8];
    out.copy_from_slice(&b[..8]);
    out
}

fn opcode_name(opcode: u8) -> String {
    match opcode {
        op::HEADER => "header".into(),
        op::FOOTER => "footer".into(),
        op::SCHEMA => "schema".into(),
        op::CHANNEL => "channel".into(),
        op::MESSAGE => "message".into(),
        op::CHUNK => "chunk".into(),
        op::MESSAGE_INDEX => "message index".into(),
        op::CHUNK_INDEX => "chunk index".into(),
        op::ATTACHMENT => "attachment".into(),
        op::ATTACHMENT_INDEX => "attachment index".into(),
        op::STATISTICS => "statistics".into(),
        op::METADATA => "metadata".into(),
        op::METADATA_INDEX => "metadata index".into(),
        op::SUMMARY_OFFSET => "summary offset".into(),
        op::DATA_END => "data end".into(),
        other => format!("opcode 0x{other:02x}"),
    }
}

/// Reads one top-level record (`slice` starts at its opcode) as the MCAP reader streams it, a
/// chunk flattened into its records, and copies each. Returns why reading stopped early, if it
/// did; the records before that point are copied.
fn flatten<W: Write + Seek>(slice: &[u8], copier: &mut Copier<W>) -> Result<Option<String>> {
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true),
    );
    let mut rest = slice;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                let record = match mcap::parse_record(opcode, data) {
                    Ok(r) => r,
                    Err(e) => return Ok(Some(e.to_string())),
                };
                if let Some(reason) = copier.copy(record)? {
                    return Ok(Some(reason));
                }
            }
            Err(e) => return Ok(Some(e.to_string())),
        }
    }
    Ok(None)
}

/// Copies records into a new MCAP file, creating it at the first record (with the input's
/// profile when that record is its header).
struct Copier<W: Write + Seek> {
    out: Option<W>,
    writer: Option<mcap::Writer<W>>,
    /// Schema ids copied (the summary section repeats them).
    schema_ids: HashSet<u16>,
    /// Topics of the channels copied, by id.
    topics: HashMap<u16, String>,
    report: RecoveryReport,
}

impl<W: Write + Seek> Copier<W> {
    fn start(&mut self, profile: &str) -> Result<()> {
        if self.writer.is_none()
            && let Some(out) = self.out.take()
        {
            self.writer = Some(
                mcap::WriteOptions::new()
                    .compression(Some(mcap::Compression::Zstd))
                    .profile(profile)
                    .create(out)?,
            );
        }
        Ok(())
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<W>> {
        self.start("")?;
        self.writer
            .as_mut()
            .ok_or_else(|| RecordingError::Invalid("recovery writer missing".into()))
    }

    /// Copies one record. `Ok(Some(reason))`: the record contradicts what came before (the
    /// input is damaged there); `Err`: writing failed.
    fn copy(&mut self, record: Record<'_>) -> Result<Option<String>> {
        let outcome = match record {
            Record::Header(h) => {
                self.start(&h.profile)?;
                return Ok(None);
            }
            Record::Schema { header, data } => self
                .writer()?
                .add_schema_with_id(header.id, &header.name, &header.encoding, &data)
                .map(|id| {
                    self.schema_ids.insert(id);
                    self.report.schemas = self.schema_ids.len();
                }),
            Record::Channel(c) => self
                .writer()?
                .add_channel_with_id(
                    c.id,
                    c.schema_id,
                    &c.topic,
                    &c.message_encoding,
                    &c.metadata,
                )
                .map(|id| {
                    self.topics.insert(id, c.topic.clone());
                    self.report.channels = self.topics.len();
                }),
            Record::Message { header, data } => {
                let written = self.writer()?.write_to_known_channel(&header, &data);
                if written.is_ok() {
                    self.report.messages += 1;
                    if let Some(topic) = self.topics.get(&header.channel_id) {
                        *self.report.topics.entry(topic.clone()).or_default() += 1;
                    }
                    let t = header.log_time;
                    self.report.log_time = Some(
                        self.report
                            .log_time
                            .map_or([t, t], |[a, b]| [a.min(t), b.max(t)]),
                    );
                }
                written
            }
            Record::Metadata(m) => self
                .writer()?
                .write_metadata(&m)
                .map(|()| self.report.metadata += 1),
            Record::Attachment { header, data, .. } => self
                .writer()?
                .attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })
                .map(|()| self.report.attachments += 1),
            // Indexes, statistics and the footer are rebuilt by the writer; unknown records
            // carry nothing this copy can place.
            _ => Ok(()),
        };
        match outcome {
            Ok(()) => Ok(None),
            Err(mcap::McapError::Io(e)) => Err(RecordingError::Mcap(mcap::McapError::Io(e))),
            Err(e) => Ok(Some(e.to_string())),
        }
    }
}
