//! Joining and failing mid-episode: a standby controller that starts in the middle of an
//! episode catches up from the simulator's history and can take over; a controller process
//! killed mid-episode makes the simulator apply (and count) its fallback, and a restarted one
//! resumes at the current step; a recorder whose simulator is killed closes a readable file.

mod common;
use common::{Guard, qloop};

use controller_node::node::{ControllerConfig, serve as serve_controller};
use messages::keys::RunKeys;
use messages::v1;
use policies::{Observation, Policy};
use policies::{PolicyConfig, build};
use prost::Message;
use qloop::args::{EpisodeArgs, TrajectoryArgs};
use qloop::replay::episodes;
use recordings::{McapLog, Recorder, read_recording};
use sim_node::{ClockMode, SimConfig, serve as serve_sim};
use std::process::Stdio;
use std::time::{Duration, Instant};
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint, wait_until_reachable};
use zenoh::Wait;

fn spec(steps: usize, seed: u64) -> physics::EpisodeSpec {
    EpisodeArgs {
        trajectory: TrajectoryArgs {
            steps: Some(steps),
            seed: Some(seed),
            ..Default::default()
        },
        episodes: Some(1),
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0)
}

/// Greedy control that takes a millisecond per step, so that a lockstep episode lasts long
/// enough for another node to join it.
struct SlowGreedy(Box<dyn Policy>);

impl Policy for SlowGreedy {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn reset(&mut self, spec: &physics::EpisodeSpec) -> policies::Result<()> {
        self.0.reset(spec)
    }

    fn act(&mut self, obs: &Observation<'_>) -> policies::Result<f64> {
        std::thread::sleep(Duration::from_millis(1));
        self.0.act(obs)
    }
}

fn greedy(slow: bool) -> Box<dyn Policy> {
    let p = build(&"greedy".parse::<PolicyConfig>().unwrap());
    if slow { Box::new(SlowGreedy(p)) } else { p }
}

fn controller(
    session: &zenoh::Session,
    keys: &RunKeys,
    id: &str,
    shadow: bool,
    slow: bool,
) -> std::thread::JoinHandle<controller_node::node::NodeReport> {
    let cfg = ControllerConfig {
        keys: keys.clone(),
        id: id.into(),
        shadow,
        episodes: Some(1),
        idle: Some(Duration::from_secs(20)),
    };
    let session = session.clone();
    std::thread::spawn(move || serve_controller(&session, &cfg, greedy(slow), None).unwrap())
}

/// A standby started at step 100 of a 500-step lockstep episode (the active controller takes
/// a millisecond per step) feeds the steps it missed from the simulator's history, then
/// shadows the active controller bit for bit, and takes over at step 350: every step is fed to
/// it exactly once, no step misses its control, and the applied controls after the swap are
/// its own.
#[test]
fn a_standby_started_mid_episode_catches_up_and_takes_over() {
    let spec = spec(500, 21);
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let ctrl_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let rec_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let op_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", "t-join").unwrap();
    let dir = std::env::temp_dir().join(format!("qloop-join-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("join.mcap");
    let log = McapLog::create(&path).unwrap().shared();
    let recorder = Recorder::start(&rec_session, &[keys.all()], log.clone()).unwrap();
    wait_until_reachable(
        &sim_session,
        &rec_session,
        "qloop/test/rec-ready",
        Duration::from_secs(10),
    )
    .unwrap();
    let a = controller(&ctrl_session, &keys, "a", false, true);
    let (op_keys, op_ctrl, join_at, swap_at) = (keys.clone(), ctrl_session.clone(), 100, 350);
    let operator = std::thread::spawn(move || {
        let meas = op_session
            .declare_subscriber(op_keys.measurement())
            .wait()
            .unwrap();
        let mut b = None;
        loop {
            let Ok(Some(sample)) = meas.recv_timeout(Duration::from_secs(10)) else {
                panic!("no measurement")
            };
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            if m.step == join_at {
                b = Some(controller(&op_ctrl, &op_keys, "b", true, false));
            }
            if m.step == swap_at {
                let reply =
                    sim_node::request_swap(&op_session, &op_keys, "b", Duration::from_secs(5))
                        .unwrap();
                assert!(reply.accepted, "{reply:?}");
                assert!(reply.step > swap_at, "{reply:?}");
                return b.expect("b started");
            }
        }
    });
    let cfg = SimConfig {
        keys: keys.clone(),
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(2),
        },
        start_timeout: Duration::from_secs(10),
        controller: Some("a".into()),
        ..SimConfig::default()
    };
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    let b = operator.join().unwrap();
    let (ra, rb) = (a.join().unwrap(), b.join().unwrap());
    std::thread::sleep(Duration::from_millis(200));
    recorder.stop().unwrap();
    log.finish().unwrap();

    let r = &reports[0];
    assert_eq!(r.outcome.missing, 0, "a step ran on the fallback");
    // Every step reached b exactly once: from the history, as a standby, or as the active one.
    assert!(
        rb.caught_up >= join_at,
        "b caught up {} steps",
        rb.caught_up
    );
    assert_eq!(
        rb.caught_up + rb.shadow_controls + rb.controls,
        spec.steps as u64,
        "b: {rb:?}"
    );
    assert_eq!(ra.role_changes, 1);
    assert!(
        rb.controls > 100,
        "b drove {} steps after the swap",
        rb.controls
    );
    let rec = read_recording(&path).unwrap();
    let ep = &episodes(&rec).unwrap()[0];
    let shadow = &ep.shadow["b"];
    let first_shadow = *shadow.keys().next().expect("b published shadow controls");
    // b started at step 100 and must be shadowing well before the swap at 350.
    assert!(first_shadow < 300, "b first shadowed step {first_shadow}");
    for (&k, &lambda) in shadow {
        let applied = ep.accepted_control(k).expect("every step has a control");
        assert_eq!(applied.controller, "a", "step {k}");
        assert_eq!(
            lambda.to_bits(),
            applied.lambda[0].to_bits(),
            "b's shadow control differs from a's at step {k}"
        );
    }
    let last = ep.accepted_control(spec.steps as u64 - 1).unwrap();
    assert_eq!(last.controller, "b");
    std::fs::remove_dir_all(&dir).ok();
}

fn control_process(endpoint: &str, run: &str) -> Guard {
    Guard(
        qloop()
            .args([
                "control",
                "--connect",
                endpoint,
                "--run",
                run,
                "--policy",
                "greedy",
                "--id",
                "greedy",
                "--idle-s",
                "20",
            ])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// The controller process is killed (SIGKILL) at step 60 of a 3000-step lockstep episode: the
/// simulator applies its fallback to the following steps and counts them missing; a new
/// controller process started some 16 fallback steps later resumes at the current step (it feeds the steps it
/// missed from the history), so the rest of the episode runs on its controls. Killed at once
/// and restarted within a few seconds, the loss stays small and bounded.
#[test]
fn a_killed_controller_is_covered_by_the_fallback_and_a_restarted_one_resumes() {
    // Long enough that the kill lands mid-episode however late the operator's thread sees
    // step 60 (a healthy lockstep step takes tens of microseconds).
    let spec = spec(3000, 23);
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let op_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", "t-kill").unwrap();
    let first = control_process(&endpoint, keys.run());
    let (op_keys, op_endpoint) = (keys.clone(), endpoint.clone());
    let operator = std::thread::spawn(move || {
        let meas = op_session
            .declare_subscriber(op_keys.measurement())
            .wait()
            .unwrap();
        let mut first = Some(first);
        // Steps on the fallback arrive one lockstep timeout (100 ms) apart; the measurements
        // queued before the kill arrive at once. Counting the slow ones makes the restart come
        // after ~15 missing steps however late this thread saw step 60 on a loaded machine.
        let (mut last, mut slow) = (Instant::now(), 0);
        loop {
            let Ok(Some(sample)) = meas.recv_timeout(Duration::from_secs(20)) else {
                panic!("no measurement")
            };
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            if m.step >= 60 && first.is_some() {
                // Dropping the guard kills the process.
                drop(first.take());
                last = Instant::now();
                continue;
            }
            if first.is_none() {
                if last.elapsed() >= Duration::from_millis(60) {
                    slow += 1;
                }
                last = Instant::now();
                if slow >= 16 {
                    return control_process(&op_endpoint, op_keys.run());
                }
            }
        }
    });
    let cfg = SimConfig {
        keys: keys.clone(),
        clock: ClockMode::Lockstep {
            timeout: Duration::from_millis(100),
        },
        start_timeout: Duration::from_secs(20),
        controller: Some("greedy".into()),
        ..SimConfig::default()
    };
    let started = Instant::now();
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    let _second = operator.join().unwrap();
    let r = &reports[0];
    // About 16 steps after the kill ran on the fallback before the restart (counted by their
    // spacing, whenever the operator saw step 60); a restart within ~6 s costs at most 60 more
    // (without the resume all remaining steps would be missing).
    assert!(
        (15..=80).contains(&r.outcome.missing),
        "missing {} (episode took {:?})",
        r.outcome.missing,
        started.elapsed()
    );
    // The fallback held the last applied control over the missing steps.
    assert_eq!(r.applied.len(), spec.steps);
    // Had the restarted controller not resumed, the remaining 220 steps would all be missing;
    // with it, greedy control brings the fidelity far above the uncontrolled 0.5.
    assert!(
        r.outcome.final_fidelity > 0.6,
        "final fidelity {}",
        r.outcome.final_fidelity
    );
}

/// `qloop record --idle-s 1` closes its file by itself when the simulator it records is killed
/// mid-run: the file is complete (no damage) and holds the episode's first steps.
#[test]
fn a_recorder_closes_a_readable_file_when_the_simulator_is_killed() {
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let dir = std::env::temp_dir().join(format!("qloop-simkill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("rec.mcap");
    let sim = Guard(
        qloop()
            .args([
                "sim",
                "--listen",
                &endpoint,
                "--run",
                "kill",
                "--episodes",
                "1",
                "--steps",
                "100000",
                "--clock",
                "realtime",
                "--period-us",
                "1000",
            ])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut recorder = Guard(
        qloop()
            .args([
                "record",
                "--connect",
                &endpoint,
                "--run",
                "kill",
                "--idle-s",
                "1",
                "-o",
            ])
            .arg(&path)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let _control = control_process(&endpoint, "kill");
    // Let the run go for a while, then kill the simulator outright.
    let start = Instant::now();
    std::thread::sleep(Duration::from_millis(1500));
    drop(sim);
    let status = loop {
        if let Some(s) = recorder.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the recorder did not stop after the simulator died"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "recorder exit status {status}");
    let rec = read_recording(&path).unwrap();
    assert!(rec.damage.is_none(), "damage: {:?}", rec.damage);
    let measurements = rec
        .messages
        .iter()
        .filter(|m| m.topic.ends_with("/measurement"))
        .count();
    assert!(
        measurements > 50,
        "only {measurements} measurements recorded"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A controller process stopped (SIGSTOP) at step 40 of a 300-step lockstep episode and
/// continued (SIGCONT) 1 s later: the simulator covers the steps without a control by its
/// fallback and counts them, the stale controls the controller sends for its backlog are
/// rejected as repeated steps, and the episode completes on the controller's controls again;
/// nobody stalls.
#[test]
fn a_stopped_controller_is_covered_by_the_fallback_and_resumes_when_continued() {
    let spec = spec(300, 29);
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let op_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", "t-stop").unwrap();
    let controller = control_process(&endpoint, keys.run());
    let pid = controller.0.id() as i32;
    let op_keys = keys.clone();
    let operator = std::thread::spawn(move || {
        let meas = op_session
            .declare_subscriber(op_keys.measurement())
            .wait()
            .unwrap();
        loop {
            let Ok(Some(sample)) = meas.recv_timeout(Duration::from_secs(20)) else {
                panic!("no measurement")
            };
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            if m.step == 40 {
                // SAFETY: stopping and continuing our own child process.
                unsafe { libc::kill(pid, libc::SIGSTOP) };
                std::thread::sleep(Duration::from_secs(1));
                unsafe { libc::kill(pid, libc::SIGCONT) };
                return;
            }
        }
    });
    let cfg = SimConfig {
        keys,
        clock: ClockMode::Lockstep {
            timeout: Duration::from_millis(50),
        },
        start_timeout: Duration::from_secs(20),
        controller: Some("greedy".into()),
        ..SimConfig::default()
    };
    let started = Instant::now();
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    operator.join().unwrap();
    let r = &reports[0];
    let took = started.elapsed();
    // About 1 s / 50 ms = 20 steps ran on the fallback; far fewer than the 260 that remain.
    assert!(
        (5..=100).contains(&r.outcome.missing),
        "missing {} (episode took {took:?})",
        r.outcome.missing
    );
    assert!(took < Duration::from_secs(15), "took {took:?}");
    assert!(r.outcome.final_fidelity > 0.6, "{:?}", r.outcome);
    drop(controller);
}
