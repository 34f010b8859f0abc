//! Repairing a damaged or truncated MCAP file: a new, properly finished copy (chunks, summary,
//! footer) of everything in it that passes the integrity checks.
//!
//! Records are read in file order with every check of [`crate::read_recording`], with one
//! difference: a chunk that fails (its CRC is wrong, it does not decompress, a record in it
//! does not parse) is dropped whole and reading goes on after it, as long as the chunk's
//! record is framed consistently (its length agrees with its header), so the next record is
//! where the chunk says. Reading stops at damage that breaks the framing, at a truncation
//! (the cut-off chunk is dropped: its CRC cannot be checked), and at an unfinished chunk. A
//! message whose channel was defined only in a dropped chunk takes the definition from the
//! input's summary section when that passes its CRC, and is otherwise not copied (counted in
//! [`RecoveryReport::orphaned_messages`]). Schema, channel and message ids, sequence numbers,
//! times and payloads are copied unchanged; a `qloop-recovery` metadata record at the end
//! names the source and the damage.

use crate::damage::Damage;
use crate::scan::{Flow, Mode, Visitor, not_mcap, scan};
use crate::{RecordingError, Result};
use mcap::records::{self, Record, op};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

/// What [`recover`] read from its input and wrote to the copy.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RecoveryReport {
    /// Size of the input in bytes (from the file system).
    pub input_bytes: u64,
    /// Size of the repaired copy in bytes.
    pub output_bytes: u64,
    /// Schemas copied.
    pub schemas: usize,
    /// Channels copied.
    pub channels: usize,
    /// Of those, channels whose definition came from the input's summary section (their own
    /// record was in a dropped chunk).
    pub channels_from_summary: usize,
    /// Messages copied.
    pub messages: u64,
    /// Messages copied per channel topic.
    pub topics: BTreeMap<String, u64>,
    /// Log-time range `[first, last]` (ns) of the copied messages.
    pub log_time: Option<[u64; 2]>,
    /// Metadata records copied.
    pub metadata: usize,
    /// Attachments copied.
    pub attachments: usize,
    /// Chunks that passed their checks and were copied.
    pub chunks: usize,
    /// Damage that copying went past: chunks dropped whole (with their log-time range and
    /// message count where known), and a data section CRC mismatch no dropped chunk explains.
    pub skipped: Vec<Damage>,
    /// Messages in intact chunks not copied because their channel was defined only in a
    /// dropped chunk and the input has no intact summary to take it from.
    pub orphaned_messages: u64,
    /// The input was whole (footer and end magic read, no damage): nothing was lost.
    pub complete: bool,
    /// Where reading stopped, if it stopped early: nothing after it was copied.
    pub damage: Option<Damage>,
}

/// Writes to `output` a repaired copy of the MCAP file `input`: every record that passes the
/// integrity checks (see the module documentation), then a new summary and footer. The copy
/// is written beside `output` and renamed onto it when finished; `output` must not be `input`.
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
    let input_bytes = std::fs::metadata(input).map_err(io(input))?.len();
    let bytes = std::fs::read(input).map_err(io(input))?;
    let source = input.display().to_string();
    if let Some(e) = not_mcap(&source, &bytes) {
        return Err(e);
    }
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
            let mut out = BufWriter::new(file);
            let report = copy_verified(&bytes, &source, &mut out)?;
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
    report.input_bytes = input_bytes;
    report.output_bytes = std::fs::metadata(output).map_err(io(output))?.len();
    Ok(report)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// [`recover`] from the bytes of an MCAP file (starting with the magic) into any seekable
/// writer (`source` names the input in the recovery metadata).
fn copy_verified<W: Write + Seek>(bytes: &[u8], source: &str, out: W) -> Result<RecoveryReport> {
    let mut copier = Copier {
        out: Some(out),
        writer: None,
        schema_ids: HashSet::new(),
        topics: HashMap::new(),
        summary: summary_definitions(bytes),
        report: RecoveryReport::default(),
    };
    let scanned = scan(bytes, Mode::SkipBadChunks, &mut copier)?;
    copier.report.chunks = scanned.chunks;
    copier.report.complete = scanned.complete;
    copier.report.skipped = scanned.skipped;
    copier.report.damage = scanned.stopped;
    let mut provenance = BTreeMap::new();
    provenance.insert("source".to_string(), source.to_string());
    provenance.insert("source_bytes".to_string(), bytes.len().to_string());
    provenance.insert(
        "recovered_messages".to_string(),
        copier.report.messages.to_string(),
    );
    provenance.insert(
        "damage".to_string(),
        copier
            .report
            .damage
            .as_ref()
            .map_or_else(|| "none".to_string(), ToString::to_string),
    );
    if !copier.report.skipped.is_empty() {
        let skipped: Vec<String> = copier
            .report
            .skipped
            .iter()
            .map(|d| d.to_string())
            .collect();
        provenance.insert("skipped".to_string(), skipped.join("; "));
    }
    let writer = copier.writer()?;
    writer.write_metadata(&records::Metadata {
        name: "qloop-recovery".into(),
        metadata: provenance,
    })?;
    writer.finish()?;
    Ok(copier.report)
}

/// Schema and channel records of the input's summary section, by id, when the file ends with
/// a footer and end magic and the summary passes its CRC (empty otherwise).
#[derive(Default)]
struct Definitions {
    schemas: HashMap<u16, (records::SchemaHeader, Vec<u8>)>,
    channels: HashMap<u16, records::Channel>,
}

fn summary_definitions(bytes: &[u8]) -> Definitions {
    const FOOTER: usize = 9 + 20;
    let mut defs = Definitions::default();
    let len = bytes.len();
    let Some(footer_at) = len.checked_sub(FOOTER + mcap::MAGIC.len()) else {
        return defs;
    };
    let footer = &bytes[footer_at..footer_at + FOOTER];
    if !bytes[footer_at + FOOTER..].starts_with(mcap::MAGIC) || footer[0] != op::FOOTER {
        return defs;
    }
    let field = |at: usize| {
        let mut b = [0; 8];
        b.copy_from_slice(&footer[at..at + 8]);
        u64::from_le_bytes(b)
    };
    let Ok(start) = usize::try_from(field(9)) else {
        return defs;
    };
    let saved = u32::from_le_bytes([footer[25], footer[26], footer[27], footer[28]]);
    if start == 0 || start < mcap::MAGIC.len() || start > footer_at {
        return defs;
    }
    if saved != 0 && crc32fast::hash(&bytes[start..footer_at + 9 + 16]) != saved {
        return defs;
    }
    let mut pos = start;
    while pos + 9 <= footer_at {
        let opcode = bytes[pos];
        let mut b = [0; 8];
        b.copy_from_slice(&bytes[pos + 1..pos + 9]);
        let Some(end) = usize::try_from(u64::from_le_bytes(b))
            .ok()
            .and_then(|l| (pos + 9).checked_add(l))
            .filter(|&e| e <= footer_at)
        else {
            break;
        };
        match mcap::parse_record(opcode, &bytes[pos + 9..end]) {
            Ok(Record::Schema { header, data }) => {
                defs.schemas.insert(header.id, (header, data.into_owned()));
            }
            Ok(Record::Channel(c)) => {
                defs.channels.insert(c.id, c);
            }
            Ok(_) => {}
            Err(_) => break,
        }
        pos = end;
    }
    defs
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
    /// The input summary's definitions, for channels whose own record was dropped.
    summary: Definitions,
    report: RecoveryReport,
}

impl<W: Write + Seek> Copier<W> {
    fn start(&mut self, profile: &str) -> mcap::McapResult<()> {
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

    /// The copy's writer, created with no profile if no header came first.
    fn writer(&mut self) -> mcap::McapResult<&mut mcap::Writer<W>> {
        self.start("")?;
        // Only a failed creation leaves no writer.
        self.writer
            .as_mut()
            .ok_or(mcap::McapError::AttemptedWriteAfterFailure)
    }

    fn add_schema(&mut self, header: &records::SchemaHeader, data: &[u8]) -> mcap::McapResult<()> {
        let writer = self.writer()?;
        let id = writer.add_schema_with_id(header.id, &header.name, &header.encoding, data)?;
        self.schema_ids.insert(id);
        self.report.schemas = self.schema_ids.len();
        Ok(())
    }

    /// Copies a channel record; false (nothing written) when its schema is unknown here and in
    /// the summary.
    fn add_channel(&mut self, c: &records::Channel) -> mcap::McapResult<bool> {
        if c.schema_id != 0 && !self.schema_ids.contains(&c.schema_id) {
            let Some((header, data)) = self.summary.schemas.get(&c.schema_id).cloned() else {
                return Ok(false);
            };
            self.add_schema(&header, &data)?;
        }
        let writer = self.writer()?;
        let id = writer.add_channel_with_id(
            c.id,
            c.schema_id,
            &c.topic,
            &c.message_encoding,
            &c.metadata,
        )?;
        self.topics.insert(id, c.topic.clone());
        self.report.channels = self.topics.len();
        Ok(true)
    }

    fn add_message(
        &mut self,
        header: &records::MessageHeader,
        data: &[u8],
    ) -> mcap::McapResult<()> {
        if !self.topics.contains_key(&header.channel_id) {
            let known = match self.summary.channels.get(&header.channel_id).cloned() {
                Some(c) => self.add_channel(&c)?,
                None => false,
            };
            if !known {
                self.report.orphaned_messages += 1;
                return Ok(());
            }
            self.report.channels_from_summary += 1;
        }
        let writer = self.writer()?;
        writer.write_to_known_channel(header, data)?;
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
        Ok(())
    }
}

impl<W: Write + Seek> Visitor for Copier<W> {
    fn record(&mut self, record: Record<'_>) -> Result<Flow> {
        let outcome = match record {
            Record::Header(h) => self.start(&h.profile),
            Record::Schema { header, data } => self.add_schema(&header, &data),
            // A channel whose schema was in a dropped chunk (and not in the summary) is not
            // copied; its messages count as orphaned.
            Record::Channel(c) => self.add_channel(&c).map(|_| ()),
            Record::Message { header, data } => self.add_message(&header, &data),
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
            Ok(()) => Ok(Flow::Continue),
            Err(mcap::McapError::Io(e)) => Err(RecordingError::Mcap(mcap::McapError::Io(e))),
            Err(e) => Ok(Flow::Stop(e.to_string())),
        }
    }
}
