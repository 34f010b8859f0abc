//! `qloop play`: a recording's payloads go out byte for byte and in order on their recorded keys,
//! at the recorded pace; a lab log's spec and measurements drive a controller node to the
//! recorded controls bit for bit; played spec keys answer queries; the command reports in JSON,
//! loops until Ctrl-C and fails clearly on bad input. Zenoh peers on 127.0.0.1 only.

mod common;
use common::{Guard, qloop};

use controller_node::node::{ControllerConfig, serve as serve_controller};
use messages::keys::RunKeys;
use policies::{PolicyConfig, build};
use qloop::commands::play::{select, topic_filter};
use recordings::{Pace, PlayOptions, RecordedMessage, Recording, play, read_recording};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint};
use zenoh::{Session, Wait};

fn golden_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings/golden/qubit-demo.mcap")
}

fn golden() -> Recording {
    let rec = read_recording(&golden_path()).unwrap();
    assert!(rec.damage.is_none());
    rec
}

fn peers() -> (Session, Session) {
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let a = ZenohOptions::listening(&endpoint).open().unwrap();
    let b = ZenohOptions::connecting(&endpoint).open().unwrap();
    (a, b)
}

fn options(pace: Pace) -> PlayOptions {
    PlayOptions {
        pace,
        repeat: false,
        wait_for_subscriber: Duration::from_secs(5),
    }
}

type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

/// Every sample on `key` as (key, payload), in arrival order.
fn collect(session: &Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Received) {
    let got: Received = Arc::default();
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            if let Ok(mut g) = sink.lock() {
                g.push((
                    s.key_expr().as_str().to_string(),
                    s.payload().to_bytes().into_owned(),
                ));
            }
        })
        .wait()
        .unwrap();
    (sub, got)
}

/// What `got` holds once it has `n` samples or `limit` has passed.
fn wait_for(got: &Received, n: usize, limit: Duration) -> Vec<(String, Vec<u8>)> {
    let deadline = Instant::now() + limit;
    loop {
        let g = got.lock().unwrap().clone();
        if g.len() >= n || Instant::now() > deadline {
            return g;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Payloads per key, in order.
fn by_key(samples: impl IntoIterator<Item = (String, Vec<u8>)>) -> BTreeMap<String, Vec<Vec<u8>>> {
    let mut out: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for (k, p) in samples {
        out.entry(k).or_default().push(p);
    }
    out
}

fn recorded(messages: &[RecordedMessage]) -> Vec<(String, Vec<u8>)> {
    messages
        .iter()
        .map(|m| (m.topic.clone(), m.data.clone()))
        .collect()
}

#[test]
fn every_payload_arrives_byte_identical_and_in_order_at_the_recorded_pace() {
    let rec = golden();
    let (player, listener) = peers();
    let (_sub, got) = collect(&listener, "qloop/**");
    let stop = AtomicBool::new(false);
    let span = (rec.messages.last().unwrap().log_time - rec.messages[0].log_time) as f64 / 1e9;
    assert!(span > 0.1, "the golden recording spans {span} s");
    let expected = by_key(recorded(&rec.messages));
    let counts: BTreeMap<String, u64> = rec
        .channels()
        .into_iter()
        .map(|(t, (_, n))| (t, n as u64))
        .collect();
    for rate in [1.0, 4.0] {
        got.lock().unwrap().clear();
        let report = play(
            &player,
            &rec.messages,
            &options(Pace::Recorded(rate)),
            &stop,
        )
        .unwrap();
        assert!(report.subscriber_matched);
        assert_eq!((report.passes, report.interrupted), (1, false));
        assert_eq!(report.published, counts);
        let received = wait_for(&got, rec.messages.len(), Duration::from_secs(5));
        assert_eq!(received.len(), rec.messages.len(), "rate {rate}");
        assert!(
            by_key(received) == expected,
            "rate {rate}: payloads differ or arrived out of order on some key"
        );
        // The last message is due `span / rate` after the first.
        let want = span / rate;
        assert!(
            report.duration_s >= want && report.duration_s < want + 1.0,
            "rate {rate}: played in {} s, recorded span / rate {want} s",
            report.duration_s
        );
    }
}

#[test]
fn a_played_log_drives_a_controller_to_the_recorded_controls_bit_for_bit() {
    let rec = golden();
    for policy in ["greedy", "paqs"] {
        let run = format!("demo-{policy}");
        let keys = RunKeys::new("qloop", &run).unwrap();
        let filter = topic_filter(&format!("^qloop/run/{run}/(spec|measurement)$")).unwrap();
        let messages = select(&rec, Some(&filter)).unwrap();
        assert_eq!(messages.len(), 62, "{policy}: 2 specs and 60 measurements");
        let want: Vec<Vec<u8>> = rec
            .messages
            .iter()
            .filter(|m| m.topic == keys.control())
            .map(|m| m.data.clone())
            .collect();
        assert_eq!(want.len(), 60);
        let (player, ctrl_session) = peers();
        let (_sub, got) = collect(&player, &keys.control());
        let cfg = ControllerConfig {
            keys: keys.clone(),
            id: policy.into(),
            episodes: Some(2),
            idle: Some(Duration::from_secs(10)),
            ..ControllerConfig::default()
        };
        let p = build(&policy.parse::<PolicyConfig>().unwrap());
        let node = std::thread::spawn(move || serve_controller(&ctrl_session, &cfg, p, None));
        let stop = AtomicBool::new(false);
        let report = play(&player, &messages, &options(Pace::Recorded(1.0)), &stop).unwrap();
        assert!(report.subscriber_matched, "{policy}");
        let served = node.join().unwrap().unwrap();
        assert_eq!(
            (
                served.episodes,
                served.controls,
                served.ignored,
                served.policy_errors
            ),
            (2, 60, 0, 0),
            "{policy}: {served:?}"
        );
        let controls = wait_for(&got, want.len(), Duration::from_secs(5));
        assert_eq!(controls.len(), want.len(), "{policy}");
        for (k, ((_, c), w)) in controls.iter().zip(&want).enumerate() {
            assert_eq!(c, w, "{policy}: control {k} differs from the recorded one");
        }
    }
}

#[test]
fn played_spec_keys_answer_queries_with_the_last_spec_published() {
    let rec = golden();
    let keys = RunKeys::new("qloop", "demo-greedy").unwrap();
    let filter = topic_filter("^qloop/run/demo-greedy/(spec|measurement)$").unwrap();
    let messages = select(&rec, Some(&filter)).unwrap();
    let specs: Vec<Vec<u8>> = messages
        .iter()
        .filter(|m| m.topic == keys.spec())
        .map(|m| m.data.clone())
        .collect();
    assert_eq!(specs.len(), 2);
    assert_ne!(specs[0], specs[1]);
    let (player, client) = peers();
    let (tx, rx) = std::sync::mpsc::channel();
    let _sub = client
        .declare_subscriber(keys.spec())
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .unwrap();
    // At a twentieth of the recorded pace the second spec comes ~120 ms after the first.
    let playing = std::thread::spawn(move || {
        play(
            &player,
            &messages,
            &options(Pace::Recorded(0.05)),
            &AtomicBool::new(false),
        )
    });
    for (i, spec) in specs.iter().enumerate() {
        let published = rx
            .recv_timeout(Duration::from_secs(5))
            .expect("spec published");
        assert_eq!(&published, spec, "spec {i}");
        let replies = client
            .get(keys.spec())
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("no reply to the spec query");
        let sample = reply.result().expect("the spec query failed");
        assert_eq!(
            sample.payload().to_bytes().as_ref(),
            &spec[..],
            "query after spec {i}"
        );
    }
    let report = playing.join().unwrap().unwrap();
    assert_eq!(report.spec_queries, 2);
}

/// Waits for the child with a deadline; returns its stdout.
fn finish(mut child: Guard, limit: Duration) -> String {
    let start = Instant::now();
    while child.0.try_wait().unwrap().is_none() {
        assert!(start.elapsed() < limit, "qloop play did not finish in time");
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = child.0.wait().unwrap();
    let mut out = String::new();
    std::io::Read::read_to_string(child.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(status.success(), "qloop play failed: {status}");
    out
}

#[test]
fn qloop_play_reports_in_json_and_loops_until_interrupted() {
    let rec = golden();
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let listener = ZenohOptions::listening(&endpoint).open().unwrap();
    let (_sub, got) = collect(&listener, "qloop/**");
    let file = golden_path();
    let play_cmd = |extra: &[&str]| {
        let child = qloop()
            .arg("play")
            .arg(&file)
            .args(["--connect", &endpoint, "--json", "--wait-s", "5"])
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        Guard(child)
    };
    // As fast as possible, everything.
    let out = finish(play_cmd(&["--rate", "0"]), Duration::from_secs(20));
    let v: serde_json::Value = serde_json::from_str(&out).expect("one JSON object");
    assert_eq!(v["messages"], rec.messages.len());
    assert_eq!(v["passes"], 1);
    assert!(v["rate"].is_null());
    assert_eq!(v["subscriber_matched"], true);
    assert_eq!(v["keys"].as_array().unwrap().len(), rec.channels().len());
    let received = wait_for(&got, rec.messages.len(), Duration::from_secs(5));
    assert!(by_key(received) == by_key(recorded(&rec.messages)));

    // One run's spec and measurements in a loop, until Ctrl-C.
    got.lock().unwrap().clear();
    let child = play_cmd(&["--loop", "--topics", "demo-greedy/(spec|measurement)$"]);
    let one_pass = 62;
    let received = wait_for(&got, 3 * one_pass, Duration::from_secs(10));
    assert!(
        received.len() >= 3 * one_pass,
        "{} received",
        received.len()
    );
    // SAFETY: sending SIGINT to our own child process.
    unsafe {
        libc::kill(child.0.id() as i32, libc::SIGINT);
    }
    let v: serde_json::Value =
        serde_json::from_str(&finish(child, Duration::from_secs(10))).unwrap();
    assert_eq!(v["loop"], true);
    assert_eq!(v["interrupted"], true);
    assert!(v["passes"].as_u64().unwrap() >= 3, "{v}");
    let pass = by_key(recorded(
        &select(
            &rec,
            Some(&topic_filter("demo-greedy/(spec|measurement)$").unwrap()),
        )
        .unwrap(),
    ));
    let received = wait_for(
        &got,
        v["messages"].as_u64().unwrap() as usize,
        Duration::from_secs(5),
    );
    for (key, payloads) in by_key(received) {
        let one = &pass[&key];
        for (i, p) in payloads.iter().enumerate() {
            assert_eq!(
                p,
                &one[i % one.len()],
                "{key}: message {i} is not the recording repeated"
            );
        }
    }
}

#[test]
fn a_damaged_recording_plays_up_to_its_damage() {
    let dir = std::env::temp_dir().join(format!("qloop-play-damaged-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Inside the fourth of eight chunks: the three chunks before it are played.
    let bytes = std::fs::read(common::chunked_golden(&dir)).unwrap();
    let (start, len, _) = common::chunk_records(&bytes)[3];
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..start + len / 2]).unwrap();
    let readable = read_recording(&cut).unwrap();
    assert!(readable.damage.is_some());
    assert_eq!(readable.messages.len(), 3 * common::PER_CHUNK);
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let listener = ZenohOptions::listening(&endpoint).open().unwrap();
    let (_sub, got) = collect(&listener, "qloop/**");
    let child = qloop()
        .arg("play")
        .arg(&cut)
        .args([
            "--connect",
            &endpoint,
            "--json",
            "--rate",
            "0",
            "--wait-s",
            "5",
            "--allow-damaged",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&finish(Guard(child), Duration::from_secs(20))).unwrap();
    assert_eq!(v["damage"]["offset"], start, "{v}");
    assert_eq!(v["messages"], readable.messages.len());
    let received = wait_for(&got, readable.messages.len(), Duration::from_secs(5));
    assert!(by_key(received) == by_key(recorded(&readable.messages)));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn qloop_play_fails_clearly_on_bad_input() {
    let file = golden_path();
    let file = file.to_str().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (&["/nonexistent/lab.mcap"], "cannot read the recording"),
        (
            &[file, "--topics", "("],
            "is not a valid regular expression",
        ),
        (&[file, "--topics", "^nothing$"], "no channel matches"),
        (&[file, "--rate", "-1"], "-1 for --rate: must be"),
        (&[file, "--wait-s", "-2"], "-2 for --wait-s: must be"),
    ];
    for (args, want) in cases {
        let out = qloop().arg("play").args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?}");
    }
    let out = qloop()
        .args(["play", "/nonexistent/lab.mcap"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/lab.mcap"));
    // The keys are the recorded ones: there is no --run to give.
    let out = qloop()
        .args(["play", file, "--run", "r1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
