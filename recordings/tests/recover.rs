//! `recover`: a truncated recording's repaired copy reads back whole, holds exactly what the
//! reader could read from the truncated file, and its messages are the original's first ones;
//! a whole file round-trips. Checked with the official Python MCAP reader where installed.

use recordings::{Recording, RecoveryReport, read_recording, recover};
use std::path::{Path, PathBuf};
use std::process::Command;

fn golden() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("golden/qubit-demo.mcap")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-recover-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The golden recording rewritten with small chunks (4 KiB target), so that a cut can fall
/// after some complete chunks and inside a later one.
fn many_chunks(dir: &Path) -> PathBuf {
    let bytes = std::fs::read(golden()).unwrap();
    let path = dir.join("chunked.mcap");
    let mut w = mcap::WriteOptions::new()
        .chunk_size(Some(4096))
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        w.write(&m.unwrap()).unwrap();
    }
    w.finish().unwrap();
    path
}

/// Offset and length of each top-level chunk record of a whole file, with its message count
/// from the message index records the writer put after it (independent of the readers tested).
fn chunks(bytes: &[u8]) -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() && bytes[pos] != 0x0f {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            out.push((pos, 9 + len, 0));
        }
        pos += 9 + len;
    }
    let mut k = 0;
    for record in mcap::read::LinearReader::new(bytes).unwrap() {
        match record.unwrap() {
            mcap::records::Record::Chunk { .. } => k += 1,
            mcap::records::Record::MessageIndex(mi) => out[k - 1].2 += mi.records.len(),
            _ => {}
        }
    }
    assert_eq!(k, out.len());
    out
}

/// Cuts `original` at `cut`, recovers the cut file and checks the copy against the reader's view
/// of the cut file and against the original. Returns the report.
fn check_cut(dir: &Path, original: &Recording, bytes: &[u8], cut: usize) -> RecoveryReport {
    let cut_path = dir.join(format!("cut-{cut}.mcap"));
    std::fs::write(&cut_path, &bytes[..cut]).unwrap();
    let readable = read_recording(&cut_path).unwrap();
    assert!(
        readable.damage.is_some(),
        "cut at {cut}: no damage reported"
    );
    let out = dir.join(format!("cut-{cut}.recovered.mcap"));
    let report = recover(&cut_path, &out).unwrap();
    let copy = read_recording(&out).unwrap();
    assert_eq!(copy.damage, None, "cut at {cut}: the copy is damaged");
    assert_eq!(
        copy.messages.len(),
        readable.messages.len(),
        "cut at {cut}: the copy holds another count than the reader read"
    );
    assert_eq!(
        report.messages as usize,
        copy.messages.len(),
        "cut at {cut}"
    );
    let n = copy.messages.len();
    assert!(n <= original.messages.len());
    for (i, (c, o)) in copy.messages.iter().zip(&original.messages).enumerate() {
        assert_eq!(c, o, "cut at {cut}: message {i} differs");
    }
    // Metadata records before the cut survive, followed by the recovery's own record.
    let (recovery, kept) = copy.metadata.split_last().unwrap();
    assert_eq!(recovery.0, "qloop-recovery");
    assert_eq!(kept, &readable.metadata[..], "cut at {cut}: metadata");
    assert!(
        report
            .damage
            .as_ref()
            .is_some_and(|d| d.offset as usize <= cut)
    );
    assert!(!report.complete);
    report
}

#[test]
fn truncated_golden_recordings_recover_what_the_reader_reads() {
    let dir = scratch("golden");
    let bytes = std::fs::read(golden()).unwrap();
    let original = read_recording(&golden()).unwrap();
    assert!(original.damage.is_none());
    let chunk = chunks(&bytes);
    assert_eq!(chunk.len(), 1, "the golden recording is one chunk");
    let (start, len, _) = chunk[0];
    // Right after the header; in the metadata; inside the chunk early (nothing decodes yet) and
    // late (its first records decode from the present bytes); right after the chunk; in the
    // summary; one byte short of the end.
    let cuts = [
        8 + 9 + 29,
        100,
        start + len / 3,
        start + len - 500,
        start + len + 20,
        bytes.len() - 600,
        bytes.len() - 1,
    ];
    let mut partial = 0;
    for cut in cuts {
        let r = check_cut(&dir, &original, &bytes, cut);
        partial = partial.max(r.partial_chunk_messages);
        if cut >= start + len {
            assert_eq!(r.messages as usize, original.messages.len(), "cut at {cut}");
            assert_eq!(r.chunks, 1);
        }
        if cut == bytes.len() - 600 || cut == bytes.len() - 1 {
            assert!(r.damage.as_ref().unwrap().in_summary, "cut at {cut}");
        }
    }
    assert!(
        partial > 0,
        "no cut inside the chunk recovered any of its records"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cuts_inside_a_later_chunk_keep_the_complete_chunks_before_it() {
    let dir = scratch("chunks");
    let path = many_chunks(&dir);
    let bytes = std::fs::read(&path).unwrap();
    let original = read_recording(&path).unwrap();
    assert_eq!(original.messages.len(), 752);
    let chunk = chunks(&bytes);
    assert!(chunk.len() >= 6, "only {} chunks", chunk.len());
    let mut before = 0;
    for (k, &(start, len, messages)) in chunk.iter().enumerate() {
        for cut in [start + 1, start + len / 2, start + len - 1] {
            let r = check_cut(&dir, &original, &bytes, cut);
            assert_eq!(r.chunks, k, "cut at {cut} inside chunk {k}");
            assert_eq!(
                (r.messages - r.partial_chunk_messages) as usize,
                before,
                "cut at {cut}: not the messages of the complete chunks"
            );
            let d = r.damage.unwrap();
            assert_eq!(d.offset as usize, start, "cut at {cut}");
            assert!(!d.in_summary);
            // The chunk's log-time range is known once its first 16 bytes are present.
            assert_eq!(
                d.chunk_log_time.is_some(),
                cut >= start + 9 + 16,
                "cut at {cut}"
            );
        }
        before += messages;
    }
    assert_eq!(before, original.messages.len());
    // A sweep of cuts over the whole file agrees with the reader everywhere.
    for cut in (20..bytes.len()).step_by(bytes.len() / 61) {
        check_cut(&dir, &original, &bytes, cut);
    }
    standard_reader(&dir.join(format!(
        "cut-{}.recovered.mcap",
        chunk[3].0 + chunk[3].1 / 2
    )));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_whole_recording_round_trips() {
    let dir = scratch("whole");
    let original = read_recording(&golden()).unwrap();
    let out = dir.join("copy.mcap");
    let r = recover(&golden(), &out).unwrap();
    assert!(r.complete && r.damage.is_none(), "{r:?}");
    assert_eq!(r.messages as usize, original.messages.len());
    assert_eq!(r.partial_chunk_messages, 0);
    assert_eq!(r.channels, original.channels().len());
    assert_eq!(r.topics.values().sum::<u64>(), r.messages);
    let copy = read_recording(&out).unwrap();
    assert_eq!(copy.damage, None);
    assert_eq!(copy.messages, original.messages);
    assert_eq!(
        copy.metadata[..original.metadata.len()],
        original.metadata[..]
    );
    let provenance = &copy.metadata.last().unwrap().1;
    assert_eq!(provenance["damage"], "none");
    assert_eq!(provenance["recovered_messages"], "752");
    // Refuses to overwrite its input; rejects a file that is not MCAP.
    assert!(recover(&out, &out).is_err());
    let text = dir.join("not.mcap");
    std::fs::write(&text, "hello").unwrap();
    let e = recover(&text, &dir.join("x.mcap")).unwrap_err().to_string();
    assert!(e.contains("not an MCAP file"), "{e}");
    assert!(!dir.join("x.mcap").exists());
    let e = recover(&dir.join("missing.mcap"), &dir.join("y.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.mcap"), "{e}");
    standard_reader(&out);
    std::fs::remove_dir_all(&dir).ok();
}

/// Reads `file` with the official Python MCAP reader (indexed, through the summary, decoding
/// every message with the protobuf decoder; and linearly) and compares with ours.
fn standard_reader(file: &Path) {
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
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    stats = reader.get_summary().statistics.message_count
    decoded = sum(1 for _ in reader.iter_decoded_messages(log_time_order=False))
with open(sys.argv[1], "rb") as f:
    linear = [[c.topic, m.log_time, m.data.hex()] for _, c, m in NonSeekingReader(f).iter_messages()]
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
