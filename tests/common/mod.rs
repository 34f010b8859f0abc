//! Helpers shared by the tests that run the `qloop` binary in child processes.
#![allow(dead_code)]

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

/// Sends SIGINT (Ctrl-C) to `child`.
pub(crate) fn interrupt(child: &Child) {
    // SAFETY: sending SIGINT to our own child process.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
}
