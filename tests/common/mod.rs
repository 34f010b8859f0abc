//! Helpers shared by the tests that run the `qloop` binary in child processes.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// The `qloop` binary under test, logging warnings only.
pub(crate) fn qloop() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_qloop"));
    c.env("RUST_LOG", "warn");
    c
}

/// Runs `qloop args`, which must succeed, and parses its stdout as JSON.
pub(crate) fn json(args: &[&str]) -> serde_json::Value {
    let out = qloop().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "qloop {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "qloop {args:?} did not print JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// Runs `qloop args`, which must fail with `needle` in its stderr.
pub(crate) fn fails_with(args: &[&str], needle: &str) {
    let out = qloop().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "qloop {args:?} succeeded");
    assert!(err.contains(needle), "qloop {args:?}: {err}");
}

/// Kills a child process when dropped (a failed assertion must not leave nodes running).
pub(crate) struct Guard(pub(crate) Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Waits for `child` to exit, failing the test after `limit`.
pub(crate) fn wait_with_timeout(child: &mut Child, limit: Duration) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(
            start.elapsed() < limit,
            "process did not finish within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `qloop sim` with `sim_args` on a free loopback port (run `run`, `episodes` episodes,
/// recording to `record`) and `qloop control --policy policy` connected to it, as separate
/// processes in the default topology; both must succeed. The simulator's `--json` report.
pub(crate) fn sim_and_control(
    run: &str,
    sim_args: &[&str],
    policy: &str,
    episodes: u64,
    record: &Path,
) -> serde_json::Value {
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let episodes = episodes.to_string();
    let mut sim = Guard(
        qloop()
            .args(["sim", "--listen", &endpoint, "--run", run, "--json"])
            .args(["--episodes", &episodes])
            .args(sim_args)
            .arg("--record")
            .arg(record)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut control = Guard(
        qloop()
            .args(["control", "--connect", &endpoint, "--run", run])
            .args(["--policy", policy, "--episodes", &episodes])
            .stdout(std::process::Stdio::null())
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
    serde_json::from_str(&out).unwrap()
}

/// Waits (up to 20 s) until a `qloop record` child, its stderr piped, says it is recording
/// (its session connected, its subscriptions declared); the thread returned collects its whole
/// log, for a failure message. Fails the test with that log if it ends or stalls first.
pub(crate) fn until_recording(child: &mut Child) -> std::thread::JoinHandle<String> {
    use std::io::BufRead;
    let stderr = child.stderr.take().expect("the recorder's stderr is piped");
    let (said, heard) = std::sync::mpsc::channel();
    let log = std::thread::spawn(move || {
        let mut log = String::new();
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if line.starts_with("recording ") {
                let _ = said.send(());
            }
            log.push_str(&line);
            log.push('\n');
        }
        log
    });
    if heard.recv_timeout(Duration::from_secs(20)).is_err() {
        let _ = child.kill();
        panic!(
            "the recorder never said it was recording; its log:\n{}",
            log.join().unwrap_or_default()
        );
    }
    log
}

/// Sends SIGINT (Ctrl-C) to `child`.
pub(crate) fn interrupt(child: &Child) {
    // SAFETY: sending SIGINT to our own child process.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
}

/// Messages per chunk of [`chunked_golden`].
pub(crate) const PER_CHUNK: usize = 100;

/// The golden qubit recording (752 messages) written into `dir` again with one chunk per
/// [`PER_CHUNK`] messages (8 chunks), so that damage can hit one chunk of several.
pub(crate) fn chunked_golden(dir: &Path) -> PathBuf {
    let golden =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings/golden/qubit-demo.mcap");
    let rec = recordings::read_recording(&golden).unwrap();
    let path = dir.join("golden-chunked.mcap");
    let mut log = recordings::McapLog::create(&path).unwrap();
    for (name, entries) in &rec.metadata {
        log.metadata(name, entries.clone()).unwrap();
    }
    for (i, m) in rec.messages.iter().enumerate() {
        let schema = messages::keys::schema_for_key(&m.topic).unwrap();
        log.write(&m.topic, schema, &m.data, m.log_time, m.publish_time)
            .unwrap();
        if (i + 1) % PER_CHUNK == 0 {
            log.flush().unwrap();
        }
    }
    log.finish().unwrap();
    path
}

/// Offset, record length and compressed-data offset of every top-level chunk record of an
/// MCAP file, walked by hand.
pub(crate) fn chunk_records(bytes: &[u8]) -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() && bytes[pos] != 0x0f {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 && pos + 9 + 32 <= bytes.len() {
            let compression =
                u32::from_le_bytes(bytes[pos + 9 + 28..pos + 9 + 32].try_into().unwrap());
            out.push((pos, 9 + len, pos + 9 + 32 + compression as usize + 8));
        }
        pos = pos.saturating_add(9 + len);
    }
    out
}
