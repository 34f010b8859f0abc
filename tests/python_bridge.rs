//! The Python example lab bridge (`examples/python-bridge/`) in place of `qloop sim`, as a lab
//! would run it: its built-in qubit against the Rust simulator's physics, its episodes against
//! `qloop control` and `qloop record` in separate processes on a loopback port, and its
//! validation of bad controls against `qloop sim`'s. The network tests skip themselves (with a
//! message) when `python3` lacks the `eclipse-zenoh` or `protobuf` packages.

mod common;
use common::{Guard, qloop};

use physics::models::QubitParams;
use physics::{EpisodeSpec, ModelSpec, Scheme, Simulator, State, StateData, TargetSpec};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn example(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/python-bridge")
        .join(file)
}

fn python(script: &str) -> Command {
    let mut c = Command::new("python3");
    c.env("PYTHONDONTWRITEBYTECODE", "1").arg(example(script));
    c
}

/// Whether `python3 -c "import <modules>"` works.
fn python_has(modules: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn skip_without_packages(test: &str) -> bool {
    if python_has("zenoh, google.protobuf") {
        return false;
    }
    eprintln!(
        "SKIP {test}: python3 with eclipse-zenoh and protobuf is not installed (pip install eclipse-zenoh==1.10.2 protobuf)"
    );
    true
}

fn spawn(c: &mut Command) -> Guard {
    Guard(c.spawn().expect("cannot start process"))
}

fn wait_with_timeout(child: &mut Guard, limit: Duration, what: &str) {
    let start = Instant::now();
    loop {
        if let Some(status) = child.0.try_wait().unwrap() {
            assert!(status.success(), "{what} failed: {status}");
            return;
        }
        assert!(
            start.elapsed() < limit,
            "{what} did not finish within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn interrupt(child: &Guard) {
    // SAFETY: sending SIGINT to our own child process.
    unsafe {
        libc::kill(child.0.id() as i32, libc::SIGINT);
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-pybridge-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `qloop schema -o DIR/qloop.pb`: the message classes of the Python side come from it.
fn schema(dir: &Path) -> PathBuf {
    let path = dir.join("qloop.pb");
    let out = qloop().arg("schema").arg("-o").arg(&path).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(std::fs::read(&path).unwrap(), messages::FILE_DESCRIPTOR_SET);
    path
}

fn read_json(path: &Path, log: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; bridge log:\n{}",
            path.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        )
    });
    serde_json::from_str(&text).unwrap()
}

/// A bridge process serving run `run` on `endpoint`, its stderr in `DIR/<run>.log`.
fn bridge(
    dir: &Path,
    schema: &Path,
    endpoint: &str,
    run: &str,
    extra: &[&str],
) -> (Guard, PathBuf) {
    let log = dir.join(format!("{run}.log"));
    let mut guard = spawn(
        python("qloop_bridge.py")
            .arg("--schema")
            .arg(schema)
            .args(["--listen", endpoint, "--run", run, "--summary"])
            .arg(dir.join(format!("{run}.json")))
            .args(extra)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    );
    wait_for_line(&mut guard, &log, "bridge serving run");
    (guard, log)
}

/// Waits (up to 20 s) until the log file at `path` of `child` contains `needle`.
fn wait_for_line(child: &mut Guard, path: &Path, needle: &str) {
    let start = Instant::now();
    while !std::fs::read_to_string(path).is_ok_and(|t| t.contains(needle)) {
        if let Some(status) = child.0.try_wait().unwrap() {
            panic!(
                "{} ended ({status}) before saying {needle:?}:\n{}",
                path.display(),
                std::fs::read_to_string(path).unwrap_or_default()
            );
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "{} never said {needle:?}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn control(endpoint: &str, run: &str, policy: &str, episodes: u64) -> Guard {
    spawn(
        qloop()
            .args([
                "control",
                "--connect",
                endpoint,
                "--run",
                run,
                "--policy",
                policy,
            ])
            .args(["--episodes", &episodes.to_string(), "--json"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null()),
    )
}

/// The bridge's built-in qubit is PHYSICS.md system 1 exactly as `physics` integrates it: fed
/// the Rust simulator's record increments and controls (with eps, phi and eta < 1 all
/// non-trivial), its state follows the Rust true state to rounding.
#[test]
fn python_qubit_model_matches_the_rust_simulator() {
    if !python_has("sys") {
        eprintln!("SKIP python_qubit_model_matches_the_rust_simulator: no python3");
        return;
    }
    let params = QubitParams {
        eps: 0.5,
        kappa: 0.8,
        eta: 0.6,
        phi: 0.4,
    };
    let init = [0.3, -0.2, 0.5];
    let spec = EpisodeSpec {
        model: ModelSpec::Qubit(params.clone()),
        scheme: Scheme::Rouchon,
        dt: 0.03,
        steps: 80,
        seed: 11,
        episode: 2,
        initial: StateData::from_state(&State::from_bloch(init).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -4.0,
        lambda_max: 4.0,
        initial_control: 0.0,
    };
    let mut sim = Simulator::new(spec.clone()).unwrap();
    let mut rows = Vec::new();
    for k in 0..spec.steps {
        let lambda = 3.0 * (k as f64 * 0.7).sin();
        let dr = sim.advance(lambda).unwrap().unwrap()[0];
        let t = sim.truth();
        rows.push(serde_json::json!({"lambda": lambda, "dr": dr, "bloch": t.bloch, "fidelity": t.fidelity, "purity": t.purity}));
    }
    let dir = temp_dir("model");
    let data = dir.join("rows.json");
    std::fs::write(&data, serde_json::to_string(&rows).unwrap()).unwrap();
    let script = r#"
import json, sys
sys.path.insert(0, sys.argv[1])
import qloop_bridge as qb
p = json.loads(sys.argv[3])
m = qb.QubitModel(p["eps"], p["kappa"], p["eta"], p["phi"], p["dt"], tuple(p["init"]), rng=None)
worst = 0.0
for row in json.load(open(sys.argv[2])):
    m.step(row["lambda"], row["dr"])
    f, _, r, purity = m.truth((0.0, 1.0, 0.0), 0.0)
    worst = max([worst, abs(f - row["fidelity"]), abs(purity - row["purity"])] + [abs(a - b) for a, b in zip(r, row["bloch"])])
print(worst)
"#;
    let p = serde_json::json!({"eps": params.eps, "kappa": params.kappa, "eta": params.eta, "phi": params.phi, "dt": spec.dt, "init": init});
    let out = Command::new("python3")
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .args(["-c", script])
        .arg(example(""))
        .arg(&data)
        .arg(p.to_string())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let worst: f64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    // Same formula, different operation order: 80 steps of a contraction agree to ~1e-15.
    assert!(
        worst < 1e-12,
        "Python model departs from the Rust simulator by {worst}"
    );
    // The check has teeth: the record drove the state far from where it started.
    let last = rows.last().unwrap()["bloch"].as_array().unwrap().clone();
    let moved: f64 = last
        .iter()
        .zip(init)
        .map(|(a, b)| (a.as_f64().unwrap() - b).abs())
        .sum();
    assert!(moved > 0.1, "the test trajectory barely moved ({moved})");
    std::fs::remove_dir_all(&dir).ok();
}

/// Greedy feedback through the bridge: every step gets its control, the recording of the session
/// replays bit for bit, the record file replays to identical controls, and the qubit ends well
/// above the zero policy's fidelity.
///
/// Bounds: on this scenario (the paper's, eta = 0.7, 100 steps of 0.03, bounds +-4) greedy
/// reaches a mean final fidelity of 0.798 (10000 Rust episodes; 0.798 +- 0.003 over 300 episodes
/// of this bridge), per-episode s.d. 0.054, so 8 episodes have a s.e. of 0.019 and `> 0.7` is 5
/// s.e. below the mean. Zero control keeps rho real (H = 0, c real, real initial state), so the
/// Bloch y component and with it F - 1/2 stay exactly 0.
#[test]
fn bridge_serves_qloop_control_records_and_replays() {
    if skip_without_packages("bridge_serves_qloop_control_records_and_replays") {
        return;
    }
    let dir = temp_dir("serve");
    let schema = schema(&dir);
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let episodes = 8;

    // Greedy, recorded by `qloop record`.
    let csv = dir.join("greedy.csv");
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        "greedy",
        &[
            "--episodes",
            "8",
            "--seed",
            "3",
            "--timeout-ms",
            "5000",
            "--write-record",
            csv.to_str().unwrap(),
        ],
    );
    let mcap = dir.join("greedy.mcap");
    let mut recorder = spawn(
        qloop()
            .args([
                "record",
                "--connect",
                &endpoint,
                "--run",
                "greedy",
                "--output",
            ])
            .arg(&mcap)
            .stderr(Stdio::piped()),
    );
    // The recorder says it is recording once its subscriptions are declared; give them a moment
    // to reach the bridge before a controller starts the first episode.
    let mut lines = BufReader::new(recorder.0.stderr.take().unwrap()).lines();
    let said = lines
        .by_ref()
        .map_while(Result::ok)
        .find(|l| l.contains("recording"));
    assert!(
        said.is_some(),
        "the recorder ended before it started recording"
    );
    std::thread::spawn(move || lines.for_each(drop));
    std::thread::sleep(Duration::from_millis(300));
    let mut c = control(&endpoint, "greedy", "greedy", episodes);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (greedy)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (greedy)");
    std::thread::sleep(Duration::from_millis(300));
    interrupt(&recorder);
    wait_with_timeout(&mut recorder, Duration::from_secs(10), "qloop record");

    let greedy = read_json(&dir.join("greedy.json"), &log);
    let eps = greedy["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), episodes as usize);
    for e in eps {
        assert_eq!(e["controls"], 100, "{e}");
        assert_eq!(e["missing"], 0, "{e}");
        assert_eq!(e["rejected"], 0, "{e}");
    }
    assert_eq!(greedy["controller"], "greedy");
    let mut out = String::new();
    std::io::Read::read_to_string(c.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let ctl: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(ctl["controls"], 800, "{ctl}");
    assert_eq!(ctl["ignored"], 0, "{ctl}");
    let greedy_mean = greedy["mean_final_fidelity"].as_f64().unwrap();
    assert!(
        greedy_mean > 0.7,
        "greedy mean final fidelity {greedy_mean}"
    );

    // The recording of the bridge session is a qloop recording: outcomes, and a bit-exact replay.
    let out = qloop()
        .args(["inspect", "--json"])
        .arg(&mcap)
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let outcomes = v["outcomes"].as_array().unwrap();
    assert_eq!(outcomes.len(), episodes as usize, "{v}");
    for (o, e) in outcomes.iter().zip(eps) {
        assert_eq!(o["missing"], 0);
        assert_eq!(o["final_fidelity"], e["final_fidelity"]);
    }
    let out = qloop().arg("replay").arg(&mcap).output().unwrap();
    assert!(
        out.status.success(),
        "replay of the bridge recording: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("800 controls identical"));

    // The same record played back from the file: greedy answers with the same controls, so the
    // bridge's record of (dr, applied) is identical byte for byte.
    let replayed = dir.join("replayed.csv");
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        "file",
        &[
            "--replay",
            csv.to_str().unwrap(),
            "--timeout-ms",
            "5000",
            "--write-record",
            replayed.to_str().unwrap(),
        ],
    );
    let mut c = control(&endpoint, "file", "greedy", episodes);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (replay)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (replay)");
    let file = read_json(&dir.join("file.json"), &log);
    assert_eq!(file["source"], "replay");
    assert_eq!(file["controls"], 800, "{file}");
    assert!(
        std::fs::read(&csv).unwrap() == std::fs::read(&replayed).unwrap(),
        "replaying the record gave other controls"
    );

    // Zero control on the realtime clock (20 ms period): F stays 1/2 whatever the timing.
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        "zero",
        &[
            "--episodes",
            "2",
            "--steps",
            "20",
            "--clock",
            "realtime",
            "--period-us",
            "20000",
        ],
    );
    let mut c = control(&endpoint, "zero", "zero", 2);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (zero)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (zero)");
    let zero = read_json(&dir.join("zero.json"), &log);
    for e in zero["episodes"].as_array().unwrap() {
        let f = e["final_fidelity"].as_f64().unwrap();
        assert!((f - 0.5).abs() < 1e-12, "{e}");
        assert_eq!(e["rejected"], 0, "{e}");
        // A ~1 ms loop on a 20 ms period: late or missing controls are rare; half is loose.
        assert!(e["controls"].as_u64().unwrap() >= 10, "{e}");
    }
    let zero_mean = zero["mean_final_fidelity"].as_f64().unwrap();
    assert!(
        greedy_mean > zero_mean + 0.2,
        "greedy {greedy_mean} vs zero {zero_mean}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// One of each kind of bad control per step, and skipped steps: the bridge rejects and counts
/// exactly as `qloop sim` does (its outcome, read from its own recording).
#[test]
fn bridge_rejects_bad_controls_like_qloop_sim() {
    if skip_without_packages("bridge_rejects_bad_controls_like_qloop_sim") {
        return;
    }
    let dir = temp_dir("bad");
    let schema = schema(&dir);
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let episodes = ["--episodes", "2", "--steps", "20", "--timeout-ms", "500"];
    let bad = || {
        spawn(
            python("misbehaving_controller.py")
                .arg("--schema")
                .arg(&schema)
                .args(["--connect", &endpoint, "--run", "bad", "--episodes", "2"])
                .args(["--skip-every", "7"])
                .stdout(Stdio::null()),
        )
    };

    let sim_rec = dir.join("sim.mcap");
    let mut sim = spawn(
        qloop()
            .args(["sim", "--listen", &endpoint, "--run", "bad"])
            .args(episodes)
            .arg("--record")
            .arg(&sim_rec)
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    let mut c = bad();
    wait_with_timeout(&mut sim, Duration::from_secs(40), "qloop sim");
    wait_with_timeout(&mut c, Duration::from_secs(10), "misbehaving controller");
    let out = qloop()
        .args(["inspect", "--json"])
        .arg(&sim_rec)
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let sim_counts: Vec<(u64, u64, Value)> = v["outcomes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            let by_reason: serde_json::Map<String, Value> = o["rejections"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| {
                    (
                        r["reason"].as_str().unwrap().to_string(),
                        r["count"].clone(),
                    )
                })
                .collect();
            (
                o["missing"].as_u64().unwrap(),
                o["rejected"].as_u64().unwrap(),
                Value::Object(by_reason),
            )
        })
        .collect();

    let (mut b, log) = bridge(&dir, &schema, &endpoint, "bad", &episodes);
    let mut c = bad();
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge");
    wait_with_timeout(&mut c, Duration::from_secs(10), "misbehaving controller");
    let summary = read_json(&dir.join("bad.json"), &log);
    let bridge_counts: Vec<(u64, u64, Value)> = summary["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["missing"].as_u64().unwrap(),
                e["rejected"].as_u64().unwrap(),
                e["rejections"].clone(),
            )
        })
        .collect();
    assert_eq!(bridge_counts, sim_counts);
    // Steps 6 and 13 of 20 are skipped: 18 answered steps, each with seven bad controls, and a
    // repeat of each answered step but the last (which the next handshake drops).
    let mut want = serde_json::Map::new();
    for reason in [
        "malformed",
        "wrong-episode",
        "future-step",
        "arity",
        "non-finite",
        "out-of-bounds",
        "inactive-controller",
    ] {
        want.insert(reason.into(), 18.into());
    }
    want.insert("repeated-step".into(), 17.into());
    assert_eq!(bridge_counts, vec![(2, 143, Value::Object(want)); 2]);
    std::fs::remove_dir_all(&dir).ok();
}
