//! What is wrong with a damaged or truncated MCAP file, and where.

use crate::logtime::describe_log_range;
use serde::Serialize;

/// The kind of a [`Damage`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DamageKind {
    /// The file ends inside a record or before its footer (cut off, or still being written).
    Truncated,
    /// The file ends inside a chunk the writer never closed (its header still holds the
    /// writer's placeholder sizes): the writer was killed or is still writing.
    UnfinishedChunk,
    /// A chunk's records do not match the CRC stored in its header.
    ChunkCrc,
    /// A chunk whose header or compressed data cannot be decoded.
    BadChunk,
    /// A record that does not parse, or contradicts the records before it.
    BadRecord,
    /// The data section does not match the CRC in its data end record, although every chunk
    /// passed its own CRC: a record outside the chunks is damaged.
    DataCrc,
    /// The summary section does not match the CRC in the footer.
    SummaryCrc,
    /// The footer is not followed by the MCAP magic, or bytes follow the magic.
    BadEnd,
}

impl DamageKind {
    /// The kind's name as in JSON (`chunk_crc`, `truncated`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Truncated => "truncated",
            Self::UnfinishedChunk => "unfinished_chunk",
            Self::ChunkCrc => "chunk_crc",
            Self::BadChunk => "bad_chunk",
            Self::BadRecord => "bad_record",
            Self::DataCrc => "data_crc",
            Self::SummaryCrc => "summary_crc",
            Self::BadEnd => "bad_end",
        }
    }
}

/// The chunk a [`Damage`] lies in.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ChunkInfo {
    /// Position among the file's chunk records (0: the first).
    pub index: usize,
    /// Bytes of the chunk record present in the file (opcode and length included).
    pub bytes: u64,
    /// Log-time range `[start, end]` (ns) from the chunk's header, when the header is present
    /// and holds real times (not the writer's placeholder).
    pub log_time: Option<[u64; 2]>,
    /// Messages in the chunk, from the message index records that follow it, when present.
    pub messages: Option<u64>,
}

/// Where and how an MCAP file is damaged.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Damage {
    /// What is wrong.
    pub kind: DamageKind,
    /// Byte offset of the record where it is (for [`DamageKind::DataCrc`], of the data end
    /// record).
    pub offset: u64,
    /// What is wrong there, in words.
    pub reason: String,
    /// Bytes of the input not used because of it: to the end of the file when reading stopped
    /// here, the chunk's length when only the chunk was skipped.
    pub lost_bytes: u64,
    /// The chunk concerned, for damage in or of a chunk.
    pub chunk: Option<ChunkInfo>,
    /// Whether it lies after the data section: every message was read, only the summary (or
    /// the end of the file) is damaged.
    pub in_summary: bool,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "at byte {}: {}", self.offset, self.reason)?;
        if let Some(c) = &self.chunk {
            write!(f, " (chunk {}, {} bytes", c.index, c.bytes)?;
            if let Some(range) = c.log_time {
                write!(f, ", messages logged {}", describe_log_range(range))?;
            }
            if let Some(n) = c.messages {
                write!(f, ", {n} messages")?;
            }
            write!(f, ")")?;
        }
        if self.in_summary {
            write!(f, "; every message precedes it")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn damage_names_offset_chunk_and_time_range() {
        let d = Damage {
            kind: DamageKind::ChunkCrc,
            offset: 4096,
            reason: "chunk CRC mismatch".into(),
            lost_bytes: 900,
            chunk: Some(ChunkInfo {
                index: 2,
                bytes: 900,
                log_time: Some([1_709_251_199_500_000_000, 1_709_251_200_000_000_000]),
                messages: Some(40),
            }),
            in_summary: false,
        };
        assert_eq!(
            d.to_string(),
            "at byte 4096: chunk CRC mismatch (chunk 2, 900 bytes, messages logged \
             2024-02-29 23:59:59.500000 UTC .. 2024-03-01 00:00:00.000000 UTC (0.500 s), 40 messages)"
        );
        assert_eq!(
            serde_json::to_value(&d).unwrap()["kind"],
            serde_json::json!(d.kind.name())
        );
    }
}
