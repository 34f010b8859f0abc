//! Helpers shared by the recordings tests: golden files, scratch folders, recordings rewritten
//! with small chunks, the chunk layout of a file (found independently of the reader under
//! test), and the official Python MCAP reader as a second opinion.
#![allow(dead_code)]

use recordings::read_recording;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A golden recording by file name.
pub(crate) fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(name)
}

/// A fresh scratch folder for one test.
pub(crate) fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-recordings-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `source` rewritten into `dir/chunked.mcap` with small chunks (`chunk_size` bytes target),
/// so that damage can hit one chunk of several; `options` may change the CRC settings.
pub(crate) fn rechunked(
    source: &Path,
    dir: &Path,
    chunk_size: u64,
    options: impl FnOnce(mcap::WriteOptions) -> mcap::WriteOptions,
) -> PathBuf {
    let bytes = std::fs::read(source).unwrap();
    let path = dir.join("chunked.mcap");
    let mut w = options(mcap::WriteOptions::new().chunk_size(Some(chunk_size)))
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    for (name, entries) in read_recording(source).unwrap().metadata {
        w.write_metadata(&mcap::records::Metadata {
            name,
            metadata: entries,
        })
        .unwrap();
    }
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        w.write(&m.unwrap()).unwrap();
    }
    w.finish().unwrap();
    path
}

/// One top-level chunk record of a whole file.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ChunkAt {
    /// Offset of its opcode.
    pub(crate) start: usize,
    /// Record length, opcode and length field included.
    pub(crate) len: usize,
    /// Offset of its compressed records.
    pub(crate) data: usize,
    /// Messages, from the message index records after it.
    pub(crate) messages: usize,
    /// Log-time range from its header.
    pub(crate) log_time: [u64; 2],
}

/// The chunk records of a whole file, walked by hand and counted with the MCAP crate's own
/// linear reader (independent of the reader under test).
pub(crate) fn chunks(bytes: &[u8]) -> Vec<ChunkAt> {
    let mut out = Vec::new();
    let mut pos = 8;
    let le = |b: &[u8]| u64::from_le_bytes(b[..8].try_into().unwrap());
    while pos + 9 <= bytes.len() && bytes[pos] != 0x0f {
        let len = le(&bytes[pos + 1..]) as usize;
        if bytes[pos] == 0x06 {
            let h = &bytes[pos + 9..];
            let compression = u32::from_le_bytes(h[28..32].try_into().unwrap()) as usize;
            out.push(ChunkAt {
                start: pos,
                len: 9 + len,
                data: pos + 9 + 32 + compression + 8,
                messages: 0,
                log_time: [le(h), le(&h[8..])],
            });
        }
        pos += 9 + len;
    }
    let mut k = 0;
    for record in mcap::read::LinearReader::new(bytes).unwrap() {
        match record.unwrap() {
            mcap::records::Record::Chunk { .. } => k += 1,
            mcap::records::Record::MessageIndex(mi) => out[k - 1].messages += mi.records.len(),
            _ => {}
        }
    }
    assert_eq!(k, out.len());
    out
}

/// `bytes` with one bit of the byte at `at` flipped (0x20: an ASCII letter stays one).
pub(crate) fn flipped(bytes: &[u8], at: usize) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[at] ^= 0x20;
    b
}

/// Reads `file` with the official Python MCAP reader, validating every CRC (indexed, through
/// the summary, decoding every message with the protobuf decoder; and linearly), and compares
/// with ours. Skips (with a message) where the Python packages are not installed.
pub(crate) fn standard_reader(file: &Path) {
    let probe = Command::new("python3")
        .args(["-c", "import mcap, mcap_protobuf"])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        eprintln!(
            "SKIP standard MCAP reader check: python3 with mcap and mcap-protobuf-support is not installed"
        );
        return;
    }
    let script = r#"
import sys, json
from mcap.reader import make_reader, NonSeekingReader
from mcap_protobuf.decoder import DecoderFactory
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
    stats = reader.get_summary().statistics.message_count
    decoded = sum(1 for _ in reader.iter_decoded_messages(log_time_order=False))
with open(sys.argv[1], "rb") as f:
    linear = [[c.topic, m.log_time, m.data.hex()] for _, c, m in NonSeekingReader(f, validate_crcs=True).iter_messages()]
print(json.dumps({"stats": stats, "decoded": decoded, "linear": linear}))
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python mcap reader failed on {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ours = read_recording(file).unwrap().messages;
    assert_eq!(v["stats"].as_u64().unwrap() as usize, ours.len());
    assert_eq!(v["decoded"].as_u64().unwrap() as usize, ours.len());
    let linear = v["linear"].as_array().unwrap();
    assert_eq!(linear.len(), ours.len());
    for (l, m) in linear.iter().zip(&ours) {
        let hex: String = m.data.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(l[0].as_str().unwrap(), m.topic);
        assert_eq!(l[1].as_u64().unwrap(), m.log_time);
        assert_eq!(l[2].as_str().unwrap(), hex);
    }
}

/// Whether the Python reader raises a CRC error on `file` (None where it is not installed).
pub(crate) fn standard_reader_rejects(file: &Path) -> Option<bool> {
    let probe = Command::new("python3").args(["-c", "import mcap"]).output();
    if !probe.is_ok_and(|o| o.status.success()) {
        return None;
    }
    let script = r#"
import sys
from mcap.reader import NonSeekingReader
with open(sys.argv[1], "rb") as f:
    for _ in NonSeekingReader(f, validate_crcs=True).iter_messages():
        pass
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(file)
        .output()
        .unwrap();
    Some(!out.status.success())
}
