//! Nodes that do not share a loopback: through a Zenoh router (`qloop router`, every node a
//! client of it), and on two network namespaces joined by a veth pair with explicit endpoints
//! (`tests/scripts/netns.sh`, skipped with a message where namespaces cannot be made).

mod common;
use common::{Guard, qloop};

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn finish(child: &mut Child, limit: Duration) -> String {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < limit,
            "process did not finish in {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(child.wait().unwrap().success());
    let mut out = String::new();
    if let Some(s) = child.stdout.as_mut() {
        std::io::Read::read_to_string(s, &mut out).unwrap();
    }
    out
}

fn check_outcomes(json: &str, episodes: usize) {
    let v: serde_json::Value =
        serde_json::from_str(json.trim()).unwrap_or_else(|e| panic!("{e}: {json}"));
    let outcomes = v["outcomes"].as_array().unwrap();
    assert_eq!(outcomes.len(), episodes, "{v}");
    for o in outcomes {
        assert_eq!(o["missing"], 0, "{o}");
        assert_eq!(o["rejected"], 0, "{o}");
        // PaQS drives the paper's qubit far above the uncontrolled fidelity of 0.5.
        assert!(o["final_fidelity"].as_f64().unwrap() > 0.55, "{o}");
    }
}

#[test]
fn simulator_and_controller_as_clients_of_a_router() {
    let port = transport::free_loopback_port().unwrap();
    let endpoint = transport::loopback_endpoint(port);
    let _router = Guard(
        qloop()
            .args(["router", "--listen", &endpoint])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // A client session fails to open when its router is not up yet: wait until a client
    // session opens (an open TCP port alone can precede the router's readiness under load).
    let start = Instant::now();
    let probe = transport::ZenohOptions {
        mode: Some(transport::Mode::Client),
        ..transport::ZenohOptions::connecting(&endpoint)
    };
    while probe.open().is_err() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the router never accepted a client"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let client = |args: &[&str]| {
        let mut c = qloop();
        c.args(args).args([
            "--mode",
            "client",
            "--connect",
            &endpoint,
            "--run",
            "routed",
        ]);
        c
    };
    let mut sim = Guard(
        client(&["sim", "--episodes", "3", "--steps", "40", "--json"])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut ctrl = Guard(
        client(&["control", "--policy", "paqs", "--episodes", "3"])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let out = finish(&mut sim.0, Duration::from_secs(60));
    finish(&mut ctrl.0, Duration::from_secs(60));
    check_outcomes(&out, 3);
}

#[test]
fn simulator_and_controller_on_two_network_namespaces() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/scripts/netns.sh");
    let out = Command::new("bash")
        .args([script, env!("CARGO_BIN_EXE_qloop")])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    if out.status.code() == Some(77) {
        eprintln!("{}", stdout.trim());
        return;
    }
    assert!(
        out.status.success(),
        "netns.sh failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    check_outcomes(&stdout, 2);
}
