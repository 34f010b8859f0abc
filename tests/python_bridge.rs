//! The Python example lab bridge (`examples/python-bridge/`) in place of `qloop sim`, as a lab
//! would run it: its built-in qubit and its operator model (a model file's, with two record
//! channels and two controls) against the Rust simulator's physics, its protocol session
//! (`qloop_protocol.py`) against the Rust `protocol::SimSession` input for input, its episodes
//! against `qloop control`, `qloop record` and `qloop swap` (Zenoh clients of the bridge's
//! listening peer) in separate processes on a loopback port, and its validation of bad controls
//! against `qloop sim`'s. The tests skip themselves (with a message) when `python3` lacks the
//! `eclipse-zenoh` or `protobuf` packages they need.
//!
//! Why this file is long: each test starts the Python bridge as a process and shares its
//! launcher, its skip logic and the generated session inputs (3,695 of them) with the others;
//! the differential test's input generator is most of the length.

mod common;
use common::{Guard, qloop};

use messages::{Wire, v1};
use physics::models::QubitParams;
use physics::{Controls, EpisodeSpec, ModelSpec, Scheme, Simulator, State, StateData, TargetSpec};
use prost::Message;
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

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

/// Serialises the tests that run nodes: each times its loop, and on a small machine they would
/// starve one another.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static NODES: Mutex<()> = Mutex::new(());
    NODES
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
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

fn signal(child: &Guard, sig: i32) {
    // SAFETY: sending a signal to our own child process.
    unsafe {
        libc::kill(child.0.id() as i32, sig);
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-pybridge-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs the Python `script` with the example's folder and then `args` as its arguments, which
/// must succeed; its standard output.
fn python_script(script: &str, args: &[&std::ffi::OsStr]) -> Vec<u8> {
    let out = Command::new("python3")
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .args(["-c", script])
        .arg(example(""))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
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

/// `qloop control` (a Zenoh client of the bridge) serving run `run` with `policy`.
fn control(endpoint: &str, run: &str, policy: &str, episodes: u64, extra: &[&str]) -> Guard {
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
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null()),
    )
}

/// The JSON report a finished `qloop control` printed.
fn report(c: &mut Guard) -> Value {
    let mut out = String::new();
    std::io::Read::read_to_string(c.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("qloop control printed {out:?}: {e}"))
}

/// `qloop record` of run `run` into `path`, once its subscriptions are declared (and given a
/// moment to reach the bridge before a controller starts the first episode).
fn recorder(endpoint: &str, run: &str, path: &Path) -> Guard {
    let mut recorder = spawn(
        qloop()
            .args(["record", "--connect", endpoint, "--run", run, "--output"])
            .arg(path)
            .stderr(Stdio::piped()),
    );
    common::until_recording(&mut recorder.0);
    std::thread::sleep(Duration::from_millis(300));
    recorder
}

/// Stops a recorder with Ctrl-C, once the last messages had time to arrive (a second: 300 ms
/// lost the last control of a run once under a loaded CI run; the recorder cannot stop on
/// idleness here, as the bad-controls run has gaps of its 1.5 s step timeout).
fn stop_recorder(mut recorder: Guard) {
    std::thread::sleep(Duration::from_secs(1));
    signal(&recorder, libc::SIGINT);
    wait_with_timeout(&mut recorder, Duration::from_secs(10), "qloop record");
}

/// `qloop swap --to <to> --json` against the bridge: whether it exited 0, and the reply.
fn swap(endpoint: &str, run: &str, to: &str) -> (bool, Value) {
    let out = qloop()
        .args([
            "swap",
            "--connect",
            endpoint,
            "--run",
            run,
            "--to",
            to,
            "--json",
        ])
        .output()
        .unwrap();
    let reply = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "qloop swap printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.success(), reply)
}

/// Waits (up to 20 s) until a Zenoh client session to `endpoint` opens: the simulator listens.
fn wait_until_listening(endpoint: &str) {
    let start = Instant::now();
    loop {
        match transport::ZenohOptions::connecting(endpoint).open() {
            Ok(session) => {
                session.close().wait().unwrap();
                return;
            }
            Err(e) => assert!(
                start.elapsed() < Duration::from_secs(20),
                "nobody listens on {endpoint}: {e}"
            ),
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The raw spec payloads of a recording, by episode.
fn recorded_specs(rec: &recordings::Recording) -> BTreeMap<u64, Vec<u8>> {
    rec.messages
        .iter()
        .filter(|m| m.topic.ends_with("/spec"))
        .map(|m| {
            let spec = v1::EpisodeSpec::decode_bytes(&m.data).unwrap();
            (spec.episode, m.data.clone())
        })
        .collect()
}

/// The bridge's built-in qubit is docs/physics.md, system 1 exactly as `physics` integrates it: fed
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
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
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
    m.step((row["lambda"],), row["dr"])
    f, _, r, purity = m.truth((0.0, 1.0, 0.0), (0.0,))
    worst = max([worst, abs(f - row["fidelity"]), abs(purity - row["purity"])] + [abs(a - b) for a, b in zip(r, row["bloch"])])
print(worst)
"#;
    let p = serde_json::json!({"eps": params.eps, "kappa": params.kappa, "eta": params.eta, "phi": params.phi, "dt": spec.dt, "init": init});
    let p = p.to_string();
    let out = python_script(script, &[data.as_os_str(), p.as_ref()]);
    let worst: f64 = String::from_utf8_lossy(&out).trim().parse().unwrap();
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

// ---------------------------------------------------------------------------------------------
// The bridge's protocol session against the Rust one

/// A small deterministic generator (xorshift64*), so that the scripted sessions are the same on
/// every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn chance(&mut self, p: f64) -> bool {
        ((self.next() >> 11) as f64 / (1u64 << 53) as f64) < p
    }
    fn pick<'a>(&mut self, items: &[&'a str]) -> &'a str {
        items[self.below(items.len() as u64) as usize]
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A float's bits in hex: decisions are compared exactly (JSON numbers need not round-trip).
fn bits(x: f64) -> String {
    format!("{:016x}", x.to_bits())
}

/// The bits of every value of a control.
fn all_bits(c: &[f64]) -> Vec<String> {
    c.iter().map(|x| bits(*x)).collect()
}

/// Odd payloads, for every message type the session decodes: not protobuf; field 1 with the
/// wrong wire type (an error for prost, an unknown field to Python's parser, which the bridge
/// must refuse too); field 1 as bytes (invalid UTF-8 or the wrong wire type); a truncated varint;
/// a packed `double` field of 3 bytes (Control) or a string (ControllerStatus); field 7 as a
/// varint (a fixed64 in ControllerStatus, unknown elsewhere); an unknown field and an empty group,
/// which both decoders skip.
const ODD_PAYLOADS: [&[u8]; 8] = [
    b"\xff\xff\xff",
    b"\x0d\x01\x02\x03\x04",
    b"\x0a\x02\xff\xfe",
    b"\x10\xff",
    b"\x1a\x03\x01\x02\x03",
    b"\x38\x01",
    b"\x7a\x01\x41",
    b"\x4b\x4c",
];

/// Inputs given to the Rust `protocol::SimSession` and the decisions it made, as JSON, to be
/// replayed on the Python bridge's `qloop_protocol.SimSession`.
#[derive(Default)]
struct Script {
    ops: Vec<Value>,
    want: Vec<Value>,
    session: Option<protocol::SimSession>,
}

impl Script {
    fn s(&mut self) -> &mut protocol::SimSession {
        self.session.as_mut().expect("a session")
    }

    fn push(&mut self, op: Value, out: Value) {
        self.ops.push(op);
        self.want.push(out);
    }

    fn new_session(&mut self, run: &str, active: Option<&str>, zero: bool, realtime: bool) {
        let fallback = if zero {
            protocol::FallbackRule::Zero
        } else {
            protocol::FallbackRule::Hold
        };
        self.session = Some(protocol::SimSession::new(
            run,
            active.map(str::to_string),
            fallback,
            realtime,
        ));
        let fallback = if zero { "zero" } else { "hold" };
        self.push(
            json!({"op": "new", "run": run, "active": active, "fallback": fallback, "realtime": realtime}),
            Value::Null,
        );
    }

    fn begin(&mut self, spec: &EpisodeSpec, wire: Vec<u8>) {
        self.s().begin(spec.clone(), wire.clone());
        self.push(json!({"op": "begin", "spec": hex(&wire)}), Value::Null);
    }

    fn status(&mut self, payload: Vec<u8>) -> protocol::StatusEvent {
        let e = self.s().on_status(&payload);
        let out = match &e {
            protocol::StatusEvent::Malformed => json!(["malformed", "", false]),
            protocol::StatusEvent::Ignored => json!(["ignored", "", false]),
            protocol::StatusEvent::WrongSpec { id } => json!(["wrong-spec", id, false]),
            protocol::StatusEvent::Ready { id, became_active } => {
                json!(["ready", id, became_active])
            }
        };
        self.push(json!({"op": "status", "payload": hex(&payload)}), out);
        e
    }

    fn control(&mut self, payload: Vec<u8>) -> protocol::ControlEvent {
        let e = self.s().on_control(&payload);
        let out = match &e {
            protocol::ControlEvent::Accepted {
                step,
                lambda,
                controller,
            } => json!(["accepted", step, all_bits(lambda), controller, ""]),
            protocol::ControlEvent::Late { step, lambda } => {
                json!(["late", step, all_bits(lambda), "", ""])
            }
            protocol::ControlEvent::Rejected(why) => {
                json!(["rejected", 0, all_bits(&[0.0]), "", why.name()])
            }
            protocol::ControlEvent::OutsideEpisode => {
                json!(["outside", 0, all_bits(&[0.0]), "", ""])
            }
        };
        self.push(json!({"op": "control", "payload": hex(&payload)}), out);
        e
    }

    fn swap(&mut self, payload: Vec<u8>) -> v1::SwapReply {
        let reply = self.s().on_swap(&payload);
        self.push(
            json!({"op": "swap", "payload": hex(&payload)}),
            json!(hex(&reply.encode_to_vec())),
        );
        reply
    }

    fn measurement(&mut self, step: u64, t: f64, dr: f64, applied: Controls) -> Option<v1::Active> {
        let (m, announce) = self.s().measurement(step, t, vec![dr], applied);
        self.push(
            json!({"op": "measurement", "step": step, "t": t, "dr": [dr], "applied": &applied[..]}),
            json!([
                hex(&m.encode_to_vec()),
                announce.as_ref().map(|a| hex(&a.encode_to_vec()))
            ]),
        );
        announce
    }

    fn can_start(&mut self) -> bool {
        let yes = self.s().can_start();
        self.push(json!({"op": "can_start"}), json!(yes));
        yes
    }

    fn hand_over(&mut self) -> Option<String> {
        let who = self.s().hand_over();
        self.push(json!({"op": "hand_over"}), json!(who));
        who
    }

    fn start(&mut self) {
        self.s().start();
        self.push(json!({"op": "start"}), Value::Null);
    }

    fn answered(&mut self) -> bool {
        let yes = self.s().answered();
        self.push(json!({"op": "answered"}), json!(yes));
        yes
    }

    fn missing(&mut self) -> Controls {
        let held = self.s().missing();
        self.push(json!({"op": "missing"}), json!(all_bits(&held)));
        held
    }

    fn held(&mut self) -> Controls {
        let held = self.s().held();
        self.push(json!({"op": "held"}), json!(all_bits(&held)));
        held
    }

    fn active(&mut self) -> Option<String> {
        let who = self.s().active().map(str::to_string);
        self.push(json!({"op": "active"}), json!(who));
        who
    }

    fn finish(&mut self, fidelity: f64, energy: f64) {
        let outcome = self.s().finish(fidelity, energy);
        self.push(
            json!({"op": "finish", "fidelity": fidelity, "energy": energy}),
            json!(hex(&outcome.encode_to_vec())),
        );
    }

    fn yet_to_finish(&mut self) -> Vec<String> {
        let waiting = self.s().yet_to_finish();
        self.push(json!({"op": "yet_to_finish"}), json!(waiting));
        waiting
    }
}

/// The spec of episode `episode` of run `run` (the qubit, `steps` steps, bounds +-2; with
/// `two_controls` the qubit driven about x and y, the second control in [-1, 3] from 0.5) and
/// its wire bytes.
fn session_spec(
    run: &str,
    episode: u64,
    steps: usize,
    initial_control: f64,
    two_controls: bool,
) -> (EpisodeSpec, Vec<u8>) {
    let qubit = QubitParams {
        eps: 0.0,
        kappa: 1.0,
        eta: 0.7,
        phi: 0.0,
    };
    let (model, more_controls) = if two_controls {
        let q = physics::models::Qubit::new(qubit).unwrap();
        let mut custom = physics::models::CustomModel::spec_of(&q, "qubit-xy");
        custom.more_controls = vec![physics::models::OpData::from_op(
            &physics::operators::sigma_y().scaled(num_complex::Complex64::new(0.5, 0.0)),
        )];
        let axis = physics::episode::ControlAxis {
            min: -1.0,
            max: 3.0,
            initial: 0.5,
        };
        (ModelSpec::Custom(Arc::new(custom)), vec![axis])
    } else {
        (ModelSpec::Qubit(qubit), Vec::new())
    };
    let spec = EpisodeSpec {
        model,
        scheme: Scheme::Rouchon,
        dt: 0.03,
        steps,
        seed: 5,
        episode,
        initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -2.0,
        lambda_max: 2.0,
        initial_control,
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls,
        target_follows_drift: false,
    };
    let mut wire = messages::convert::episode_to_wire(&spec);
    wire.run = run.to_string();
    wire.episodes = 4;
    (spec, wire.encode_to_vec())
}

/// What the generator knows of the episode in progress.
struct Scene<'a> {
    run: &'a str,
    episode: u64,
    digest: u64,
    /// The values accepted per (step, controller), to send repeats and conflicts.
    accepted: std::collections::BTreeMap<(u64, String), Controls>,
    /// Values per control.
    controls: usize,
    /// Steps of the episode (a status may say it served all of them).
    steps: u64,
}

const IDS: [&str; 4] = ["a", "b", "c", "zz"];

fn random_status(rng: &mut Rng, scene: &Scene<'_>) -> Vec<u8> {
    if rng.chance(0.05) {
        return ODD_PAYLOADS[rng.below(ODD_PAYLOADS.len() as u64) as usize].to_vec();
    }
    let id = if rng.chance(0.9) {
        rng.pick(&IDS)
    } else {
        rng.pick(&["", "x/y", "bad id"])
    };
    let digest = match rng.below(10) {
        0 => scene.digest ^ 1,
        1 => 0,
        _ => scene.digest,
    };
    v1::ControllerStatus {
        id: id.into(),
        policy: "p".into(),
        run: if rng.chance(0.92) { scene.run } else { "other" }.into(),
        active: rng.chance(0.5),
        episode: if rng.chance(0.88) {
            scene.episode
        } else {
            scene.episode + 1
        },
        step: match rng.below(5) {
            0 => scene.steps,
            1 => scene.steps - 1,
            _ => 0,
        },
        spec_digest: digest,
    }
    .encode_to_vec()
}

fn random_swap(rng: &mut Rng) -> Vec<u8> {
    if rng.chance(0.05) {
        return ODD_PAYLOADS[rng.below(ODD_PAYLOADS.len() as u64) as usize].to_vec();
    }
    let to = rng.pick(&["a", "b", "c", "a", "b", "nobody", "x/y", "", "\u{e9}"]);
    v1::SwapRequest {
        controller: to.into(),
    }
    .encode_to_vec()
}

/// A control for the awaited step `k` of `steps`, most of them plausible, some of every bad
/// kind.
fn random_control(
    rng: &mut Rng,
    scene: &Scene<'_>,
    active: Option<&str>,
    k: u64,
    steps: u64,
) -> Vec<u8> {
    if rng.chance(0.05) {
        return ODD_PAYLOADS[rng.below(ODD_PAYLOADS.len() as u64) as usize].to_vec();
    }
    let controller = match (active, rng.chance(0.75)) {
        (Some(a), true) => a.to_string(),
        _ => rng.pick(&IDS).to_string(),
    };
    let step = match rng.below(10) {
        0..=4 => k,
        5 | 6 => k.saturating_sub(1),
        7 => k + 1,
        8 => k.saturating_sub(2),
        _ => rng.below(steps),
    };
    let episode = match rng.below(12) {
        0 => scene.episode + 1,
        1 => scene.episode.saturating_sub(1),
        _ => scene.episode,
    };
    let first = scene.accepted.get(&(step, controller.clone())).copied();
    let n = scene.controls;
    let values = |rng: &mut Rng| (0..n).map(|_| rng.uniform(-1.0, 2.0)).collect::<Vec<f64>>();
    let lambda = match (rng.below(20), first) {
        (0, _) => vec![],
        (1, _) => vec![0.5; n + 1],
        (2, _) => {
            let mut v = values(rng);
            v[n - 1] = f64::NAN;
            v
        }
        (3, _) => {
            let mut v = values(rng);
            v[0] = f64::INFINITY;
            v
        }
        (4, _) => {
            let mut v = values(rng);
            v[n - 1] = 3.5;
            v
        }
        (5..=8, Some(v)) => v.to_vec(),
        (9, Some(v)) => v.iter().map(|x| -x + 0.25).collect(),
        _ => values(rng),
    };
    v1::Control {
        episode,
        step,
        lambda,
        controller,
    }
    .encode_to_vec()
}

/// Sessions of random but plausible traffic (readiness with stray and wrong-digest statuses,
/// swaps at every moment, controls of every kind, missing steps) under each clock, fallback and
/// start rule.
fn generated_script() -> Script {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut sc = Script::default();
    let run = "diff";
    for (case, (named, zero, realtime)) in [
        (None, false, false),
        (Some("a"), true, true),
        (Some("b"), false, true),
        (None, true, false),
        (Some("c"), false, false),
        (None, false, true),
    ]
    .into_iter()
    .enumerate()
    {
        sc.new_session(run, named, zero, realtime);
        // Before any episode: nothing is ready, nothing is served.
        let nothing = Scene {
            run,
            episode: 0,
            digest: 0,
            accepted: Default::default(),
            controls: 1,
            steps: 5,
        };
        sc.status(random_status(&mut rng, &nothing));
        sc.control(random_control(&mut rng, &nothing, named, 0, 5));
        sc.swap(random_swap(&mut rng));
        for e in 0..6u64 {
            let episode = e + 10 * case as u64;
            let steps = 8 + rng.below(8) as usize;
            // Every third episode drives two controls.
            let two = e % 3 == 2;
            let (spec, wire) = session_spec(run, episode, steps, rng.uniform(-1.0, 1.0), two);
            let mut scene = Scene {
                run,
                episode,
                digest: protocol::spec_digest(&wire),
                accepted: Default::default(),
                controls: spec.controls(),
                steps: steps as u64,
            };
            sc.begin(&spec, wire);
            for _ in 0..rng.below(10) {
                match rng.below(6) {
                    0..=2 => {
                        sc.status(random_status(&mut rng, &scene));
                    }
                    3 => {
                        sc.swap(random_swap(&mut rng));
                    }
                    4 => {
                        sc.control(random_control(&mut rng, &scene, named, 0, steps as u64));
                    }
                    _ => {
                        sc.hand_over();
                    }
                }
                sc.can_start();
            }
            if !sc.can_start() && sc.hand_over().is_none() {
                let id = sc.active().unwrap_or_else(|| "a".into());
                let ready = v1::ControllerStatus {
                    id,
                    run: run.into(),
                    active: true,
                    episode,
                    spec_digest: scene.digest,
                    ..Default::default()
                };
                sc.status(ready.encode_to_vec());
            }
            assert!(sc.can_start(), "the script must start every episode");
            sc.start();
            let mut applied = spec.initial_controls();
            for k in 0..steps as u64 {
                sc.measurement(k, (k + 1) as f64 * spec.dt, rng.uniform(-0.3, 0.3), applied);
                let active = sc.active();
                for _ in 0..rng.below(7) {
                    match rng.below(16) {
                        0 | 1 => {
                            sc.status(random_status(&mut rng, &scene));
                        }
                        2 | 3 => {
                            sc.swap(random_swap(&mut rng));
                        }
                        _ => {
                            let payload = random_control(
                                &mut rng,
                                &scene,
                                active.as_deref(),
                                k,
                                steps as u64,
                            );
                            let sender = v1::Control::decode(payload.as_slice())
                                .map(|c| c.controller)
                                .unwrap_or_default();
                            match sc.control(payload) {
                                protocol::ControlEvent::Accepted {
                                    step,
                                    lambda,
                                    controller,
                                } => {
                                    scene.accepted.insert((step, controller), lambda);
                                }
                                protocol::ControlEvent::Late { step, lambda } => {
                                    scene.accepted.insert((step, sender), lambda);
                                }
                                _ => {}
                            }
                        }
                    }
                }
                applied = if sc.answered() {
                    sc.held()
                } else {
                    sc.missing()
                };
            }
            // After the last measurement: swaps take effect in the next episode.
            for _ in 0..rng.below(3) {
                sc.swap(random_swap(&mut rng));
            }
            let active = sc.active();
            sc.control(random_control(
                &mut rng,
                &scene,
                active.as_deref(),
                steps as u64 - 1,
                steps as u64,
            ));
            sc.finish(rng.uniform(0.4, 0.9), rng.uniform(-1.0, 1.0));
            sc.yet_to_finish();
            for _ in 0..rng.below(4) {
                sc.status(random_status(&mut rng, &scene));
                sc.yet_to_finish();
            }
            sc.control(random_control(
                &mut rng,
                &scene,
                active.as_deref(),
                steps as u64 - 1,
                steps as u64,
            ));
        }
    }
    sc
}

/// Replays `ops` on the Python `SimSession` and returns its decisions.
fn python_session(dir: &Path, schema: &Path, ops: &[Value]) -> Vec<Value> {
    let path = dir.join("ops.json");
    std::fs::write(&path, serde_json::to_string(ops).unwrap()).unwrap();
    let script = r#"
import json, struct, sys
sys.path.insert(0, sys.argv[1])
import qloop_protocol as qp
m = qp.Messages(sys.argv[2])
s, out = None, []
h = lambda msg: msg.SerializeToString().hex()
bits = lambda x: struct.pack(">d", x).hex()
for op in json.load(open(sys.argv[3])):
    kind, r = op["op"], None
    if kind == "new":
        s = qp.SimSession(m, op["run"], op["active"], op["fallback"], op["realtime"])
    elif kind == "begin":
        wire = bytes.fromhex(op["spec"])
        s.begin(m.decode(m.EpisodeSpec, wire), wire)
    elif kind == "status":
        e = s.on_status(bytes.fromhex(op["payload"]))
        r = [e.kind, e.id, e.became_active]
    elif kind == "control":
        e = s.on_control(bytes.fromhex(op["payload"]))
        r = [e.kind, e.step, [bits(x) for x in e.lam], e.controller, e.reason]
    elif kind == "swap":
        r = h(s.on_swap(bytes.fromhex(op["payload"])))
    elif kind == "measurement":
        meas, announce = s.measurement(op["step"], op["t"], op["dr"], op["applied"])
        r = [h(meas), h(announce) if announce is not None else None]
    elif kind == "finish":
        r = h(s.finish(op["fidelity"], op["energy"]))
    elif kind == "can_start":
        r = s.can_start()
    elif kind == "hand_over":
        r = s.hand_over()
    elif kind == "yet_to_finish":
        r = s.yet_to_finish()
    elif kind == "start":
        s.start()
    elif kind == "answered":
        r = s.answered()
    elif kind == "missing":
        r = [bits(x) for x in s.missing()]
    elif kind == "held":
        r = [bits(x) for x in s.held()]
    elif kind == "active":
        r = s.active
    else:
        raise SystemExit(f"unknown op {kind}")
    out.append(r)
json.dump(out, sys.stdout)
"#;
    let out = python_script(script, &[schema.as_os_str(), path.as_os_str()]);
    serde_json::from_slice(&out).unwrap()
}

/// The bridge's `qloop_protocol.SimSession` decides as the Rust `protocol::SimSession` that
/// `qloop sim` runs: the same readiness (digest check, ready set, first active, hand-over), the
/// same swap replies (before, during and after an episode, and refusals), the same measurements
/// (`active`, `spec_digest`) and `Active` announcements byte for byte, the same verdict on every
/// control (per-step roles, `conflicting`, late controls on the realtime clock) and the same
/// Outcome bytes (the rejection order), over several thousand generated inputs.
#[test]
fn python_session_decides_as_the_rust_session() {
    if !python_has("google.protobuf") {
        eprintln!(
            "SKIP python_session_decides_as_the_rust_session: python3 with protobuf is not installed (pip install protobuf)"
        );
        return;
    }
    let dir = temp_dir("session");
    let schema = schema(&dir);
    let sc = generated_script();
    let got = python_session(&dir, &schema, &sc.ops);
    assert_eq!(got.len(), sc.want.len());
    for (i, (g, w)) in got.iter().zip(&sc.want).enumerate() {
        assert_eq!(g, w, "input {i}: {}", sc.ops[i]);
    }
    // The generated traffic reaches every rule the comparison is about.
    let kinds = |op: &str, pick: &dyn Fn(&Value) -> Option<String>| -> BTreeSet<String> {
        sc.ops
            .iter()
            .zip(&sc.want)
            .filter(|(o, _)| o["op"] == op)
            .filter_map(|(_, w)| pick(w))
            .collect()
    };
    let controls = kinds("control", &|w| {
        Some(match w[0].as_str()? {
            "rejected" => w[4].as_str()?.to_string(),
            other => other.to_string(),
        })
    });
    for reason in protocol::Rejection::ALL {
        assert!(
            controls.contains(reason.name()),
            "no {} control: {controls:?}",
            reason.name()
        );
    }
    for kind in ["accepted", "late", "outside"] {
        assert!(controls.contains(kind), "no {kind} control: {controls:?}");
    }
    let statuses = kinds("status", &|w| {
        Some(format!(
            "{}{}",
            w[0].as_str()?,
            if w[2] == true { "+active" } else { "" }
        ))
    });
    for kind in [
        "malformed",
        "ignored",
        "wrong-spec",
        "ready",
        "ready+active",
    ] {
        assert!(statuses.contains(kind), "no {kind} status: {statuses:?}");
    }
    let replies = kinds("swap", &|w| {
        let r = v1::SwapReply::decode(decode_hex(w.as_str()?).as_slice()).ok()?;
        Some(match (r.accepted, r.step) {
            (false, _) => "refused".to_string(),
            (true, 0) => "at step 0".to_string(),
            (true, _) => "mid-episode".to_string(),
        })
    });
    assert_eq!(replies.len(), 3, "{replies:?}");
    let announced = kinds("measurement", &|w| w[1].as_str().map(str::to_string));
    assert!(announced.len() >= 10, "{} announcements", announced.len());
    let handed = kinds("hand_over", &|w| w.as_str().map(str::to_string));
    assert!(!handed.is_empty(), "no hand-over");
    std::fs::remove_dir_all(&dir).ok();
}

fn decode_hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The bridge on the network

/// Greedy feedback through the bridge: every step gets its control, the recording of the session
/// (a `qloop record` client that sees the controller's controls through the bridge's peer)
/// replays bit for bit, every recorded measurement names the controller and its episode's spec
/// digest, the record file replays to identical controls, and the qubit ends well above the zero
/// policy's fidelity.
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
    let _alone = one_at_a_time();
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
    let rec = recorder(&endpoint, "greedy", &mcap);
    let mut c = control(&endpoint, "greedy", "greedy", episodes, &[]);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (greedy)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (greedy)");
    stop_recorder(rec);

    let greedy = read_json(&dir.join("greedy.json"), &log);
    let eps = greedy["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), episodes as usize);
    for e in eps {
        assert_eq!(e["controls"], 100, "{e}");
        assert_eq!(e["missing"], 0, "{e}");
        assert_eq!(e["rejected"], 0, "{e}");
        assert_eq!(
            e["active"],
            json!([{"from_step": 0, "controller": "greedy"}]),
            "{e}"
        );
    }
    assert_eq!(greedy["controller"], "greedy");
    let ctl = report(&mut c);
    assert_eq!(ctl["controls"], 800, "{ctl}");
    assert_eq!(ctl["ignored"], 0, "{ctl}");
    let greedy_mean = greedy["mean_final_fidelity"].as_f64().unwrap();
    assert!(
        greedy_mean > 0.7,
        "greedy mean final fidelity {greedy_mean}"
    );

    // The recorder, a client like the controller, saw the controller's controls through the
    // bridge, and the measurements name the active controller and the spec they belong to.
    let recording = recordings::read_recording(&mcap).unwrap();
    let controls = recording
        .decode_topic::<v1::Control>("qloop/run/greedy/control")
        .unwrap();
    assert_eq!(controls.len(), 800);
    assert!(controls.iter().all(|c| c.controller == "greedy"));
    let specs = recorded_specs(&recording);
    let measurements = recording
        .decode_topic::<v1::Measurement>("qloop/run/greedy/measurement")
        .unwrap();
    assert_eq!(measurements.len(), 800);
    for m in &measurements {
        assert_eq!(m.active, "greedy", "{m:?}");
        assert_eq!(
            m.spec_digest,
            protocol::spec_digest(&specs[&m.episode]),
            "{m:?}"
        );
    }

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
    let mut c = control(&endpoint, "file", "greedy", episodes, &[]);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (replay)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (replay)");
    let file = read_json(&dir.join("file.json"), &log);
    assert_eq!(file["source"], "replay");
    assert_eq!(file["controls"], 800, "{file}");
    assert!(
        std::fs::read(&csv).unwrap() == std::fs::read(&replayed).unwrap(),
        "replaying the record gave other controls"
    );

    // Zero control on the realtime clock (100 ms period): F stays 1/2 whatever the timing.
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
            "100000",
        ],
    );
    let mut c = control(&endpoint, "zero", "zero", 2, &[]);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (zero)");
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (zero)");
    let zero = read_json(&dir.join("zero.json"), &log);
    let mut unapplied = 0;
    for e in zero["episodes"].as_array().unwrap() {
        let f = e["final_fidelity"].as_f64().unwrap();
        assert!((f - 0.5).abs() < 1e-12, "{e}");
        // A ~1 ms loop on a 100 ms period: on an idle machine every control is in time; on a
        // starved one some come after their interval began (applied late and counted), and the
        // previous episode's last ones after this episode began (rejected: wrong episode).
        let arrived = e["controls"].as_u64().unwrap() + e["late"].as_u64().unwrap();
        assert!(arrived >= 10, "{e}");
        let rejected = e["rejected"].as_u64().unwrap();
        assert!(rejected <= unapplied, "{e}");
        assert_eq!(
            e["rejections"]["wrong-episode"].as_u64().unwrap_or(0),
            rejected,
            "{e}"
        );
        unapplied = e["missing"].as_u64().unwrap() - e["late"].as_u64().unwrap();
    }
    let zero_mean = zero["mean_final_fidelity"].as_f64().unwrap();
    assert!(
        greedy_mean > zero_mean + 0.2,
        "greedy {greedy_mean} vs zero {zero_mean}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Per step one control of each bad kind, a conflicting control and a repeat, and skipped
/// steps: the bridge rejects and counts exactly as `qloop sim` does (its outcome, read from its
/// own recording), on the built-in qubit and on the two-control heterodyne model file (where
/// the control of one value is `arity`, and the NaN and the value out of bounds are the second
/// control's).
#[test]
fn bridge_rejects_bad_controls_like_qloop_sim() {
    if skip_without_packages("bridge_rejects_bad_controls_like_qloop_sim") {
        return;
    }
    let _alone = one_at_a_time();
    let dir = temp_dir("bad");
    let schema = schema(&dir);
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    bad_controls_on_both(&dir, &schema, &endpoint, "bad", &[], &[]);
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("systems/qubit-heterodyne.toml");
    let (spec, _) = model_spec(&dir, "qubit-heterodyne.toml", &["--steps", "20"]);
    bad_controls_on_both(
        &dir,
        &schema,
        &endpoint,
        "bad-xy",
        &["--model-file", model.to_str().unwrap()],
        &["--spec", spec.to_str().unwrap()],
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The misbehaving controller against `qloop sim` (with `sim_model`'s flags) and then against
/// the bridge (with `bridge_model`'s), run `run` on `endpoint`: the same counts, the expected
/// ones, and the Outcome's reasons in the simulator's order.
fn bad_controls_on_both(
    dir: &Path,
    schema: &Path,
    endpoint: &str,
    run: &str,
    sim_model: &[&str],
    bridge_model: &[&str],
) {
    // A skipped step waits out the timeout; a valid control that came later than it (a starved
    // process on a loaded machine) would count as missing on one side only, so it is long.
    let episodes = ["--episodes", "2", "--steps", "20", "--timeout-ms", "1500"];
    let bad = || {
        spawn(
            python("misbehaving_controller.py")
                .arg("--schema")
                .arg(schema)
                .args(["--connect", endpoint, "--run", run, "--episodes", "2"])
                .args(["--skip-every", "7"])
                .stdout(Stdio::null()),
        )
    };
    let outcome = format!("qloop/run/{run}/outcome");

    let sim_rec = dir.join(format!("{run}-sim.mcap"));
    let mut sim = spawn(
        qloop()
            .args(["sim", "--listen", endpoint, "--run", run])
            .args(episodes)
            .args(sim_model)
            .arg("--record")
            .arg(&sim_rec)
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    // The misbehaving controller is a Zenoh client: it gives up if nobody listens yet.
    wait_until_listening(endpoint);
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
    let sim_order: Vec<Vec<String>> = recordings::read_recording(&sim_rec)
        .unwrap()
        .decode_topic::<v1::Outcome>(&outcome)
        .unwrap()
        .iter()
        .map(|o| o.rejections.iter().map(|r| r.reason.clone()).collect())
        .collect();

    let (mut b, log) = bridge(
        dir,
        schema,
        endpoint,
        run,
        &[&episodes, bridge_model].concat(),
    );
    let mcap = dir.join(format!("{run}-bridge.mcap"));
    let rec = recorder(endpoint, run, &mcap);
    let mut c = bad();
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge");
    wait_with_timeout(&mut c, Duration::from_secs(10), "misbehaving controller");
    stop_recorder(rec);
    let summary = read_json(&dir.join(format!("{run}.json")), &log);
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
    assert_eq!(bridge_counts, sim_counts, "{run}");
    // Steps 6 and 13 of 20 are skipped: 18 answered steps, each with seven bad controls, and a
    // conflicting control and a repeat of each answered step but the last (the simulator reads
    // them at the next step; the last step's are left over when the episode ends).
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
    want.insert("conflicting".into(), 17.into());
    assert_eq!(
        bridge_counts,
        vec![(2, 160, Value::Object(want)); 2],
        "{run}"
    );
    // The Outcome lists the reasons in the simulator's order.
    let bridge_order: Vec<Vec<String>> = recordings::read_recording(&mcap)
        .unwrap()
        .decode_topic::<v1::Outcome>(&outcome)
        .unwrap()
        .iter()
        .map(|o| o.rejections.iter().map(|r| r.reason.clone()).collect())
        .collect();
    let order: Vec<String> = protocol::Rejection::ALL
        .iter()
        .map(|r| r.name().to_string())
        .collect();
    assert_eq!(bridge_order, vec![order; 2]);
    assert_eq!(bridge_order, sim_order);
}

/// The last measurement (episode, step) a watcher has seen.
type Position = Arc<Mutex<Option<(u64, u64)>>>;

/// A Zenoh client that follows the run's measurements (in a callback, so that it never holds
/// the bridge back).
fn watch(endpoint: &str, run: &str) -> (zenoh::Session, Position, impl Send) {
    let session = transport::ZenohOptions::connecting(endpoint)
        .open()
        .unwrap();
    let seen: Position = Arc::default();
    let sink = seen.clone();
    let sub = session
        .declare_subscriber(format!("qloop/run/{run}/measurement"))
        .callback(move |s| {
            if let Ok(m) = v1::Measurement::decode_bytes(&s.payload().to_bytes())
                && let Ok(mut at) = sink.lock()
            {
                *at = Some((m.episode, m.step));
            }
        })
        .wait()
        .unwrap();
    (session, seen, sub)
}

/// Waits (up to 30 s) until the watcher has seen step `step` of `episode` or a later one.
fn wait_for_step(seen: &Position, episode: u64, step: u64) {
    let start = Instant::now();
    while !seen.lock().unwrap().is_some_and(|at| at >= (episode, step)) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "never saw step {step} of episode {episode} (last {:?})",
            seen.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// `qloop swap --to <to>` while the active controller `frozen` is stopped (SIGSTOP): the bridge
/// waits for its control, so the swap lands within the episode however fast the loop runs.
fn swap_frozen(endpoint: &str, run: &str, frozen: &Guard, to: &str) -> Value {
    signal(frozen, libc::SIGSTOP);
    let (ok, reply) = swap(endpoint, run, to);
    signal(frozen, libc::SIGCONT);
    assert!(ok, "swap to {to}: {reply}");
    reply
}

/// `qloop swap` against the bridge, twice, in the middle of two episodes: each reply names the
/// step where the change takes effect, the recorded measurements name the old controller
/// before it and the new one from it on, the bridge announces each change on the `active` key,
/// every step gets exactly one control (from the controller its measurement names) and none runs
/// on the fallback. A swap to a controller that is not running is refused.
#[test]
fn bridge_swaps_controllers_at_the_step_its_reply_names() {
    if skip_without_packages("bridge_swaps_controllers_at_the_step_its_reply_names") {
        return;
    }
    let _alone = one_at_a_time();
    let dir = temp_dir("swap");
    let schema = schema(&dir);
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let (run, steps) = ("swap", 2000u64);
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        run,
        &[
            "--episodes",
            "2",
            "--steps",
            &steps.to_string(),
            "--timeout-ms",
            "20000",
            "--controller",
            "greedy",
        ],
    );
    let mcap = dir.join("swap.mcap");
    let rec = recorder(&endpoint, run, &mcap);
    let (_watcher, seen, _sub) = watch(&endpoint, run);
    let mut paqs = control(&endpoint, run, "paqs", 2, &["--shadow"]);
    let mut greedy = control(&endpoint, run, "greedy", 2, &[]);

    wait_for_step(&seen, 0, 100);
    let first = swap_frozen(&endpoint, run, &greedy, "paqs");
    let (refused, nobody) = swap(&endpoint, run, "nobody");
    wait_for_step(&seen, 1, 100);
    let second = swap_frozen(&endpoint, run, &paqs, "greedy");
    wait_with_timeout(&mut b, Duration::from_secs(60), "bridge (swap)");
    wait_with_timeout(
        &mut greedy,
        Duration::from_secs(10),
        "qloop control (greedy)",
    );
    wait_with_timeout(&mut paqs, Duration::from_secs(10), "qloop control (paqs)");
    stop_recorder(rec);

    // The replies: accepted, within the episode, after the step the operator saw.
    for (reply, to, episode) in [(&first, "paqs", 0), (&second, "greedy", 1)] {
        assert_eq!(reply["accepted"], true, "{reply}");
        assert_eq!(reply["active"], to, "{reply}");
        assert_eq!(reply["episode"], episode, "{reply}");
        let at = reply["step"].as_u64().unwrap();
        assert!(at > 100 && at < steps, "{reply}");
    }
    let (s1, s2) = (
        first["step"].as_u64().unwrap(),
        second["step"].as_u64().unwrap(),
    );
    assert!(
        !refused,
        "the swap to a controller that is not running succeeded: {nobody}"
    );
    assert_eq!(nobody["accepted"], false, "{nobody}");
    assert_eq!(nobody["active"], "paqs", "{nobody}");
    assert!(
        nobody["reason"]
            .as_str()
            .unwrap()
            .contains("\"nobody\" is not ready for episode 0"),
        "{nobody}"
    );

    // The bridge: no step lost or doubled, and its own account of who was active.
    let summary = read_json(&dir.join(format!("{run}.json")), &log);
    let eps = summary["episodes"].as_array().unwrap();
    for e in eps {
        assert_eq!(e["controls"], steps, "{e}");
        assert_eq!(e["missing"], 0, "{e}");
        assert_eq!(e["rejected"], 0, "{e}");
    }
    assert_eq!(
        eps[0]["active"],
        json!([{"from_step": 0, "controller": "greedy"}, {"from_step": s1, "controller": "paqs"}])
    );
    assert_eq!(
        eps[1]["active"],
        json!([{"from_step": 0, "controller": "paqs"}, {"from_step": s2, "controller": "greedy"}])
    );
    assert_eq!(summary["controller"], "greedy");

    // The recording: the measurements' `active` changes exactly at the replies' steps, and each
    // step's one control on the control key is the named controller's.
    let recording = recordings::read_recording(&mcap).unwrap();
    let named = |episode: u64, k: u64| match (episode, k) {
        (0, k) if k < s1 => "greedy",
        (0, _) => "paqs",
        (_, k) if k < s2 => "paqs",
        _ => "greedy",
    };
    let measurements = recording
        .decode_topic::<v1::Measurement>(&format!("qloop/run/{run}/measurement"))
        .unwrap();
    assert_eq!(measurements.len() as u64, 2 * steps);
    for m in &measurements {
        assert_eq!(m.active, named(m.episode, m.step), "{m:?}");
    }
    let mut answered: BTreeMap<(u64, u64), Vec<String>> = BTreeMap::new();
    for c in recording
        .decode_topic::<v1::Control>(&format!("qloop/run/{run}/control"))
        .unwrap()
    {
        answered
            .entry((c.episode, c.step))
            .or_default()
            .push(c.controller);
    }
    assert_eq!(answered.len() as u64, 2 * steps);
    for ((episode, k), who) in &answered {
        assert_eq!(
            who,
            &vec![named(*episode, *k).to_string()],
            "episode {episode} step {k}"
        );
    }
    let announced = recording
        .decode_topic::<v1::Active>(&format!("qloop/run/{run}/active"))
        .unwrap();
    // The first active controller is announced at its first step, then each swap where it
    // takes effect.
    assert_eq!(
        announced,
        vec![
            v1::Active {
                controller: "greedy".into(),
                episode: 0,
                step: 0
            },
            v1::Active {
                controller: "paqs".into(),
                episode: 0,
                step: s1
            },
            v1::Active {
                controller: "greedy".into(),
                episode: 1,
                step: s2
            },
        ]
    );
    // Each controller published on the control key exactly while it was named.
    assert_eq!(report(&mut greedy)["controls"], s1 + (steps - s2));
    assert_eq!(report(&mut paqs)["controls"], (steps - s1) + s2);
    std::fs::remove_dir_all(&dir).ok();
}

/// The bridge named a controller that never comes (`--controller ghost`): after
/// min(--start-timeout-s / 2, 5 s) the first ready controller takes over, and the episode runs
/// on it with no step lost.
#[test]
fn bridge_hands_the_run_to_a_ready_controller_when_the_named_one_stays_away() {
    if skip_without_packages(
        "bridge_hands_the_run_to_a_ready_controller_when_the_named_one_stays_away",
    ) {
        return;
    }
    let _alone = one_at_a_time();
    let dir = temp_dir("handover");
    let schema = schema(&dir);
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port().unwrap());
    let run = "handover";
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        run,
        &[
            "--episodes",
            "1",
            "--steps",
            "30",
            "--controller",
            "ghost",
            "--start-timeout-s",
            "8",
            "--timeout-ms",
            "10000",
        ],
    );
    let started = Instant::now();
    let mut c = control(&endpoint, run, "greedy", 1, &[]);
    wait_with_timeout(&mut b, Duration::from_secs(30), "bridge (hand-over)");
    let took = started.elapsed();
    wait_with_timeout(&mut c, Duration::from_secs(10), "qloop control (hand-over)");
    assert!(
        took >= Duration::from_secs(4),
        "the bridge handed over after {took:?}, before its 4 s grace period"
    );
    let summary = read_json(&dir.join(format!("{run}.json")), &log);
    assert_eq!(summary["controller"], "greedy");
    let e = &summary["episodes"][0];
    assert_eq!(e["controls"], 30, "{e}");
    assert_eq!(e["missing"], 0, "{e}");
    assert_eq!(
        e["active"],
        json!([{"from_step": 0, "controller": "greedy"}])
    );
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("a ready controller takes over: greedy"),
        "{text}"
    );
    assert_eq!(report(&mut c)["controls"], 30);
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------------------------
// A model given by its operators (a model file's), served by the bridge

/// `qloop model --model-file systems/<file> --spec-out DIR/spec.pb` with `extra` flags: the
/// spec's bytes and its physics form.
fn model_spec(dir: &Path, file: &str, extra: &[&str]) -> (PathBuf, EpisodeSpec) {
    let path = dir.join("spec.pb");
    let model = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("systems")
        .join(file);
    let out = qloop()
        .arg("model")
        .arg("--model-file")
        .arg(&model)
        .arg("--spec-out")
        .arg(&path)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let wire = v1::EpisodeSpec::decode(std::fs::read(&path).unwrap().as_slice()).unwrap();
    (path, messages::convert::episode_from_wire(&wire).unwrap())
}

/// The bridge's `OperatorModel`, built from a spec's operators alone, integrates the two-channel,
/// two-control heterodyne model as the Rust simulator does (the same records and the two drives
/// in, the same states and energies out).
#[test]
fn python_operator_model_matches_the_rust_simulator() {
    if !python_has("google.protobuf") {
        eprintln!("SKIP python_operator_model_matches_the_rust_simulator: no python3 protobuf");
        return;
    }
    let dir = temp_dir("operators");
    let schema = schema(&dir);
    // A detuning and non-zero initial drives, so that the energy <H(initial controls)> is not 0.
    let (spec_path, spec) = model_spec(
        &dir,
        "qubit-heterodyne.toml",
        &[
            "--steps",
            "80",
            "--param",
            "delta=0.3",
            "--initial-control",
            "0.5",
        ],
    );
    assert_eq!(spec.controls(), 2);
    let mut sim = Simulator::new(spec.clone()).unwrap();
    let mut rows = Vec::new();
    for k in 0..spec.steps {
        let lambda = [
            3.0 * (k as f64 * 0.7).sin(),
            2.5 * (k as f64 * 0.3 + 1.0).cos(),
        ];
        let dr = sim.advance_controls(&lambda).unwrap().unwrap().to_vec();
        assert_eq!(dr.len(), 2);
        let t = sim.truth();
        rows.push(json!({"lambda": lambda, "dr": dr, "bloch": t.bloch, "fidelity": t.fidelity, "energy": t.energy, "purity": t.purity}));
    }
    let data = dir.join("rows.json");
    std::fs::write(&data, serde_json::to_string(&rows).unwrap()).unwrap();
    let script = r#"
import json, sys
sys.path.insert(0, sys.argv[1])
import qloop_bridge as qb
from qloop_protocol import Messages
m = Messages(sys.argv[2])
spec = qb.read_spec_file(m, sys.argv[3])
model = qb.model_of(spec, rng=None)
initial = (spec.initial_control,) + tuple(a.initial for a in spec.more_controls)
worst = 0.0
for row in json.load(open(sys.argv[4])):
    model.step(tuple(row["lambda"]), row["dr"])
    f, energy, r, purity = model.truth(spec.target, initial)
    worst = max([worst, abs(f - row["fidelity"]), abs(energy - row["energy"]), abs(purity - row["purity"])] + [abs(a - b) for a, b in zip(r, row["bloch"])])
print(worst)
"#;
    let out = python_script(
        script,
        &[schema.as_os_str(), spec_path.as_os_str(), data.as_os_str()],
    );
    let worst: f64 = String::from_utf8_lossy(&out).trim().parse().unwrap();
    assert!(
        worst < 1e-12,
        "the Python operator model departs by {worst}"
    );
    // The check has teeth: the drives turned the state far from where it started.
    let init = spec.initial.to_state().unwrap().bloch_vector().unwrap();
    let moved = rows
        .iter()
        .map(|r| {
            (0..3)
                .map(|i| (r["bloch"][i].as_f64().unwrap() - init[i]).abs())
                .sum::<f64>()
        })
        .fold(0.0, f64::max);
    assert!(moved > 0.5, "the test trajectory barely moved ({moved})");
    std::fs::remove_dir_all(&dir).ok();
}

/// The Python bridge drives `qloop control` on a two-channel, two-control model: the heterodyne
/// model file's system (two record channels, drives about x and y), under a loop delay and
/// through a slow detector, over Zenoh. Every step gets its control; each recorded control
/// carries two values (not always equal), each measurement and truth the two values held over
/// its interval (the controls two intervals late, the initial ones before); `qloop replay` of the
/// recording gives the controller's controls again. (`qloop resim` is for `qloop sim`'s
/// recordings: the bridge's noise is Python's, not the Rust simulator's seeded streams.)
#[test]
fn the_bridge_serves_a_two_channel_two_control_model_file_to_qloop_control() {
    if skip_without_packages(
        "the_bridge_serves_a_two_channel_two_control_model_file_to_qloop_control",
    ) {
        return;
    }
    let _serial = one_at_a_time();
    let dir = temp_dir("model-file");
    let schema = schema(&dir);
    let (spec_path, spec) = model_spec(
        &dir,
        "qubit-heterodyne.toml",
        &["--steps", "40", "--delay-steps", "2", "--bandwidth", "5"],
    );
    assert_eq!(spec.controls(), 2);
    let port = transport::free_loopback_port().unwrap();
    let endpoint = transport::loopback_endpoint(port);
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        "het",
        &[
            "--spec",
            spec_path.to_str().unwrap(),
            "--episodes",
            "2",
            "--timeout-ms",
            "5000",
            "--write-record",
            dir.join("het.csv").to_str().unwrap(),
        ],
    );
    let mcap = dir.join("het.mcap");
    let rec = recorder(&endpoint, "het", &mcap);
    let mut c = control(&endpoint, "het", "greedy", 2, &[]);
    wait_with_timeout(&mut b, Duration::from_secs(40), "bridge (model file)");
    wait_with_timeout(
        &mut c,
        Duration::from_secs(10),
        "qloop control (model file)",
    );
    stop_recorder(rec);
    let summary = read_json(&dir.join("het.json"), &log);
    for e in summary["episodes"].as_array().unwrap() {
        assert_eq!(e["controls"], 40, "{e}");
        assert_eq!(e["missing"], 0, "{e}");
        assert_eq!(e["rejected"], 0, "{e}");
    }

    // The recording: two values per control, and the delay line holds both.
    let recording = recordings::read_recording(&mcap).unwrap();
    let controls = recording
        .decode_topic::<v1::Control>("qloop/run/het/control")
        .unwrap();
    assert_eq!(controls.len(), 80);
    assert!(controls.iter().all(|c| c.lambda.len() == 2), "{controls:?}");
    assert!(
        controls.iter().any(|c| c.lambda[0] != c.lambda[1]),
        "the two drives were always equal: {controls:?}"
    );
    let sent: BTreeMap<(u64, u64), Vec<f64>> = controls
        .into_iter()
        .map(|c| ((c.episode, c.step), c.lambda))
        .collect();
    let initial = spec.initial_controls().to_vec();
    let held = |episode: u64, k: u64| -> Vec<f64> {
        match k.checked_sub(1 + spec.delay_steps as u64) {
            Some(j) => sent[&(episode, j)].clone(),
            None => initial.clone(),
        }
    };
    let measurements = recording
        .decode_topic::<v1::Measurement>("qloop/run/het/measurement")
        .unwrap();
    assert_eq!(measurements.len(), 80);
    for m in &measurements {
        assert_eq!(m.dr.len(), 2, "{m:?}");
        let applied: Vec<f64> = m
            .applied
            .into_iter()
            .chain(m.more_applied.clone())
            .collect();
        assert_eq!(applied, held(m.episode, m.step), "{m:?}");
    }
    let truths = recording
        .decode_topic::<v1::Truth>("qloop/run/het/truth")
        .unwrap();
    assert_eq!(truths.len(), 80);
    for t in &truths {
        let lambda: Vec<f64> = std::iter::once(t.lambda)
            .chain(t.more_lambda.clone())
            .collect();
        assert_eq!(lambda, held(t.episode, t.step), "{t:?}");
    }

    let out = qloop()
        .args(["replay", mcap.to_str().unwrap(), "--policy", "greedy"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("80 controls identical"),
        "{text} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The bridge's own record (two values per dr and per applied cell) played back through the
    // same spec: greedy answers alike, so the second record is the first, byte for byte (the
    // published values are sent as they are, not filtered by the detector a second time).
    let csv = dir.join("het.csv");
    let replayed = dir.join("het-replayed.csv");
    let (mut b, log) = bridge(
        &dir,
        &schema,
        &endpoint,
        "het-file",
        &[
            "--spec",
            spec_path.to_str().unwrap(),
            "--replay",
            csv.to_str().unwrap(),
            "--timeout-ms",
            "5000",
            "--write-record",
            replayed.to_str().unwrap(),
        ],
    );
    let mut c = control(&endpoint, "het-file", "greedy", 2, &[]);
    wait_with_timeout(
        &mut b,
        Duration::from_secs(40),
        "bridge (two-channel replay)",
    );
    wait_with_timeout(
        &mut c,
        Duration::from_secs(10),
        "qloop control (two-channel replay)",
    );
    let file = read_json(&dir.join("het-file.json"), &log);
    assert_eq!(file["source"], "replay", "{file}");
    let first = std::fs::read_to_string(&csv).unwrap();
    assert!(
        first
            .lines()
            .nth(1)
            .is_some_and(|l| l.matches(';').count() == 2),
        "{first}"
    );
    assert!(
        first == std::fs::read_to_string(&replayed).unwrap(),
        "replaying the two-channel record gave other controls"
    );
    std::fs::remove_dir_all(&dir).ok();
}
