//! Recordings that prove their integrity, through the CLI: one flipped byte inside a chunk
//! makes `inspect`, `replay`, `resim` and `play` exit non-zero naming the damage (byte offset,
//! chunk), and with `--allow-damaged` they use what precedes it; a truncated file likewise;
//! empty and text files are errors naming the file; `inspect --recover` drops the bad chunk
//! whole, keeps the chunks after it, and its copy passes every CRC check. `qloop sim
//! --record`, `qloop control --record` and `qloop record` finish their file on SIGTERM and
//! SIGINT; after SIGKILL, `--recover` gets everything but about the last second. Every network
//! endpoint is on 127.0.0.1.

mod common;
use common::{Guard, PER_CHUNK, chunk_records, chunked_golden, qloop, wait_with_timeout};

use recordings::read_recording;
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-integrity-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn run(args: &[&str]) -> Output {
    qloop().args(args).output().unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Runs `qloop args`, which must fail with every needle in its stderr.
fn fails_naming(args: &[&str], needles: &[&str]) -> Output {
    let out = run(args);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "qloop {args:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "qloop {args:?}: {n:?} not in {err}");
    }
    out
}

/// Runs `qloop args`, which must succeed, and parses its stdout as JSON.
fn json_ok(args: &[&str]) -> serde_json::Value {
    let out = run(args);
    assert!(
        out.status.success(),
        "qloop {args:?}: {}",
        text(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `qloop play FILE --allow-damaged` on a loopback port of its own, as fast as possible and
/// without waiting for a subscriber; its JSON report.
fn play_allowing_damage(file: &Path) -> serde_json::Value {
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    json_ok(&[
        "play",
        s(file),
        "--listen",
        &endpoint,
        "--rate",
        "0",
        "--wait-s",
        "0",
        "--json",
        "--allow-damaged",
    ])
}

#[test]
fn a_flipped_byte_inside_a_chunk_is_named_and_never_used_as_data() {
    let dir = scratch("flip");
    let whole = chunked_golden(&dir);
    let bytes = std::fs::read(&whole).unwrap();
    let layout = chunk_records(&bytes);
    assert_eq!(layout.len(), 8);
    let (start, len, data) = layout[2];
    let mut damaged = bytes.clone();
    damaged[data + (start + len - data) / 2] ^= 0x20;
    let file = dir.join("flipped.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let at = format!("at byte {start}");
    let before = 2 * PER_CHUNK;

    // Without the flag: every reader exits 1 naming the offset and the chunk.
    for cmd in ["replay", "resim", "play"] {
        let out = fails_naming(&[cmd, s(&file)], &["damaged recording", &at, "(chunk 2"]);
        assert!(
            !text(&out.stderr).contains("diverged"),
            "{cmd}: a divergence reported"
        );
    }
    let out = fails_naming(&["inspect", s(&file)], &[&at, "(chunk 2"]);
    assert!(
        text(&out.stdout).contains("DAMAGED"),
        "{}",
        text(&out.stdout)
    );
    let out = fails_naming(&["inspect", s(&file), "--json"], &[&at]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["messages"], before);
    assert_eq!(v["damage"]["offset"], start);
    assert_eq!(v["damage"]["chunk"]["index"], 2);
    assert_eq!(v["damage"]["chunk"]["messages"], PER_CHUNK);
    assert!(v["damage"]["chunk"]["log_time"].is_array(), "{v}");
    let kind = v["damage"]["kind"].as_str().unwrap();
    assert!(kind == "chunk_crc" || kind == "bad_chunk", "{kind}");

    // With it: what precedes the damage.
    let v = json_ok(&["inspect", s(&file), "--json", "--allow-damaged"]);
    assert_eq!(v["messages"], before);
    let v = json_ok(&["resim", s(&file), "--json", "--allow-damaged"]);
    assert!(v["divergence"].is_null(), "{v}");
    assert!(v["compared"].as_u64().unwrap() > 0);
    assert_eq!(v["damage"]["offset"], start);
    let out = run(&["replay", s(&file), "--allow-damaged"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let said = text(&out.stdout);
    assert!(
        said.contains("replay ok") && said.contains(&format!("only the {before} messages")),
        "{said}"
    );
    let v = play_allowing_damage(&file);
    assert_eq!(v["messages"], before);
    assert_eq!(v["damage"]["offset"], start);

    // Recovery drops chunk 2 whole and keeps the five chunks after it.
    let copy = dir.join("flipped.recovered.mcap");
    let out = run(&["inspect", "--recover", s(&file)]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let said = text(&out.stdout);
    assert!(said.contains(&format!("dropped: {at}")), "{said}");
    assert!(
        said.contains("(chunk 2,") && said.contains("100 messages"),
        "{said}"
    );
    let v = json_ok(&["inspect", s(&copy), "--json"]);
    assert!(v["damage"].is_null(), "{v}");
    assert_eq!(v["messages"], 752 - PER_CHUNK);
    let original = read_recording(&whole).unwrap().messages;
    let mut expected = original[..before].to_vec();
    expected.extend_from_slice(&original[before + PER_CHUNK..]);
    assert_eq!(read_recording(&copy).unwrap().messages, expected);
    python_reader_validates(&copy);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_truncated_recording_is_refused_unless_allowed() {
    let dir = scratch("cut");
    let bytes = std::fs::read(chunked_golden(&dir)).unwrap();
    let (start, len, _) = chunk_records(&bytes)[5];
    let file = dir.join("cut.mcap");
    std::fs::write(&file, &bytes[..start + len / 2]).unwrap();
    let at = format!("at byte {start}");
    for cmd in ["inspect", "replay", "resim", "play"] {
        fails_naming(&[cmd, s(&file)], &[&at, "ends inside a chunk", "(chunk 5"]);
    }
    let out = run(&["resim", s(&file), "--allow-damaged"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let said = text(&out.stdout);
    assert!(
        said.contains("resim ok") && said.contains(&format!("only the {} messages", 5 * PER_CHUNK)),
        "{said}"
    );
    let v = json_ok(&["inspect", "--recover", s(&file), "--json"]);
    assert_eq!(v["messages"], 5 * PER_CHUNK);
    assert_eq!(v["input_bytes"], start + len / 2);
    assert_eq!(v["damage"]["kind"], "truncated");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn empty_and_text_files_are_errors_naming_the_file() {
    let dir = scratch("not-mcap");
    let empty = dir.join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let notes = dir.join("notes.mcap");
    std::fs::write(&notes, b"a text file, not a recording\n").unwrap();
    for file in [&empty, &notes] {
        for args in [
            vec!["inspect", s(file)],
            vec!["inspect", s(file), "--json", "--allow-damaged"],
            vec!["inspect", "--recover", s(file)],
            vec!["replay", s(file), "--allow-damaged"],
            vec!["resim", s(file)],
            vec!["play", s(file), "--allow-damaged"],
        ] {
            fails_naming(&args, &[s(file), "not an MCAP file"]);
        }
    }
    fails_naming(&["inspect", s(&empty)], &["the file is empty"]);
    std::fs::remove_dir_all(&dir).ok();
}

/// Sends `signal` to `child`.
fn send(child: &Child, signal: i32) {
    // SAFETY: signalling our own child process.
    unsafe {
        libc::kill(child.id() as i32, signal);
    }
}

/// A node in a child process whose stderr is read on a thread as it comes (a full pipe would
/// block the node's logging, and with it the node).
struct Node {
    guard: Guard,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl Node {
    fn spawn(mut cmd: std::process::Command) -> Self {
        let mut child = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut pipe = child.stderr.take().unwrap();
        let stderr = std::thread::spawn(move || {
            let mut err = String::new();
            let _ = std::io::Read::read_to_string(&mut pipe, &mut err);
            err
        });
        Self {
            guard: Guard(child),
            stderr: Some(stderr),
        }
    }

    fn child(&self) -> &Child {
        &self.guard.0
    }

    /// Waits for the exit (failing after `limit`); its status code and everything it wrote to
    /// stderr.
    fn exit(&mut self, limit: Duration) -> (Option<i32>, String) {
        let status = wait_with_timeout(&mut self.guard.0, limit);
        let err = self
            .stderr
            .take()
            .map(|t| t.join().unwrap())
            .unwrap_or_default();
        (status.code(), err)
    }
}

/// A simulator serving run `run` on `endpoint` in real time (one step per ms, 50 episodes of
/// 100 steps: longer than any test waits), recording to `file`.
fn realtime_sim(endpoint: &str, run: &str, file: &Path) -> Node {
    let mut c = qloop();
    c.args([
        "sim",
        "--listen",
        endpoint,
        "--run",
        run,
        "--episodes",
        "50",
        "--steps",
        "100",
        "--clock",
        "realtime",
        "--period-us",
        "1000",
        "--record",
        s(file),
    ]);
    Node::spawn(c)
}

fn zero_controller(endpoint: &str, run: &str, record: Option<&Path>) -> Node {
    let mut c = qloop();
    c.args([
        "control",
        "--connect",
        endpoint,
        "--run",
        run,
        "--policy",
        "zero",
    ]);
    if let Some(file) = record {
        c.args(["--record", s(file)]);
    }
    Node::spawn(c)
}

/// Waits until `file` holds at least one closed chunk (the writer closes one a second).
fn wait_for_chunks(file: &Path, limit: Duration) {
    let start = Instant::now();
    loop {
        let bytes = std::fs::read(file).unwrap_or_default();
        if !chunk_records(&bytes).is_empty() {
            return;
        }
        assert!(
            start.elapsed() < limit,
            "{} holds no chunk after {limit:?}",
            file.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `file` is a complete MCAP file (summary, footer, every CRC) with messages, and
/// re-simulates bit for bit when it holds the simulator's traffic.
fn complete(file: &Path, resim: bool) -> usize {
    let rec = read_recording(file).unwrap();
    assert_eq!(rec.damage, None, "{}", file.display());
    assert!(!rec.messages.is_empty(), "{}", file.display());
    if resim {
        let out = run(&["resim", s(file)]);
        assert!(out.status.success(), "{}", text(&out.stderr));
    }
    python_reader_validates(file);
    rec.messages.len()
}

#[test]
fn sigterm_and_sigint_finish_the_recordings_of_every_node() {
    let dir = scratch("signals");
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let (sim_file, control_file, recorder_file) = (
        dir.join("sim.mcap"),
        dir.join("control.mcap"),
        dir.join("all.mcap"),
    );
    let mut sim = realtime_sim(&endpoint, "sig", &sim_file);
    let mut recorder = {
        let mut c = qloop();
        c.args(["record", "--connect", &endpoint, "--run", "sig", "-o"])
            .arg(&recorder_file);
        Node::spawn(c)
    };
    let mut control = zero_controller(&endpoint, "sig", Some(&control_file));
    wait_for_chunks(&control_file, Duration::from_secs(15));
    wait_for_chunks(&recorder_file, Duration::from_secs(15));

    send(control.child(), libc::SIGTERM);
    let (code, err) = control.exit(Duration::from_secs(10));
    assert_eq!(code, Some(143), "{err}");
    assert!(err.contains("SIGTERM: recording"), "{err}");
    complete(&control_file, false);

    send(recorder.child(), libc::SIGTERM);
    let (code, err) = recorder.exit(Duration::from_secs(10));
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("stopped by SIGTERM"), "{err}");
    complete(&recorder_file, false);

    send(sim.child(), libc::SIGINT);
    let (code, err) = sim.exit(Duration::from_secs(10));
    assert_eq!(code, Some(130), "{err}");
    assert!(err.contains("SIGINT: recording"), "{err}");
    complete(&sim_file, true);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn after_sigkill_recovery_gets_all_but_about_the_last_second() {
    let dir = scratch("sigkill");
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let file = dir.join("killed.mcap");
    let mut sim = realtime_sim(&endpoint, "kill", &file);
    let _control = zero_controller(&endpoint, "kill", None);
    wait_for_chunks(&file, Duration::from_secs(15));
    std::thread::sleep(Duration::from_millis(1500));
    let killed_at = transport::unix_ns();
    sim.guard.0.kill().unwrap();
    sim.exit(Duration::from_secs(5));

    fails_naming(&["inspect", s(&file)], &["damaged recording", s(&file)]);
    let size = std::fs::metadata(&file).unwrap().len();
    let out = run(&["inspect", "--recover", s(&file)]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let said = text(&out.stdout);
    assert!(
        said.contains(&format!("of its {size} bytes read")),
        "{said}"
    );
    for bogus in ["18446744073709551615", "1970"] {
        assert!(!said.contains(bogus), "{bogus} in {said}");
    }
    let copy = dir.join("killed.recovered.mcap");
    let rec = read_recording(&copy).unwrap();
    assert_eq!(rec.damage, None);
    let last = rec.messages.iter().map(|m| m.log_time).max().unwrap();
    let lost_s = killed_at.saturating_sub(last) as f64 / 1e9;
    assert!(
        lost_s < 2.0,
        "the recovered copy ends {lost_s:.2} s before the kill"
    );
    python_reader_validates(&copy);
    std::fs::remove_dir_all(&dir).ok();
}

/// Reads `file` with the official Python MCAP reader validating every CRC (skipped, with a
/// message, where it is not installed).
fn python_reader_validates(file: &Path) {
    let probe = std::process::Command::new("python3")
        .args(["-c", "import mcap"])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        eprintln!("SKIP standard MCAP reader check: python3 with mcap is not installed");
        return;
    }
    let script = r#"
import sys
from mcap.reader import make_reader, NonSeekingReader
with open(sys.argv[1], "rb") as f:
    n = sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False))
with open(sys.argv[1], "rb") as f:
    m = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
print(n, m)
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python mcap reader rejects {}: {}",
        file.display(),
        text(&out.stderr)
    );
    let n = read_recording(file).unwrap().messages.len();
    assert_eq!(text(&out.stdout).trim(), format!("{n} {n}"));
}
