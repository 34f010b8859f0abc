//! `recover`: a truncated recording's repaired copy reads back whole, holds exactly what the
//! reader could read from the truncated file (the complete chunks before the cut: a cut-off
//! chunk cannot be checked and is dropped), and its messages are the original's first ones; a
//! whole file round-trips. Checked with the official Python MCAP reader where installed.

mod common;
use common::{chunks, scratch, standard_reader};
use recordings::{Recording, RecoveryReport, read_recording, recover};
use std::path::{Path, PathBuf};

fn golden() -> PathBuf {
    common::golden("qubit-demo.mcap")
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
    assert_eq!(report.input_bytes as usize, cut);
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
    let (start, len) = (chunk[0].start, chunk[0].len);
    // Right after the header; in the metadata; inside the chunk early and late (nothing of a
    // cut-off chunk is used); right after the chunk; in the summary; one byte short of the end.
    let cuts = [
        8 + 9 + 29,
        100,
        start + len / 3,
        start + len - 500,
        start + len + 20,
        bytes.len() - 600,
        bytes.len() - 1,
    ];
    for cut in cuts {
        let r = check_cut(&dir, &original, &bytes, cut);
        if (start..start + len).contains(&cut) {
            assert_eq!(
                r.messages, 0,
                "cut at {cut}: records of a cut-off chunk copied"
            );
            let d = r.damage.as_ref().unwrap();
            assert_eq!(d.offset as usize, start);
            assert_eq!(d.chunk.as_ref().unwrap().index, 0);
        }
        if cut >= start + len {
            assert_eq!(r.messages as usize, original.messages.len(), "cut at {cut}");
            assert_eq!(r.chunks, 1);
        }
        if cut == bytes.len() - 600 || cut == bytes.len() - 1 {
            assert!(r.damage.as_ref().unwrap().in_summary, "cut at {cut}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cuts_inside_a_later_chunk_keep_the_complete_chunks_before_it() {
    let dir = scratch("chunks");
    let path = common::rechunked(&golden(), &dir, 4096, |o| o);
    let bytes = std::fs::read(&path).unwrap();
    let original = read_recording(&path).unwrap();
    assert_eq!(original.messages.len(), 752);
    let chunk = chunks(&bytes);
    assert!(chunk.len() >= 6, "only {} chunks", chunk.len());
    let mut before = 0;
    for (k, c) in chunk.iter().enumerate() {
        for cut in [c.start + 1, c.start + c.len / 2, c.start + c.len - 1] {
            let r = check_cut(&dir, &original, &bytes, cut);
            assert_eq!(r.chunks, k, "cut at {cut} inside chunk {k}");
            assert_eq!(
                r.messages as usize, before,
                "cut at {cut}: not the messages of the complete chunks"
            );
            let d = r.damage.unwrap();
            assert_eq!(d.offset as usize, c.start, "cut at {cut}");
            assert!(!d.in_summary);
            let info = d.chunk.expect("the cut-off chunk is named");
            assert_eq!(info.index, k);
            assert_eq!(info.bytes as usize, cut - c.start);
            // The chunk's log-time range is known once its first 16 bytes are present.
            assert_eq!(
                info.log_time,
                (cut >= c.start + 9 + 16).then_some(c.log_time),
                "cut at {cut}"
            );
        }
        before += c.messages;
    }
    assert_eq!(before, original.messages.len());
    // A sweep of cuts over the whole file agrees with the reader everywhere.
    for cut in (20..bytes.len()).step_by(bytes.len() / 61) {
        check_cut(&dir, &original, &bytes, cut);
    }
    standard_reader(&dir.join(format!(
        "cut-{}.recovered.mcap",
        chunk[3].start + chunk[3].len / 2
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
