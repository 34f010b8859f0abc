//! `qloop inspect --recover`: a truncated recording's repaired copy (default name
//! `F.recovered.mcap`) reads back whole; the command says what it copied and what was lost; a
//! whole recording's copy still replays and re-simulates bit for bit.

mod common;
use qloop::replay::{replay, resim};
use recordings::read_recording;
use std::path::{Path, PathBuf};
use std::process::Command;

fn golden() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings/golden/qubit-demo.mcap")
}

fn qloop(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qloop"))
        .env("RUST_LOG", "warn")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn inspect_recover_repairs_a_truncated_recording_and_reports_the_loss() {
    let dir = std::env::temp_dir().join(format!("qloop-inspect-recover-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Inside the fourth of eight chunks: the three before it are recovered.
    let bytes = std::fs::read(common::chunked_golden(&dir)).unwrap();
    let (start, len, _) = common::chunk_records(&bytes)[3];
    let cut = start + len / 2;
    let cut_file = dir.join("lab.mcap");
    std::fs::write(&cut_file, &bytes[..cut]).unwrap();
    let readable = read_recording(&cut_file).unwrap();
    assert!(readable.damage.is_some());
    assert_eq!(readable.messages.len(), 3 * common::PER_CHUNK);

    let (code, out, err) = qloop(&["inspect", "--recover", s(&cut_file)]);
    assert_eq!(code, 0, "{err}");
    let copy = dir.join("lab.recovered.mcap");
    assert!(out.contains(s(&copy)), "{out}");
    assert!(
        out.contains(&format!("copied: {} messages", readable.messages.len())),
        "{out}"
    );
    assert!(
        out.contains(&format!("lost: {} bytes from byte {start}", cut - start)),
        "{out}"
    );
    let rec = read_recording(&copy).unwrap();
    assert_eq!(rec.damage, None);
    assert_eq!(rec.messages, readable.messages);

    let other = dir.join("other.mcap");
    let (code, out, err) = qloop(&[
        "inspect",
        "--recover",
        s(&cut_file),
        "-o",
        s(&other),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("one JSON object");
    assert_eq!(v["messages"], readable.messages.len());
    assert_eq!(v["damage"]["offset"], start);
    assert_eq!(v["complete"], false);
    assert_eq!(v["output"], s(&other));
    assert!(other.exists());
    let (_, inspected, _) = qloop(&["inspect", s(&other), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&inspected).unwrap();
    assert!(v["damage"].is_null());
    assert_eq!(v["messages"], readable.messages.len());

    // -o needs --recover; a missing input is a clear error.
    let (code, _, _) = qloop(&["inspect", s(&cut_file), "-o", s(&other)]);
    assert_eq!(code, 2);
    let (code, _, err) = qloop(&["inspect", "--recover", s(&dir.join("gone.mcap"))]);
    assert_eq!(code, 1);
    assert!(err.contains("gone.mcap"), "{err}");

    // A whole recording: nothing lost, and the copy replays and re-simulates bit for bit.
    let whole = dir.join("whole.mcap");
    let (code, out, err) = qloop(&["inspect", "--recover", s(&golden()), "-o", s(&whole)]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("lost: nothing"), "{out}");
    let rec = read_recording(&whole).unwrap();
    assert_eq!(rec.messages, read_recording(&golden()).unwrap().messages);
    let c = replay(&rec, None, None, 0.0).unwrap();
    assert!(
        c.divergence.is_none() && c.compared > 0,
        "{:?}",
        c.divergence
    );
    let c = resim(&rec).unwrap();
    assert!(
        c.divergence.is_none() && c.compared > 0,
        "{:?}",
        c.divergence
    );
    std::fs::remove_dir_all(&dir).ok();
}
