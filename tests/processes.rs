//! The nodes as separate processes, as a user runs them: `qloop sim`, `qloop control` and
//! `qloop record` on a loopback port; then `inspect`, `replay` and `resim` on the recording,
//! and an official MCAP reader (Python `mcap` + `mcap-protobuf-support`) where installed.

mod common;
use common::{Guard, interrupt, qloop, until_recording, wait_with_timeout};

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn sim_control_and_recorder_as_separate_processes() {
    let port = transport::free_loopback_port().unwrap();
    let endpoint = transport::loopback_endpoint(port);
    let dir = std::env::temp_dir().join(format!("qloop-proc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec_path = dir.join("run.mcap");
    let sim_own = dir.join("sim.mcap");
    // The simulator listens; the recorder and the controller connect.
    let sim = qloop()
        .args([
            "sim",
            "--listen",
            &endpoint,
            "--run",
            "proc",
            "--episodes",
            "3",
            "--steps",
            "25",
            "--seed",
            "4",
            "--json",
            "--record",
        ])
        .arg(&sim_own)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut sim = Guard(sim);
    // Started with the simulator, as a user would from a script; the controller starts the
    // run once the recorder says it is recording, so that it sees every episode.
    let mut recorder = Guard(
        qloop()
            .args([
                "record",
                "--connect",
                &endpoint,
                "--run",
                "proc",
                "--output",
            ])
            .arg(&rec_path)
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let recorder_log = until_recording(&mut recorder.0);
    std::thread::sleep(Duration::from_millis(300));
    let mut control = Guard(
        qloop()
            .args([
                "control",
                "--connect",
                &endpoint,
                "--run",
                "proc",
                "--policy",
                "paqs",
                "--episodes",
                "3",
                "--json",
            ])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(
        wait_with_timeout(&mut sim.0, Duration::from_secs(60)).success(),
        "sim failed"
    );
    assert!(
        wait_with_timeout(&mut control.0, Duration::from_secs(30)).success(),
        "controller failed"
    );
    let mut out = String::new();
    std::io::Read::read_to_string(sim.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let outcomes = v["outcomes"].as_array().unwrap();
    assert_eq!(outcomes.len(), 3);
    for o in outcomes {
        assert_eq!(o["missing"], 0);
        assert_eq!(o["rejected"], 0);
    }
    std::thread::sleep(Duration::from_millis(300));
    interrupt(&recorder.0);
    let status = wait_with_timeout(&mut recorder.0, Duration::from_secs(20));
    assert!(
        status.success(),
        "recorder did not stop cleanly ({status}); its log:\n{}",
        recorder_log.join().unwrap_or_default()
    );
    for file in [&rec_path, &sim_own] {
        check_recording(file);
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn check_recording(file: &Path) {
    let out = qloop()
        .args(["inspect", "--json"])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "inspect {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        v["outcomes"].as_array().unwrap().len(),
        3,
        "{}",
        file.display()
    );
    assert!(v["damage"].is_null());
    for cmd in ["replay", "resim"] {
        let out = qloop().arg(cmd).arg(file).output().unwrap();
        assert!(
            out.status.success(),
            "{cmd} {}: {}",
            file.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    standard_reader(file);
}

/// Decodes every message with the official Python MCAP reader and protobuf decoder.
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
import sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
n = 0
with open(sys.argv[1], "rb") as f:
    for schema, channel, message, proto in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        assert schema.name.startswith("qloop.v1."), schema.name
        n += 1
print(n)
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
    let n: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    let ours = recordings::read_recording(file).unwrap().messages.len();
    assert_eq!(
        n, ours,
        "the standard reader decoded {n} of {ours} messages"
    );
}

/// One simulator process serves three runs at once and one controller process serves all
/// three (`--runs 3` on both): every run completes with no missing step, and the runs see
/// different noise (their final fidelities differ).
#[test]
fn one_process_each_serves_several_runs() {
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let sim = qloop()
        .args([
            "sim", "--listen", &endpoint, "--run", "multi", "--runs", "3", "--steps", "40",
            "--json",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut sim = Guard(sim);
    let mut ctrl = Guard(
        qloop()
            .args([
                "control",
                "--connect",
                &endpoint,
                "--run",
                "multi",
                "--runs",
                "3",
                "--episodes",
                "1",
                "--policy",
                "paqs",
            ])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(wait_with_timeout(&mut ctrl.0, Duration::from_secs(30)).success());
    assert!(wait_with_timeout(&mut sim.0, Duration::from_secs(30)).success());
    let mut out = String::new();
    std::io::Read::read_to_string(sim.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let runs = v["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["run"].as_str().unwrap()).collect();
    assert_eq!(names, ["multi-0", "multi-1", "multi-2"]);
    for r in runs {
        assert_eq!(r["missing"], 0, "{r}");
        assert_eq!(r["episodes"], 1, "{r}");
    }
    let f: Vec<f64> = runs
        .iter()
        .map(|r| r["mean_final_fidelity"].as_f64().unwrap())
        .collect();
    assert!(f[0] != f[1] && f[1] != f[2], "{f:?}");
}
