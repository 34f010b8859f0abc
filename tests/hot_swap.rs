//! Hot swap as a user runs it: `qloop sim`, two `qloop control` nodes (one standby),
//! `qloop record` and 20 `qloop swap` calls, all separate processes, in the default topology
//! (the simulator listens, every other node connects to it) and through `qloop router`. Every
//! swap lands at the step boundary the simulator's reply names, no step runs on the fallback,
//! and no step has two controls on the control key; checked against the recording.

mod common;
use common::{Guard, qloop, wait_with_timeout};

use messages::{Wire, v1};
use recordings::read_recording;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

const EPISODES: u64 = 200;
const STEPS: u64 = 100;
const SWAPS: usize = 20;

/// Where the nodes meet: `sim` are the simulator's session flags, `node` every other node's.
struct Topology {
    sim: Vec<String>,
    node: Vec<String>,
    _router: Option<Guard>,
}

fn default_topology(endpoint: &str) -> Topology {
    Topology {
        sim: vec!["--listen".into(), endpoint.into()],
        node: vec!["--connect".into(), endpoint.into()],
        _router: None,
    }
}

fn router_topology(endpoint: &str) -> Topology {
    let router = Guard(
        qloop()
            .args(["router", "--listen", endpoint])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    Topology {
        sim: vec![
            "--mode".into(),
            "client".into(),
            "--connect".into(),
            endpoint.into(),
        ],
        node: vec!["--connect".into(), endpoint.into()],
        _router: Some(router),
    }
}

fn spawn(args: &[&str], extra: &[String]) -> Guard {
    Guard(
        qloop()
            .args(args)
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

fn wait_ok(child: &mut Child, what: &str, limit: Duration) {
    let status = wait_with_timeout(child, limit);
    assert!(status.success(), "{what} exited with {status}");
}

/// Runs the scenario; returns the swap replies and the path of the recording.
fn swap_twenty_times(topology: &Topology, dir: &Path, run: &str) -> Vec<serde_json::Value> {
    let recording = dir.join("run.mcap");
    let episodes = EPISODES.to_string();
    let mut sim = spawn(
        &[
            "sim",
            "--run",
            run,
            "--episodes",
            &episodes,
            "--steps",
            "100",
            "--timeout-ms",
            "200",
            "--controller",
            "a",
            "--seed",
            "5",
        ],
        &topology.sim,
    );
    let rec_args = ["record", "--run", run, "--idle-s", "3", "-o"];
    let mut recorder = Guard(
        qloop()
            .args(rec_args)
            .arg(&recording)
            .args(&topology.node)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    // The controllers start once the recorder has subscribed (it says so), so that it sees
    // episode 0 from its spec on.
    common::until_recording(&mut recorder.0);
    let control = |id: &str, shadow: bool| {
        let mut args = vec![
            "control",
            "--run",
            run,
            "--policy",
            "greedy",
            "--id",
            id,
            "--episodes",
            &episodes,
            "--idle-s",
            "20",
        ];
        if shadow {
            args.push("--shadow");
        }
        spawn(&args, &topology.node)
    };
    let mut a = control("a", false);
    let mut b = control("b", true);
    // Swap back and forth while the run goes on, 20 times.
    let started = Instant::now();
    let mut replies = Vec::new();
    for i in 0..SWAPS {
        std::thread::sleep(Duration::from_millis(150));
        let to = if i % 2 == 0 { "b" } else { "a" };
        let out = qloop()
            .args(["swap", "--run", run, "--to", to, "--json"])
            .args(&topology.node)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "swap {i} to {to}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(reply["accepted"], true, "{reply}");
        assert_eq!(reply["active"], to, "{reply}");
        replies.push(reply);
    }
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "20 swaps took {:?}",
        started.elapsed()
    );
    wait_ok(&mut sim.0, "sim", Duration::from_secs(120));
    wait_ok(&mut a.0, "controller a", Duration::from_secs(30));
    wait_ok(&mut b.0, "controller b", Duration::from_secs(30));
    wait_ok(&mut recorder.0, "recorder", Duration::from_secs(30));
    replies
}

/// Checks the recording of a run against the swap replies.
fn check_recording(path: &Path, replies: &[serde_json::Value]) {
    let rec = read_recording(path).unwrap();
    assert!(rec.damage.is_none(), "{:?}", rec.damage);
    let mut named: BTreeMap<(u64, u64), (String, Option<f64>)> = BTreeMap::new();
    let mut controls: BTreeMap<(u64, u64), Vec<v1::Control>> = BTreeMap::new();
    let mut outcomes = Vec::new();
    for m in &rec.messages {
        if m.topic.ends_with("/measurement") {
            let x = v1::Measurement::decode_bytes(&m.data).unwrap();
            named.insert((x.episode, x.step), (x.active, x.applied));
        } else if m.topic.ends_with("/control") {
            let c = v1::Control::decode_bytes(&m.data).unwrap();
            controls.entry((c.episode, c.step)).or_default().push(c);
        } else if m.topic.ends_with("/outcome") {
            outcomes.push(v1::Outcome::decode_bytes(&m.data).unwrap());
        }
    }
    assert_eq!(
        named.len() as u64,
        EPISODES * STEPS,
        "measurements recorded"
    );
    assert_eq!(outcomes.len() as u64, EPISODES);
    for o in &outcomes {
        assert_eq!(
            (o.missing, o.rejected),
            (0, 0),
            "episode {}: {o:?}",
            o.episode
        );
    }
    // One control per step on the control key, from the controller its measurement named,
    // and it is the control the simulator applied over the next interval.
    for (&(e, k), (active, _)) in &named {
        let cs = controls.get(&(e, k)).map(Vec::as_slice).unwrap_or(&[]);
        assert_eq!(cs.len(), 1, "episode {e} step {k}: {cs:?}");
        assert_eq!(&cs[0].controller, active, "episode {e} step {k}");
        if let Some((_, Some(applied))) = named.get(&(e, k + 1)) {
            assert_eq!(
                applied.to_bits(),
                cs[0].lambda[0].to_bits(),
                "episode {e} step {k}"
            );
        }
    }
    // Each swap lands where the reply said: that step names the new controller, the step
    // before it the old one.
    let order: Vec<(u64, u64)> = named.keys().copied().collect();
    for r in replies {
        let at = (r["episode"].as_u64().unwrap(), r["step"].as_u64().unwrap());
        let i = order
            .binary_search(&at)
            .unwrap_or_else(|_| panic!("{r}: no such step"));
        assert_eq!(named[&at].0, r["active"].as_str().unwrap(), "{r}");
        assert_ne!(named[&order[i - 1]].0, r["active"].as_str().unwrap(), "{r}");
    }
    let changes = order
        .windows(2)
        .filter(|w| named[&w[0]].0 != named[&w[1]].0)
        .count();
    assert_eq!(
        changes,
        replies.len(),
        "every change of the active controller is a swap"
    );
}

#[test]
fn twenty_swaps_land_at_step_boundaries_in_the_default_topology() {
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let dir = std::env::temp_dir().join(format!("qloop-hotswap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let replies = swap_twenty_times(&default_topology(&endpoint), &dir, "hs");
    check_recording(&dir.join("run.mcap"), &replies);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn twenty_swaps_land_at_step_boundaries_through_a_router() {
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let dir = std::env::temp_dir().join(format!("qloop-hotswap-router-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let replies = swap_twenty_times(&router_topology(&endpoint), &dir, "hs-router");
    check_recording(&dir.join("run.mcap"), &replies);
    std::fs::remove_dir_all(&dir).ok();
}
