//! Walking an MCAP file's top-level records with every integrity check the format offers: each
//! record lies inside the file, the first is a header, each chunk passes its CRC (checked
//! before any of its records is used), the data section matches the CRC in its data end record,
//! the summary section the CRC in the footer, and the end magic follows the footer. A stored
//! CRC of 0 means "not computed" and is accepted.
//!
//! The reader ([`crate::read_recording`]) stops at the first damage; recovery
//! ([`crate::recover`]) skips a damaged chunk whole and goes on when the chunk's record is
//! framed consistently (its length equals its header's plus its compressed size), so that the
//! next record starts where the chunk says it does.
//!
//! Why this file is about 600 lines: it is the one record walker that both the reader and the
//! recovery use, and its checks run in the order the format defines them; split, the order
//! would have to be read across files.

use crate::damage::{ChunkInfo, Damage, DamageKind};
use crate::{RecordingError, Result};
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Opcode byte and length field of every record.
const OPCODE_AND_LENGTH: usize = 9;
/// A whole footer record: opcode, length, summary start, summary offset start, summary CRC.
const FOOTER_RECORD: usize = OPCODE_AND_LENGTH + 20;
/// Fixed part of a chunk header: start and end time, uncompressed size, CRC, the compression
/// string's length.
const CHUNK_HEADER_FIXED: usize = 8 + 8 + 8 + 4 + 4;
/// The largest uncompressed chunk accepted (a damaged size field must not make the reader
/// allocate without bound).
const MAX_UNCOMPRESSED_CHUNK: u64 = 256 << 20;

/// What to do at a chunk that fails its checks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Stop there: the records before it are what is usable.
    StopAtDamage,
    /// Skip the chunk whole and go on, if its record is framed consistently.
    SkipBadChunks,
}

/// A visitor's answer to one record.
pub(crate) enum Flow {
    /// Go on.
    Continue,
    /// The record contradicts the ones before it: stop there, for this reason.
    Stop(String),
}

/// Receives the records of the data section that passed every check, in file order (a chunk's
/// records only once the whole chunk passed).
pub(crate) trait Visitor {
    /// One record; an `Err` (e.g. a failed write) ends the scan with that error.
    fn record(&mut self, record: Record<'_>) -> Result<Flow>;
}

/// What a scan found.
#[derive(Debug, Default)]
pub(crate) struct Scanned {
    /// Where the scan stopped early, if it did.
    pub(crate) stopped: Option<Damage>,
    /// Damage the scan went past ([`Mode::SkipBadChunks`]): chunks skipped whole, and a data
    /// section CRC mismatch that no skipped chunk explains.
    pub(crate) skipped: Vec<Damage>,
    /// Chunks that passed their checks and were handed to the visitor.
    pub(crate) chunks: usize,
    /// The file is whole: footer and end magic read, no damage anywhere.
    pub(crate) complete: bool,
}

/// The error for input that is not an MCAP file at all (empty, text, another format).
pub(crate) fn not_mcap(name: &str, bytes: &[u8]) -> Option<RecordingError> {
    let reason = if bytes.is_empty() {
        "the file is empty (0 bytes)".to_string()
    } else if !bytes.starts_with(mcap::MAGIC) {
        let head: String = bytes
            .iter()
            .take(16)
            .map(|&b| {
                if b.is_ascii_graphic() || b == b' ' {
                    char::from(b)
                } else {
                    '.'
                }
            })
            .collect();
        format!(
            "it does not start with the MCAP magic ({} bytes, beginning {head:?})",
            bytes.len()
        )
    } else {
        return None;
    };
    Some(RecordingError::NotMcap {
        path: name.to_string(),
        reason,
    })
}

/// Walks `bytes` (a whole file, starting with the magic: check with [`not_mcap`] first) and
/// hands the usable records to `visitor`.
pub(crate) fn scan(bytes: &[u8], mode: Mode, visitor: &mut impl Visitor) -> Result<Scanned> {
    let mut walk = Walk {
        bytes,
        mode,
        out: Scanned::default(),
        chunk_index: 0,
        summary_from: None,
    };
    let stopped = walk.run(visitor)?;
    walk.out.complete = stopped.is_none() && walk.out.skipped.is_empty();
    walk.out.stopped = stopped;
    Ok(walk.out)
}

struct Walk<'a> {
    bytes: &'a [u8],
    mode: Mode,
    out: Scanned,
    chunk_index: usize,
    /// Where the summary section starts (the end of the data end record), once read.
    summary_from: Option<usize>,
}

/// A chunk that failed its checks.
struct BadChunk {
    kind: DamageKind,
    reason: String,
    log_time: Option<[u64; 2]>,
    /// The record's length agrees with its header: the next record starts after it.
    framed: bool,
}

impl Walk<'_> {
    fn damage(&self, kind: DamageKind, offset: usize, reason: String) -> Damage {
        Damage {
            kind,
            offset: offset as u64,
            reason,
            lost_bytes: (self.bytes.len() - offset) as u64,
            chunk: None,
            in_summary: self.summary_from.is_some(),
        }
    }

    /// Walks the records; returns where it stopped early, if it did.
    fn run(&mut self, visitor: &mut impl Visitor) -> Result<Option<Damage>> {
        let bytes = self.bytes;
        let len = bytes.len();
        let mut pos = mcap::MAGIC.len();
        let mut first = true;
        loop {
            let Some(head) = bytes.get(pos..pos + OPCODE_AND_LENGTH) else {
                if bytes.get(pos) == Some(&op::CHUNK) && self.summary_from.is_none() {
                    return Ok(Some(self.cut_off_chunk(pos, None)));
                }
                let reason = if pos == len {
                    format!("the file ends after {len} bytes without a footer")
                } else {
                    format!(
                        "the file ends inside a record header ({} of its {OPCODE_AND_LENGTH} bytes present)",
                        len - pos
                    )
                };
                return Ok(Some(self.damage(DamageKind::Truncated, pos, reason)));
            };
            let opcode = head[0];
            let body_len = u64::from_le_bytes(le8(&head[1..]));
            let present = (len - pos - OPCODE_AND_LENGTH) as u64;
            if first && opcode != op::HEADER {
                let reason = format!(
                    "the first record is a {} record, not a header",
                    name(opcode)
                );
                return Ok(Some(self.damage(DamageKind::BadRecord, pos, reason)));
            }
            first = false;
            if body_len > present {
                return Ok(Some(self.cut_off(pos, opcode, body_len)));
            }
            let end = pos + OPCODE_AND_LENGTH + body_len as usize;
            let body = &bytes[pos + OPCODE_AND_LENGTH..end];
            let in_data = self.summary_from.is_none();
            match opcode {
                op::CHUNK if in_data => {
                    let index = self.chunk_index;
                    self.chunk_index += 1;
                    match verify_chunk(&bytes[pos..end]) {
                        Ok(records) => {
                            for record in records {
                                if let Flow::Stop(reason) = visitor.record(record)? {
                                    let mut d = self.damage(DamageKind::BadRecord, pos, reason);
                                    d.chunk = Some(self.chunk_info(index, pos, end, None));
                                    return Ok(Some(d));
                                }
                            }
                            self.out.chunks += 1;
                        }
                        Err(bad) => {
                            let mut d = self.damage(bad.kind, pos, bad.reason);
                            d.chunk = Some(self.chunk_info(index, pos, end, bad.log_time));
                            if self.mode == Mode::SkipBadChunks && bad.framed {
                                d.lost_bytes = (end - pos) as u64;
                                self.out.skipped.push(d);
                            } else {
                                return Ok(Some(d));
                            }
                        }
                    }
                }
                op::DATA_END if in_data => {
                    if let Some(d) = self.check_data_crc(pos, body) {
                        match self.mode {
                            Mode::StopAtDamage => return Ok(Some(d)),
                            // Skipped chunks explain a mismatch; without one it is news.
                            Mode::SkipBadChunks if self.out.skipped.is_empty() => {
                                self.out.skipped.push(d);
                            }
                            Mode::SkipBadChunks => {}
                        }
                    }
                    self.summary_from = Some(end);
                    if let Some(d) = self.check_summary_crc_at_tail(end) {
                        return Ok(Some(d));
                    }
                }
                op::FOOTER => return Ok(self.check_end(pos, body, end)),
                0x00 | 0x10..=0x7f => {
                    let reason = format!(
                        "opcode 0x{opcode:02x} is not an MCAP record type (the record framing is damaged)"
                    );
                    return Ok(Some(self.damage(DamageKind::BadRecord, pos, reason)));
                }
                // Indexes and statistics are rebuilt by writers and not needed to read; the
                // summary repeats records of the data section.
                op::MESSAGE_INDEX
                | op::CHUNK_INDEX
                | op::ATTACHMENT_INDEX
                | op::METADATA_INDEX
                | op::STATISTICS
                | op::SUMMARY_OFFSET => {}
                _ if !in_data => {}
                _ => {
                    let record = match mcap::parse_record(opcode, body) {
                        Ok(r) => r,
                        Err(e) => {
                            let reason = format!("{} record does not parse: {e}", name(opcode));
                            return Ok(Some(self.damage(DamageKind::BadRecord, pos, reason)));
                        }
                    };
                    if let Flow::Stop(reason) = visitor.record(record)? {
                        return Ok(Some(self.damage(DamageKind::BadRecord, pos, reason)));
                    }
                }
            }
            pos = end;
        }
    }

    /// The damage of a record at `pos` whose length runs past the end of the file.
    fn cut_off(&mut self, pos: usize, opcode: u8, body_len: u64) -> Damage {
        if opcode == op::CHUNK && self.summary_from.is_none() {
            return self.cut_off_chunk(pos, Some(body_len));
        }
        let reason = format!(
            "the file ends inside a {} record ({} of its {} bytes present)",
            name(opcode),
            self.bytes.len() - pos,
            body_len.saturating_add(OPCODE_AND_LENGTH as u64)
        );
        self.damage(DamageKind::Truncated, pos, reason)
    }

    /// The damage of a chunk record at `pos` that the file ends inside (`body_len`: its length
    /// field, when present).
    fn cut_off_chunk(&mut self, pos: usize, body_len: Option<u64>) -> Damage {
        let present = self.bytes.len() - pos;
        let index = self.chunk_index;
        self.chunk_index += 1;
        let record = &self.bytes[pos..];
        // The writer opens a chunk with all-ones sizes and fills them in when it closes it.
        let unfinished =
            body_len == Some(u64::MAX) || chunk_header(record).is_some_and(|h| h.placeholder);
        // A header whose sizes fit in the file: the length field, not the file, is wrong.
        let framed_len = chunk_header(record)
            .and_then(|h| h.header_len.checked_add(h.compressed_size))
            .filter(|&n| n <= (present - OPCODE_AND_LENGTH) as u64);
        let (kind, reason) = if let (Some(n), Some(body), false) =
            (framed_len, body_len, unfinished)
        {
            (
                DamageKind::BadChunk,
                format!(
                    "the chunk record's length field ({body} bytes) runs past the end of the file, but its header gives {n} bytes: the length field is damaged"
                ),
            )
        } else if unfinished {
            (
                DamageKind::UnfinishedChunk,
                format!(
                    "the file ends inside an unfinished chunk ({present} bytes): its writer stopped before closing it, so its messages are lost"
                ),
            )
        } else {
            (
                DamageKind::Truncated,
                match body_len {
                    Some(body) => format!(
                        "the file ends inside a chunk ({present} of its {} bytes present): its CRC cannot be checked, so its messages are lost",
                        body.saturating_add(OPCODE_AND_LENGTH as u64)
                    ),
                    None => format!(
                        "the file ends inside a chunk's record header ({present} of its {OPCODE_AND_LENGTH} bytes present): its messages are lost"
                    ),
                },
            )
        };
        let log_time = if unfinished {
            None
        } else {
            chunk_times(record)
        };
        let mut d = self.damage(kind, pos, reason);
        d.chunk = Some(ChunkInfo {
            index,
            bytes: present as u64,
            log_time,
            messages: None,
        });
        d
    }

    fn chunk_info(
        &self,
        index: usize,
        pos: usize,
        end: usize,
        log_time: Option<[u64; 2]>,
    ) -> ChunkInfo {
        let log_time = log_time.or_else(|| {
            chunk_header(&self.bytes[pos..end])
                .filter(|h| !h.placeholder)
                .map(|h| h.log_time)
        });
        ChunkInfo {
            index,
            bytes: (end - pos) as u64,
            log_time,
            messages: indexed_messages(&self.bytes[end..]),
        }
    }

    /// The data section's CRC (all bytes before the data end record at `pos`).
    fn check_data_crc(&self, pos: usize, body: &[u8]) -> Option<Damage> {
        let Some(saved) = body
            .get(..4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        else {
            let reason = format!("data end record too short ({} bytes)", body.len());
            return Some(self.damage(DamageKind::BadRecord, pos, reason));
        };
        let computed = crc32fast::hash(&self.bytes[..pos]);
        (saved != 0 && saved != computed).then(|| {
            let reason = format!(
                "the data section does not match its CRC (stored 0x{saved:08x}, computed 0x{computed:08x}); every chunk passed its own CRC, so a record outside the chunks (header, metadata, schema, channel or index) is damaged"
            );
            self.damage(DamageKind::DataCrc, pos, reason)
        })
    }

    /// When the file ends with a footer and the end magic, the summary section (from
    /// `summary_from`) checked against the footer's CRC before its records are walked, so that
    /// damage there is named as such even where it breaks the records' framing.
    fn check_summary_crc_at_tail(&self, summary_from: usize) -> Option<Damage> {
        let footer_at = self
            .bytes
            .len()
            .checked_sub(FOOTER_RECORD + mcap::MAGIC.len())?;
        let footer = &self.bytes[footer_at..footer_at + FOOTER_RECORD];
        let tail_is_footer = footer[0] == op::FOOTER
            && footer[1..OPCODE_AND_LENGTH] == 20u64.to_le_bytes()
            && self.bytes[footer_at + FOOTER_RECORD..] == *mcap::MAGIC;
        if !tail_is_footer || footer_at < summary_from {
            return None;
        }
        self.check_summary_crc(summary_from, footer_at)
    }

    /// The summary section from `summary_from` against the CRC of the footer at `footer_at`.
    fn check_summary_crc(&self, summary_from: usize, footer_at: usize) -> Option<Damage> {
        let f = &self.bytes[footer_at + OPCODE_AND_LENGTH..footer_at + FOOTER_RECORD];
        let saved = u32::from_le_bytes([f[16], f[17], f[18], f[19]]);
        let computed =
            crc32fast::hash(&self.bytes[summary_from..footer_at + OPCODE_AND_LENGTH + 16]);
        (saved != 0 && saved != computed).then(|| {
            let reason = format!(
                "the summary section does not match the CRC in the footer (stored 0x{saved:08x}, computed 0x{computed:08x})"
            );
            self.damage(DamageKind::SummaryCrc, summary_from, reason)
        })
    }

    /// The footer at `pos` (`body` its fields, `end` the byte after it): the summary CRC and
    /// the end magic.
    fn check_end(&mut self, pos: usize, body: &[u8], end: usize) -> Option<Damage> {
        // Without a data end record (conforming writers always write one) there is no known
        // start of the summary to check its CRC from; damage from here on is past the data.
        let summary_from = self.summary_from;
        self.summary_from.get_or_insert(pos);
        if body.len() != 20 {
            let reason = format!("footer record of {} bytes, not 20", body.len());
            return Some(self.damage(DamageKind::BadRecord, pos, reason));
        }
        if let Some(d) = summary_from.and_then(|from| self.check_summary_crc(from, pos)) {
            return Some(d);
        }
        let rest = &self.bytes[end..];
        if !rest.starts_with(mcap::MAGIC) {
            let reason = if mcap::MAGIC.starts_with(rest) {
                format!(
                    "the file ends inside the end magic ({} of its {} bytes present)",
                    rest.len(),
                    mcap::MAGIC.len()
                )
            } else {
                "the footer is not followed by the MCAP magic".to_string()
            };
            return Some(self.damage(DamageKind::BadEnd, end, reason));
        }
        let after = end + mcap::MAGIC.len();
        (after < self.bytes.len()).then(|| {
            let reason = format!("{} bytes follow the end magic", self.bytes.len() - after);
            self.damage(DamageKind::BadEnd, after, reason)
        })
    }
}

/// The fields of a chunk header that locate damage.
struct ChunkHeader {
    log_time: [u64; 2],
    /// The bytes after the fixed fields and the compression string: the compressed size.
    header_len: u64,
    compressed_size: u64,
    uncompressed_size: u64,
    /// Still the writer's placeholder (all-ones sizes): the chunk was never closed.
    placeholder: bool,
}

/// The log-time range in the header of the chunk record starting at `record[0]`, if its first
/// 16 bytes are present.
fn chunk_times(record: &[u8]) -> Option<[u64; 2]> {
    let t = record.get(OPCODE_AND_LENGTH..OPCODE_AND_LENGTH + 16)?;
    Some([u64::from_le_bytes(le8(t)), u64::from_le_bytes(le8(&t[8..]))])
}

/// The header of the chunk record starting at `record[0]` (its opcode), if present whole.
fn chunk_header(record: &[u8]) -> Option<ChunkHeader> {
    let h = record.get(OPCODE_AND_LENGTH..)?;
    let fixed = h.get(..CHUNK_HEADER_FIXED)?;
    let compression_len = u32::from_le_bytes([fixed[28], fixed[29], fixed[30], fixed[31]]) as usize;
    let size_at = CHUNK_HEADER_FIXED.checked_add(compression_len)?;
    let compressed_size = u64::from_le_bytes(le8(h.get(size_at..size_at.checked_add(8)?)?));
    let uncompressed_size = u64::from_le_bytes(le8(&fixed[16..]));
    Some(ChunkHeader {
        log_time: [
            u64::from_le_bytes(le8(fixed)),
            u64::from_le_bytes(le8(&fixed[8..])),
        ],
        header_len: (size_at + 8) as u64,
        compressed_size,
        uncompressed_size,
        placeholder: compressed_size == u64::MAX || uncompressed_size == u64::MAX,
    })
}

/// Checks one whole chunk record (`record` from its opcode to its end) and returns its records,
/// or why it is bad. Nothing of a bad chunk is returned.
fn verify_chunk(record: &[u8]) -> std::result::Result<Vec<Record<'static>>, BadChunk> {
    let body_len = (record.len() - OPCODE_AND_LENGTH) as u64;
    let Some(h) = chunk_header(record) else {
        return Err(BadChunk {
            kind: DamageKind::BadChunk,
            reason: "chunk header does not fit in its record".into(),
            log_time: None,
            framed: false,
        });
    };
    let log_time = (!h.placeholder).then_some(h.log_time);
    if h.header_len.checked_add(h.compressed_size) != Some(body_len) {
        return Err(BadChunk {
            kind: DamageKind::BadChunk,
            reason: format!(
                "chunk record length ({body_len} bytes) does not match its header ({}-byte header + {} compressed bytes)",
                h.header_len, h.compressed_size
            ),
            log_time,
            framed: false,
        });
    }
    let bad = |kind, reason: String| BadChunk {
        kind,
        reason,
        log_time,
        framed: true,
    };
    if h.uncompressed_size > MAX_UNCOMPRESSED_CHUNK {
        return Err(bad(
            DamageKind::BadChunk,
            format!(
                "chunk header claims {} uncompressed bytes (more than {MAX_UNCOMPRESSED_CHUNK})",
                h.uncompressed_size
            ),
        ));
    }
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_UNCOMPRESSED_CHUNK as usize),
    );
    let mut rest = record;
    let mut records = Vec::new();
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                match mcap::parse_record(opcode, data) {
                    Ok(r) => records.push(r.into_owned()),
                    Err(e) => {
                        return Err(bad(
                            DamageKind::BadChunk,
                            format!("a {} record in the chunk does not parse: {e}", name(opcode)),
                        ));
                    }
                }
            }
            Err(mcap::McapError::BadChunkCrc { saved, calculated }) => {
                return Err(bad(
                    DamageKind::ChunkCrc,
                    format!(
                        "chunk CRC mismatch (stored 0x{saved:08x}, computed 0x{calculated:08x})"
                    ),
                ));
            }
            Err(e) => {
                return Err(bad(
                    DamageKind::BadChunk,
                    format!("chunk does not decode: {e}"),
                ));
            }
        }
    }
    Ok(records)
}

/// Messages listed by the message index records at the start of `after` (those a writer puts
/// right after a chunk), if there are any whole ones.
fn indexed_messages(after: &[u8]) -> Option<u64> {
    let mut pos = 0;
    let mut total = None;
    while let Some(head) = after.get(pos..pos + OPCODE_AND_LENGTH) {
        if head[0] != op::MESSAGE_INDEX {
            break;
        }
        let len = u64::from_le_bytes(le8(&head[1..]));
        let body = usize::try_from(len)
            .ok()
            .and_then(|l| after.get(pos + OPCODE_AND_LENGTH..pos + OPCODE_AND_LENGTH + l))?;
        // channel id (u16), then the entries' byte length (u32), 16 bytes per entry.
        let entries = body.get(2..6)?;
        let n = u32::from_le_bytes([entries[0], entries[1], entries[2], entries[3]]) / 16;
        *total.get_or_insert(0) += u64::from(n);
        pos += OPCODE_AND_LENGTH + body.len();
    }
    total
}

/// The first 8 bytes of `b` (callers pass at least 8).
fn le8(b: &[u8]) -> [u8; 8] {
    let mut out = [0; 8];
    out.copy_from_slice(&b[..8]);
    out
}

/// The record type of `opcode`, in words.
pub(crate) fn name(opcode: u8) -> String {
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
