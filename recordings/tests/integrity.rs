//! Integrity checks on read: one flipped byte in a chunk, in a record outside the chunks or in
//! the summary is damage named with its offset, chunk and log-time range (never data); a CRC
//! of 0 ("not computed") is accepted; empty and non-MCAP input is an error naming the file;
//! `recover` drops a damaged chunk whole, copies the intact chunks after it, and its copy
//! passes every CRC check (also the official Python reader's, where installed). The writer
//! closes a chunk once its first message is a chunk interval old, so a killed writer leaves
//! everything older readable.

mod common;
use common::{chunks, flipped, golden, rechunked, scratch, standard_reader};
use recordings::{DamageKind, McapLog, RecordingError, read_bytes, read_recording, recover};
use std::time::Duration;

/// The golden qubit recording with small chunks, its bytes and its chunk layout.
fn chunked(dir: &std::path::Path) -> (std::path::PathBuf, Vec<u8>, Vec<common::ChunkAt>) {
    let path = rechunked(&golden("qubit-demo.mcap"), dir, 4096, |o| o);
    let bytes = std::fs::read(&path).unwrap();
    let layout = chunks(&bytes);
    assert!(layout.len() >= 6, "only {} chunks", layout.len());
    (path, bytes, layout)
}

#[test]
fn the_golden_recordings_pass_every_check() {
    for name in ["qubit-demo.mcap", "qubit-cavity.mcap", "ising-n3.mcap"] {
        let rec = read_recording(&golden(name)).unwrap();
        assert_eq!(rec.damage, None, "{name}");
        assert!(!rec.messages.is_empty(), "{name}");
    }
}

#[test]
fn a_flipped_byte_in_any_chunk_stops_reading_before_that_chunk() {
    let dir = scratch("flip-chunk");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap();
    let mut before = 0;
    for (k, c) in layout.iter().enumerate() {
        // A byte of the compressed records, and a byte of the stored CRC.
        let crc_at = c.start + 9 + 24;
        for at in [c.data + (c.start + c.len - c.data) / 2, crc_at] {
            let rec = read_bytes(&flipped(&bytes, at)).unwrap();
            let d = rec.damage.as_ref().expect("a flipped byte read as data");
            assert!(
                matches!(d.kind, DamageKind::ChunkCrc | DamageKind::BadChunk),
                "flip at {at}: {d:?}"
            );
            if at == crc_at {
                assert_eq!(d.kind, DamageKind::ChunkCrc, "{d}");
            }
            assert_eq!(d.offset as usize, c.start, "flip at {at}");
            assert!(!d.in_summary);
            let info = d.chunk.as_ref().unwrap();
            assert_eq!(info.index, k);
            assert_eq!(info.bytes as usize, c.len);
            assert_eq!(info.log_time, Some(c.log_time));
            // Counted from the message indexes after the chunk (a chunk of schemas and
            // channels alone has none).
            let indexed = (c.messages > 0).then_some(c.messages as u64);
            assert_eq!(info.messages, indexed);
            assert_eq!(rec.messages, original.messages[..before], "flip at {at}");
            let text = d.to_string();
            assert!(text.contains(&format!("at byte {}", c.start)), "{text}");
            assert!(text.contains(&format!("chunk {k}")), "{text}");
        }
        before += c.messages;
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_crc_of_zero_means_not_computed_and_is_accepted() {
    let dir = scratch("crc-zero");
    let path = rechunked(&golden("qubit-demo.mcap"), &dir, 4096, |o| {
        o.calculate_chunk_crcs(false)
            .calculate_data_section_crc(false)
            .calculate_summary_section_crc(false)
    });
    let rec = read_recording(&path).unwrap();
    assert_eq!(rec.damage, None);
    assert_eq!(rec.messages.len(), 752);
    let report = recover(&path, &dir.join("copy.mcap")).unwrap();
    assert!(report.complete && report.skipped.is_empty(), "{report:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn damage_outside_the_chunks_fails_the_data_section_crc() {
    let dir = scratch("flip-metadata");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap();
    // The metadata records come first, before any chunk: flip a byte of the first value.
    let at = bytes.windows(4).position(|w| w == b"code").unwrap() + 2;
    assert!(at < layout[0].start);
    let bad = dir.join("bad-metadata.mcap");
    std::fs::write(&bad, flipped(&bytes, at)).unwrap();
    let rec = read_recording(&bad).unwrap();
    let d = rec
        .damage
        .expect("a damaged metadata record went unnoticed");
    assert_eq!(d.kind, DamageKind::DataCrc, "{d}");
    assert!(d.reason.contains("every chunk passed its own CRC"), "{d}");
    // Every chunk passed, so every message precedes the damage.
    assert_eq!(rec.messages, original.messages);
    let report = recover(&bad, &dir.join("copy.mcap")).unwrap();
    assert_eq!(report.skipped.len(), 1);
    assert_eq!(report.skipped[0].kind, DamageKind::DataCrc);
    assert!(!report.complete);
    assert_eq!(report.messages as usize, original.messages.len());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn damage_in_the_summary_is_named_after_every_message() {
    let bytes = std::fs::read(golden("qubit-demo.mcap")).unwrap();
    let original = read_bytes(&bytes).unwrap();
    // Inside the statistics or indexes, 100 bytes before the footer.
    let rec = read_bytes(&flipped(&bytes, bytes.len() - 8 - 29 - 100)).unwrap();
    let d = rec.damage.expect("a damaged summary went unnoticed");
    assert_eq!(d.kind, DamageKind::SummaryCrc, "{d}");
    assert!(d.in_summary);
    assert_eq!(rec.messages, original.messages);
    // A damaged end magic.
    let d = read_bytes(&flipped(&bytes, bytes.len() - 1))
        .unwrap()
        .damage
        .unwrap();
    assert_eq!(d.kind, DamageKind::BadEnd, "{d}");
}

#[test]
fn a_chunk_its_writer_never_closed_is_unfinished_and_has_no_times() {
    let dir = scratch("unfinished");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap();
    // What a killed writer leaves: chunk 2 with the writer's placeholder header (all-ones
    // length and sizes, zero times), cut off 300 bytes in.
    let c = layout[2];
    let mut cut = bytes[..c.start + 300].to_vec();
    cut[c.start + 1..c.start + 9].fill(0xff);
    cut[c.start + 9..c.start + 25].fill(0);
    cut[c.start + 25..c.start + 37].fill(0xff);
    let rec = read_bytes(&cut).unwrap();
    let d = rec.damage.unwrap();
    assert_eq!(d.kind, DamageKind::UnfinishedChunk, "{d}");
    assert_eq!(d.offset as usize, c.start);
    let info = d.chunk.as_ref().unwrap();
    assert_eq!((info.index, info.bytes, info.log_time), (2, 300, None));
    assert!(!d.to_string().contains("1970"), "{d}");
    assert!(!d.to_string().contains("18446744073709551615"), "{d}");
    let n = layout[0].messages + layout[1].messages;
    assert_eq!(rec.messages, original.messages[..n]);
    let file = dir.join("killed.mcap");
    std::fs::write(&file, &cut).unwrap();
    let report = recover(&file, &dir.join("killed.recovered.mcap")).unwrap();
    assert_eq!(report.input_bytes as usize, cut.len());
    assert_eq!(report.messages as usize, n);
    assert_eq!(report.damage.unwrap().kind, DamageKind::UnfinishedChunk);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn empty_text_and_other_input_is_an_error_naming_the_file() {
    let dir = scratch("not-mcap");
    for (name, content) in [
        ("empty.mcap", &b""[..]),
        ("notes.mcap", b"hello, this is text\n"),
        ("short.mcap", b"\x89MCA"),
    ] {
        let file = dir.join(name);
        std::fs::write(&file, content).unwrap();
        let e = read_recording(&file).unwrap_err();
        assert!(matches!(e, RecordingError::NotMcap { .. }), "{name}: {e}");
        let text = e.to_string();
        assert!(
            text.contains(name) && text.contains("not an MCAP file"),
            "{text}"
        );
        let e = recover(&file, &dir.join("x.mcap")).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains("not an MCAP file"), "{e}");
        assert!(!dir.join("x.mcap").exists());
    }
    let e = read_recording(&dir.join("empty.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn recover_drops_a_damaged_chunk_whole_and_copies_the_chunks_after_it() {
    let dir = scratch("recover-flip");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap();
    let k = 3;
    let c = layout[k];
    let bad = dir.join("flipped.mcap");
    std::fs::write(&bad, flipped(&bytes, c.data + 40)).unwrap();
    if let Some(rejects) = common::standard_reader_rejects(&bad) {
        assert!(rejects, "the Python reader accepts the damaged file");
    }
    let out = dir.join("flipped.recovered.mcap");
    let report = recover(&bad, &out).unwrap();
    assert_eq!(report.damage, None, "reading went on to the footer");
    assert!(!report.complete);
    assert_eq!(report.skipped.len(), 1, "{:?}", report.skipped);
    let dropped = &report.skipped[0];
    assert_eq!(dropped.offset as usize, c.start);
    assert_eq!(dropped.lost_bytes as usize, c.len);
    let info = dropped.chunk.as_ref().unwrap();
    assert_eq!(info.index, k);
    assert_eq!(info.log_time, Some(c.log_time));
    assert_eq!(info.messages, Some(c.messages as u64));
    assert_eq!(report.chunks, layout.len() - 1);
    // Exactly the other chunks' messages, in order.
    let first: usize = layout[..k].iter().map(|c| c.messages).sum();
    let mut expected = original.messages[..first].to_vec();
    expected.extend_from_slice(&original.messages[first + c.messages..]);
    let copy = read_recording(&out).unwrap();
    assert_eq!(copy.damage, None);
    assert_eq!(copy.messages, expected);
    assert_eq!(report.messages as usize, expected.len());
    let provenance = &copy.metadata.last().unwrap().1;
    assert!(provenance["skipped"].contains(&format!("at byte {}", c.start)));
    standard_reader(&out);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn channels_defined_only_in_a_dropped_chunk_come_from_the_summary() {
    let dir = scratch("recover-first");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap();
    let c = layout[0];
    let damaged = flipped(&bytes, c.data + 40);
    // With the summary: every message of the other chunks is copied.
    let bad = dir.join("first.mcap");
    std::fs::write(&bad, &damaged).unwrap();
    let out = dir.join("first.recovered.mcap");
    let r = recover(&bad, &out).unwrap();
    assert!(r.channels_from_summary > 0, "{r:?}");
    assert_eq!(r.orphaned_messages, 0);
    let copy = read_recording(&out).unwrap();
    assert_eq!(copy.damage, None);
    assert_eq!(copy.messages, original.messages[c.messages..]);
    standard_reader(&out);
    // Without it (the file cut before the summary): messages on those channels cannot be
    // placed; they are counted, the rest is copied.
    let cut = dir.join("first-cut.mcap");
    std::fs::write(&cut, &damaged[..layout[layout.len() - 1].start]).unwrap();
    let r = recover(&cut, &dir.join("first-cut.recovered.mcap")).unwrap();
    let in_middle: usize = layout[1..layout.len() - 1].iter().map(|c| c.messages).sum();
    assert!(r.orphaned_messages > 0, "{r:?}");
    assert_eq!(r.messages + r.orphaned_messages, in_middle as u64);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_writer_closes_a_chunk_once_its_first_message_is_an_interval_old() {
    let dir = scratch("writer");
    let file = dir.join("live.mcap");
    let log = McapLog::create(&file)
        .unwrap()
        .with_chunk_interval(Duration::from_millis(50))
        .shared();
    for i in 0..10u64 {
        log.write("qloop/run/a/stats", "qloop.v1.LoopStats", &[], i, i)
            .unwrap();
    }
    // No new message: the background thread closes the chunk within about an interval.
    std::thread::sleep(Duration::from_millis(400));
    let live = read_recording(&file).unwrap();
    assert_eq!(
        live.messages.len(),
        10,
        "the idle chunk was not written out"
    );
    assert_eq!(live.damage.unwrap().kind, DamageKind::Truncated);
    log.finish().unwrap();
    let done = read_recording(&file).unwrap();
    assert_eq!(done.damage, None);
    assert_eq!(done.messages.len(), 10);
    let e = log
        .write("qloop/run/a/stats", "qloop.v1.LoopStats", &[], 11, 11)
        .unwrap_err();
    assert!(matches!(e, RecordingError::Finished { .. }), "{e}");

    // Without the thread, a write closes the chunk once it is due: with interval 0, every
    // message gets a chunk of its own.
    let file = dir.join("each.mcap");
    let mut log = McapLog::create(&file)
        .unwrap()
        .with_chunk_interval(Duration::ZERO);
    for i in 0..5u64 {
        log.write("qloop/run/a/stats", "qloop.v1.LoopStats", &[], i, i)
            .unwrap();
    }
    log.finish().unwrap();
    assert_eq!(chunks(&std::fs::read(&file).unwrap()).len(), 5);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn no_single_flipped_byte_goes_unnoticed_or_yields_foreign_messages() {
    let dir = scratch("sweep");
    let (path, bytes, layout) = chunked(&dir);
    let original = read_recording(&path).unwrap().messages;
    // Every byte of the first records' headers, of one chunk's header and of the file's
    // tail, and about 600 bytes spread over the rest.
    let c = layout[1];
    let mut positions: Vec<usize> = (0..64).collect();
    positions.extend(c.start..c.data + 8);
    positions.extend(bytes.len() - 200..bytes.len());
    positions.extend((64..bytes.len()).step_by(bytes.len() / 600));
    for &at in &positions {
        let damaged = flipped(&bytes, at);
        match read_bytes(&damaged) {
            // Only a damaged start magic makes the input something else than MCAP.
            Err(e) => assert!(at < 8, "flip at {at}: {e}"),
            Ok(rec) => {
                assert!(rec.damage.is_some(), "flip at {at} went unnoticed");
                let n = rec.messages.len();
                assert!(n <= original.len(), "flip at {at}");
                assert_eq!(
                    rec.messages,
                    original[..n],
                    "flip at {at}: foreign messages"
                );
            }
        }
    }
    // A chunk length that runs past the end of the file, with an intact header: named as a
    // damaged length, not as a truncation.
    let d = read_bytes(&flipped(&bytes, c.start + 3))
        .unwrap()
        .damage
        .unwrap();
    assert_eq!(d.kind, DamageKind::BadChunk, "{d}");
    assert!(d.reason.contains("length field is damaged"), "{d}");
    // Recovery copies only messages of the original, in order, and its copy is whole.
    for &at in positions.iter().step_by(30) {
        let bad = dir.join("bad.mcap");
        std::fs::write(&bad, flipped(&bytes, at)).unwrap();
        let out = dir.join("bad.recovered.mcap");
        let Ok(report) = recover(&bad, &out) else {
            assert!(at < 8, "recover failed on a flip at {at}");
            continue;
        };
        assert!(!report.complete, "flip at {at}");
        let copy = read_recording(&out).unwrap();
        assert_eq!(copy.damage, None, "flip at {at}");
        let mut rest = original.iter();
        for m in &copy.messages {
            assert!(
                rest.any(|o| o == m),
                "flip at {at}: a message not in the original"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
