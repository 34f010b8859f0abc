//! End-to-end tests of the networked loop over real Zenoh sessions on 127.0.0.1: the same
//! physics as in process, deterministic recordings, and bad input that never changes the
//! physics.

use controller_node::node::{ControllerConfig, serve as serve_controller};
use messages::keys::RunKeys;
use messages::v1;
use physics::EpisodeSpec;
use policies::episode::run_episode;
use policies::{PolicyConfig, build};
use prost::Message;
use qloop::args::{EpisodeArgs, TrajectoryArgs};
use recordings::{McapLog, read_recording};
use sim_node::{ClockMode, EpisodeReport, Fallback, SimConfig, serve as serve_sim};
use std::time::Duration;
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint};
use zenoh::{Session, Wait};

fn peers() -> (Session, Session) {
    let endpoint = loopback_endpoint(free_loopback_port().expect("free port"));
    let a = ZenohOptions::listening(&endpoint)
        .open()
        .expect("listening peer");
    let b = ZenohOptions::connecting(&endpoint)
        .open()
        .expect("connecting peer");
    (a, b)
}

fn specs(episodes: u64, seed: u64) -> Vec<EpisodeSpec> {
    EpisodeArgs {
        trajectory: TrajectoryArgs {
            seed: Some(seed),
            steps: Some(40),
            ..Default::default()
        },
        episodes: Some(episodes),
        ..Default::default()
    }
    .specs(episodes)
    .unwrap()
}

fn sim_config(run: &str, controller: &str) -> SimConfig {
    SimConfig {
        keys: RunKeys::new("qloop", run).unwrap(),
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(5),
        },
        fallback: Fallback::Hold,
        // Long enough for a controller that solves the optimal policy's table on a loaded
        // machine before it announces itself (about 3 s when idle).
        start_timeout: Duration::from_secs(30),
        controller: Some(controller.into()),
    }
}

/// Serves `specs` with one controller node running `policy`; optionally records the sim's
/// own traffic.
fn serve(
    run: &str,
    policy: &str,
    specs: &[EpisodeSpec],
    record: Option<&std::path::Path>,
) -> Vec<EpisodeReport> {
    let (sim_session, ctrl_session) = peers();
    let keys = RunKeys::new("qloop", run).unwrap();
    let ccfg = ControllerConfig {
        keys,
        id: policy.into(),
        episodes: Some(specs.len() as u64),
        idle: Some(Duration::from_secs(20)),
        ..ControllerConfig::default()
    };
    let p = build(&policy.parse::<PolicyConfig>().unwrap());
    let controller = std::thread::spawn(move || serve_controller(&ctrl_session, &ccfg, p, None));
    let log = record.map(|path| McapLog::create(path).unwrap().shared());
    let reports = serve_sim(&sim_session, &sim_config(run, policy), specs, log.clone()).unwrap();
    if let Some(log) = log {
        log.finish().unwrap();
    }
    let served = controller.join().unwrap().unwrap();
    assert_eq!(served.episodes, specs.len() as u64);
    reports
}

/// The report of a networked episode equals the in-process loop bit for bit.
fn assert_same_as_in_process(spec: &EpisodeSpec, report: &EpisodeReport, policy: &str) {
    let mut p = build(&policy.parse::<PolicyConfig>().unwrap());
    let run = run_episode(spec, p.as_mut()).unwrap();
    assert_eq!(
        report.dr, run.dr,
        "episode {}: records differ",
        spec.episode
    );
    for k in 0..spec.steps {
        assert_eq!(
            report.fidelity[k].to_bits(),
            run.fidelity[k + 1].to_bits(),
            "episode {} step {k}: fidelity",
            spec.episode
        );
        if k + 1 < spec.steps {
            assert_eq!(
                report.applied[k + 1].to_bits(),
                run.controls[k].to_bits(),
                "episode {} step {k}: control",
                spec.episode
            );
        }
    }
    assert_eq!(report.applied[0], spec.initial_control);
}

#[test]
fn lockstep_episodes_over_the_network_equal_the_in_process_loop() {
    let specs = specs(3, 7);
    for policy in ["greedy", "paqs", "random=3", "optimal", "park"] {
        let reports = serve(
            &format!("t-equal-{}", policy.replace('=', "_")),
            policy,
            &specs,
            None,
        );
        assert_eq!(reports.len(), 3);
        for (spec, report) in specs.iter().zip(&reports) {
            assert_same_as_in_process(spec, report, policy);
            assert_eq!(report.outcome.missing, 0);
            assert_eq!(report.outcome.rejected, 0);
            assert!(report.stats.samples as usize == spec.steps);
        }
    }
}

#[test]
fn recordings_of_the_same_seed_carry_identical_payloads() {
    let dir = std::env::temp_dir().join(format!("qloop-net-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let specs = specs(2, 11);
    let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
    serve("t-det", "greedy", &specs, Some(&a));
    serve("t-det", "greedy", &specs, Some(&b));
    let (ra, rb) = (read_recording(&a).unwrap(), read_recording(&b).unwrap());
    assert!(ra.damage.is_none() && rb.damage.is_none());
    for leaf in ["measurement", "control", "truth", "outcome"] {
        let pa: Vec<&[u8]> = ra
            .messages
            .iter()
            .filter(|m| m.topic.ends_with(leaf))
            .map(|m| m.data.as_slice())
            .collect();
        let pb: Vec<&[u8]> = rb
            .messages
            .iter()
            .filter(|m| m.topic.ends_with(leaf))
            .map(|m| m.data.as_slice())
            .collect();
        assert!(!pa.is_empty(), "no {leaf} recorded");
        assert_eq!(
            pa, pb,
            "{leaf} payloads differ between two runs of the same seed"
        );
    }
    // Specs may be announced more than once while waiting for the controller; the distinct
    // specs are identical.
    let distinct = |r: &recordings::Recording| {
        let mut v: Vec<Vec<u8>> = r
            .messages
            .iter()
            .filter(|m| m.topic.ends_with("/spec"))
            .map(|m| m.data.clone())
            .collect();
        v.dedup();
        v
    };
    assert_eq!(distinct(&ra), distinct(&rb));
    std::fs::remove_dir_all(&dir).ok();
}

/// Waits for the simulator's spec announcement (after it, the simulator listens for statuses)
/// and returns its digest.
fn wait_for_spec(session: &Session, keys: &RunKeys) -> u64 {
    let sub = session.declare_subscriber(keys.spec()).wait().unwrap();
    let sample = sub
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("no spec announced");
    protocol::spec_digest(&sample.payload().to_bytes())
}

/// A controller that runs greedy itself and surrounds its valid control of `bad_step` with
/// every kind of bad input, all on one publisher so that the order is fixed.
fn adversarial_controller(
    session: Session,
    keys: RunKeys,
    spec: EpisodeSpec,
    bad_step: u64,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let control = session.declare_publisher(keys.control()).wait().unwrap();
        let status = session
            .declare_publisher(messages::keys::controller_status(keys.prefix(), "greedy"))
            .wait()
            .unwrap();
        let meas = session
            .declare_subscriber(keys.measurement())
            .wait()
            .unwrap();
        let digest = wait_for_spec(&session, &keys);
        let mut policy = build(&"greedy".parse::<PolicyConfig>().unwrap());
        policy.reset(&spec).unwrap();
        let ready = v1::ControllerStatus {
            id: "greedy".into(),
            policy: "greedy".into(),
            run: keys.run().into(),
            active: true,
            episode: spec.episode,
            step: 0,
            spec_digest: digest,
        };
        status.put(ready.encode_to_vec()).wait().unwrap();
        let mut applied = spec.initial_control;
        let ctrl = |step: u64, lambda: f64, controller: &str, episode: u64| {
            v1::Control {
                episode,
                step,
                lambda: vec![lambda],
                controller: controller.into(),
            }
            .encode_to_vec()
        };
        for _ in 0..spec.steps {
            let sample = meas
                .recv_timeout(Duration::from_secs(10))
                .unwrap()
                .expect("measurement");
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            let lambda = policy
                .act(&policies::Observation {
                    step: m.step,
                    dr: &m.dr,
                    applied: applied.into(),
                })
                .unwrap();
            applied = lambda;
            if m.step == bad_step {
                let e = spec.episode;
                for bad in [
                    vec![0xde, 0xad, 0xbe, 0xef, 0xff],  // garbage bytes
                    ctrl(m.step, f64::NAN, "greedy", e), // NaN
                    ctrl(m.step, f64::INFINITY, "greedy", e),
                    ctrl(m.step, 1e3, "greedy", e), // out of bounds
                    ctrl(m.step + 1, 0.5, "greedy", e), // a future step
                    ctrl(m.step, 0.5, "greedy", e + 100), // unknown episode
                    ctrl(m.step, 0.5, "intruder", e), // not the active controller
                    v1::Control {
                        episode: e,
                        step: m.step,
                        lambda: vec![0.1, 0.2],
                        controller: "greedy".into(),
                    }
                    .encode_to_vec(),
                ] {
                    control.put(bad).wait().unwrap();
                }
            }
            control
                .put(ctrl(m.step, lambda, "greedy", spec.episode))
                .wait()
                .unwrap();
            if m.step == bad_step {
                control
                    .put(ctrl(m.step, -lambda, "greedy", spec.episode))
                    .wait()
                    .unwrap(); // a second, different control for the step: conflicting
                control
                    .put(ctrl(m.step, lambda, "greedy", spec.episode))
                    .wait()
                    .unwrap(); // the same control again: repeated step
            }
        }
    })
}

#[test]
fn bad_control_input_is_rejected_counted_recorded_and_leaves_the_physics_unchanged() {
    let spec = specs(1, 5).remove(0);
    let (sim_session, ctrl_session) = peers();
    let keys = RunKeys::new("qloop", "t-bad").unwrap();
    // A second, real controller node that is not active runs alongside.
    let intruder_session = ctrl_session.clone();
    let icfg = ControllerConfig {
        keys: keys.clone(),
        id: "zero".into(),
        episodes: Some(1),
        idle: Some(Duration::from_secs(5)),
        ..ControllerConfig::default()
    };
    let intruder = std::thread::spawn(move || {
        serve_controller(&intruder_session, &icfg, build(&PolicyConfig::Zero), None)
    });
    let adversary = adversarial_controller(ctrl_session, keys, spec.clone(), 10);
    let dir = std::env::temp_dir().join(format!("qloop-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.mcap");
    let log = McapLog::create(&path).unwrap().shared();
    let reports = serve_sim(
        &sim_session,
        &sim_config("t-bad", "greedy"),
        std::slice::from_ref(&spec),
        Some(log.clone()),
    )
    .unwrap();
    log.finish().unwrap();
    adversary.join().unwrap();
    let _ = intruder.join().unwrap();
    let report = &reports[0];
    assert_same_as_in_process(&spec, report, "greedy");
    let counts: std::collections::BTreeMap<String, u32> = report
        .outcome
        .rejections
        .iter()
        .map(|r| (r.reason.clone(), r.count))
        .collect();
    for (reason, n) in [
        ("malformed", 1),
        ("non-finite", 2),
        ("out-of-bounds", 1),
        ("future-step", 1),
        ("wrong-episode", 1),
        ("arity", 1),
        ("repeated-step", 1),
        ("conflicting", 1),
    ] {
        assert_eq!(counts.get(reason).copied(), Some(n), "{reason}: {counts:?}");
    }
    // The intruder (one garbage-free control per step from the real zero node, plus the fake
    // one) is rejected as inactive however its messages interleave.
    assert!(
        counts.get("inactive-controller").copied().unwrap_or(0) >= 1,
        "{counts:?}"
    );
    assert_eq!(report.outcome.rejected, counts.values().sum::<u32>());
    assert_eq!(report.outcome.missing, 0);
    // Every control message, bad ones included, is in the simulator's recording.
    let rec = read_recording(&path).unwrap();
    let recorded_controls = rec
        .messages
        .iter()
        .filter(|m| m.topic.ends_with("/control"))
        .count();
    assert!(
        recorded_controls >= spec.steps + 9,
        "only {recorded_controls} controls recorded"
    );
    assert!(
        rec.messages
            .iter()
            .any(|m| m.topic.ends_with("/control") && m.data == [0xde, 0xad, 0xbe, 0xef, 0xff])
    );
    // The recorded outcome says the same.
    let outcomes = rec.decode_leaf::<v1::Outcome>("outcome").unwrap();
    assert_eq!(outcomes.len(), 1);
    assert_eq!(outcomes[0].1.rejected, report.outcome.rejected);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_controller_makes_the_fallback_apply_and_count() {
    // A controller that answers only the first 5 steps: the rest time out, hold the last
    // control and are counted as missing; the episode still completes.
    let mut spec = specs(1, 2).remove(0);
    spec.steps = 12;
    let (sim_session, ctrl_session) = peers();
    let keys = RunKeys::new("qloop", "t-missing").unwrap();
    let k2 = keys.clone();
    let s2 = spec.clone();
    let answered = 5u64;
    let quitter = std::thread::spawn(move || {
        let control = ctrl_session.declare_publisher(k2.control()).wait().unwrap();
        let status = ctrl_session
            .declare_publisher(messages::keys::controller_status(k2.prefix(), "c"))
            .wait()
            .unwrap();
        let meas = ctrl_session
            .declare_subscriber(k2.measurement())
            .wait()
            .unwrap();
        let digest = wait_for_spec(&ctrl_session, &k2);
        status
            .put(
                v1::ControllerStatus {
                    id: "c".into(),
                    run: k2.run().into(),
                    episode: s2.episode,
                    spec_digest: digest,
                    ..Default::default()
                }
                .encode_to_vec(),
            )
            .wait()
            .unwrap();
        for _ in 0..answered {
            let sample = meas
                .recv_timeout(Duration::from_secs(10))
                .unwrap()
                .expect("measurement");
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            control
                .put(
                    v1::Control {
                        episode: m.episode,
                        step: m.step,
                        lambda: vec![1.5],
                        controller: "c".into(),
                    }
                    .encode_to_vec(),
                )
                .wait()
                .unwrap();
        }
    });
    let mut cfg = sim_config("t-missing", "c");
    cfg.clock = ClockMode::Lockstep {
        timeout: Duration::from_millis(50),
    };
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    quitter.join().unwrap();
    let r = &reports[0];
    assert_eq!(r.outcome.missing as u64, spec.steps as u64 - answered);
    assert!(
        r.applied[1..].iter().all(|&l| l == 1.5),
        "hold fallback keeps the last control: {:?}",
        r.applied
    );
    assert_eq!(r.fidelity.len(), spec.steps);
}

#[test]
fn realtime_clock_applies_slow_controls_late_and_counts_them() {
    // Period 5 ms; the controller answers step 10 after 12 ms: interval 11 runs on the
    // fallback (missing), and control 10 is applied late from the next interval on.
    let mut spec = specs(1, 8).remove(0);
    spec.steps = 30;
    let (sim_session, ctrl_session) = peers();
    let keys = RunKeys::new("qloop", "t-realtime").unwrap();
    let (k2, s2) = (keys.clone(), spec.clone());
    let slow = std::thread::spawn(move || {
        let control = ctrl_session.declare_publisher(k2.control()).wait().unwrap();
        let status = ctrl_session
            .declare_publisher(messages::keys::controller_status(k2.prefix(), "c"))
            .wait()
            .unwrap();
        let meas = ctrl_session
            .declare_subscriber(k2.measurement())
            .wait()
            .unwrap();
        let digest = wait_for_spec(&ctrl_session, &k2);
        status
            .put(
                v1::ControllerStatus {
                    id: "c".into(),
                    run: k2.run().into(),
                    episode: s2.episode,
                    spec_digest: digest,
                    ..Default::default()
                }
                .encode_to_vec(),
            )
            .wait()
            .unwrap();
        for _ in 0..s2.steps {
            let sample = meas
                .recv_timeout(Duration::from_secs(10))
                .unwrap()
                .expect("measurement");
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            if m.step == 10 {
                std::thread::sleep(Duration::from_millis(12));
            }
            let lambda = if m.step >= 10 { 2.0 } else { 1.0 };
            control
                .put(
                    v1::Control {
                        episode: m.episode,
                        step: m.step,
                        lambda: vec![lambda],
                        controller: "c".into(),
                    }
                    .encode_to_vec(),
                )
                .wait()
                .unwrap();
        }
    });
    let mut cfg = sim_config("t-realtime", "c");
    cfg.clock = ClockMode::Realtime {
        period: Duration::from_millis(5),
    };
    let started = std::time::Instant::now();
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    let took = started.elapsed();
    slow.join().unwrap();
    let r = &reports[0];
    assert!(
        took >= Duration::from_millis(5 * 30),
        "realtime run took only {took:?}"
    );
    assert!(
        r.outcome.missing >= 1 && r.outcome.late >= 1,
        "missing {} late {}",
        r.outcome.missing,
        r.outcome.late
    );
    assert_eq!(r.outcome.rejected, 0, "{:?}", r.outcome.rejections);
    // The early controls (1.0) were applied (on a loaded machine the first of them can miss
    // its 5 ms tick, which then holds the initial control), the late control (2.0) took effect,
    // and the last interval ran on the last control.
    assert!(
        r.applied
            .iter()
            .all(|&a| a == spec.initial_control || a == 1.0 || a == 2.0),
        "{:?}",
        r.applied
    );
    assert!(r.applied[1..=10].contains(&1.0), "{:?}", r.applied);
    assert_eq!(*r.applied.last().unwrap(), 2.0);
}
