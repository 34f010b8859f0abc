//! A hostile peer on the same Zenoh network as a run, in the default topology (the simulator
//! listens; the controller and the intruder are clients of its session, which routes between
//! them): NaN, malformed, stale and out-of-order measurements, spoofed and invalid specs, puts
//! on the active key, controls under another controller's id, swap requests to nobody, garbage
//! on every key. Each case is refused and counted, and where the intruder cannot win a race
//! the physics stays bit-identical to the clean in-process run; no node stalls.

use controller_node::node::{ControllerConfig, NodeReport, serve as serve_controller};
use messages::convert::episode_to_wire;
use messages::keys::RunKeys;
use messages::{Wire, v1};
use physics::{EpisodeSpec, TargetSpec};
use policies::episode::run_episode;
use policies::{Policy, PolicyConfig, build};
use prost::Message;
use qloop::args::{EpisodeArgs, TrajectoryArgs};
use sim_node::{ClockMode, EpisodeReport, SimConfig, request_swap, serve as serve_sim};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint};
use zenoh::{Session, Wait};

const STEPS: usize = 40;

fn specs(seed: u64) -> Vec<EpisodeSpec> {
    EpisodeArgs {
        trajectory: TrajectoryArgs {
            seed: Some(seed),
            steps: Some(STEPS),
            ..Default::default()
        },
        episodes: Some(2),
        ..Default::default()
    }
    .specs(2)
    .unwrap()
}

/// What a run under attack gave.
struct Attacked {
    reports: Vec<EpisodeReport>,
    controller: NodeReport,
    took: Duration,
}

/// What an intruder sends once its subscriber is declared: the run starts after it (or after
/// the intruder drops it), so that a loaded machine cannot let a whole episode pass before the
/// intruder listens.
type Ready = std::sync::mpsc::Sender<()>;

/// Serves `specs` to a greedy controller node while `intruder` runs on its own client session.
fn run_under_attack(
    run: &str,
    specs: &[EpisodeSpec],
    intruder: impl FnOnce(Session, RunKeys, Ready) + Send + 'static,
) -> Attacked {
    run_policy_under_attack(run, specs, build(&greedy()), intruder)
}

/// How long the paced controller and intruder take per step where a test counts every one of
/// the intruder's controls: a lockstep step otherwise lasts tens of microseconds, and on a
/// loaded machine (the tests of this file run in parallel) the intruder's thread can fall a
/// whole episode behind, its controls arriving after the episode ended, where nothing counts.
const PACE: Duration = Duration::from_millis(5);

/// [`run_under_attack`] with the controller's `policy`.
fn run_policy_under_attack(
    run: &str,
    specs: &[EpisodeSpec],
    policy: Box<dyn Policy>,
    intruder: impl FnOnce(Session, RunKeys, Ready) + Send + 'static,
) -> Attacked {
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let ctrl_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let evil_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", run).unwrap();
    let ccfg = ControllerConfig {
        keys: keys.clone(),
        id: "greedy".into(),
        episodes: Some(specs.len() as u64),
        idle: Some(Duration::from_secs(20)),
        ..ControllerConfig::default()
    };
    let controller =
        std::thread::spawn(move || serve_controller(&ctrl_session, &ccfg, policy, None));
    let evil_keys = keys.clone();
    let (ready, listening) = std::sync::mpsc::channel();
    let evil = std::thread::spawn(move || intruder(evil_session, evil_keys, ready));
    // Until the intruder listens (or gives up), and then a moment for its subscriber's
    // declaration to reach the simulator's session, which routes.
    let _ = listening.recv_timeout(Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(100));
    let cfg = SimConfig {
        keys,
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(2),
        },
        start_timeout: Duration::from_secs(10),
        controller: Some("greedy".into()),
        ..SimConfig::default()
    };
    let started = Instant::now();
    let reports = serve_sim(&sim_session, &cfg, specs, None).unwrap();
    let took = started.elapsed();
    let controller = controller.join().unwrap().unwrap();
    evil.join().unwrap();
    Attacked {
        reports,
        controller,
        took,
    }
}

/// Every episode equals the clean in-process loop bit for bit, with no step on the fallback.
fn assert_clean_physics(specs: &[EpisodeSpec], attacked: &Attacked) {
    assert_eq!(attacked.reports.len(), specs.len());
    for (spec, report) in specs.iter().zip(&attacked.reports) {
        let mut p = build(&greedy());
        let clean = run_episode(spec, p.as_mut()).unwrap();
        assert_eq!(
            report.dr, clean.dr,
            "episode {}: records differ",
            spec.episode
        );
        for k in 0..spec.steps - 1 {
            assert_eq!(
                report.applied[k + 1].to_bits(),
                clean.controls[k].to_bits(),
                "episode {} step {k}: control",
                spec.episode
            );
        }
        assert_eq!(report.outcome.missing, 0, "episode {}", spec.episode);
    }
    assert_eq!(attacked.controller.episodes, specs.len() as u64);
    assert!(
        attacked.took < Duration::from_secs(30),
        "took {:?}",
        attacked.took
    );
}

fn refused(r: &NodeReport, reason: &str) -> u64 {
    r.refused.get(reason).copied().unwrap_or(0)
}

fn rejections(r: &EpisodeReport) -> BTreeMap<String, u32> {
    r.outcome
        .rejections
        .iter()
        .map(|x| (x.reason.clone(), x.count))
        .collect()
}

/// Calls `on` with each measurement the intruder sees until it returns false or `limit` passes
/// (saying `ready` once it listens).
fn watch_measurements(
    session: &Session,
    keys: &RunKeys,
    ready: Ready,
    limit: Duration,
    mut on: impl FnMut(&v1::Measurement) -> bool,
) {
    let sub = session
        .declare_subscriber(keys.measurement())
        .wait()
        .unwrap();
    let _ = ready.send(());
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200)) else {
            continue;
        };
        let Ok(m) = v1::Measurement::decode_bytes(&s.payload().to_bytes()) else {
            continue;
        };
        if !on(&m) {
            return;
        }
    }
}

fn put(session: &Session, key: &str, payload: Vec<u8>) {
    session.put(key, payload).wait().unwrap();
}

#[test]
fn nan_malformed_and_stale_measurements_are_refused_and_counted() {
    let specs = specs(31);
    let attacked = run_under_attack("h-nan", &specs, |s, keys, ready| {
        let key = keys.measurement();
        watch_measurements(&s, &keys, ready, Duration::from_secs(20), |m| {
            if m.episode == 0 && m.step == 10 {
                let next = |dr: Vec<f64>| v1::Measurement {
                    step: 11,
                    t: 12.0 * 0.03,
                    dr,
                    ..m.clone()
                };
                for bad in [
                    next(vec![f64::NAN]),
                    v1::Measurement {
                        applied: Some(f64::INFINITY),
                        ..next(vec![0.01])
                    },
                    v1::Measurement {
                        applied: Some(99.0),
                        ..next(vec![0.01])
                    },
                    v1::Measurement {
                        more_applied: vec![0.5],
                        ..next(vec![0.01])
                    },
                    next(vec![0.01, 0.02]),
                    v1::Measurement {
                        step: 3,
                        ..m.clone()
                    },
                ] {
                    put(&s, &key, bad.encode_to_vec());
                }
                put(&s, &key, vec![0xff, 0xfe, 0x01]);
                return false;
            }
            true
        });
    });
    assert_clean_physics(&specs, &attacked);
    let c = &attacked.controller;
    // Each bad step-11 measurement is refused for its defect, or as stale when it arrives after
    // the real step 11; the old step 3 is stale; the garbage is malformed.
    let total: u64 = c.refused.values().sum();
    assert_eq!(total, 7, "{:?}", c.refused);
    assert_eq!(refused(c, "malformed"), 1, "{:?}", c.refused);
    assert!(refused(c, "stale-step") >= 1, "{:?}", c.refused);
}

/// The simulator's spec of episode 1 with the target flipped: what an intruder would serve.
fn flipped_next_spec(spec: &EpisodeSpec, run: &str) -> Vec<u8> {
    let mut evil = spec.clone();
    evil.episode = 1;
    evil.target = TargetSpec::Bloch([0.0, -1.0, 0.0]);
    let mut w = episode_to_wire(&evil);
    w.run = run.into();
    w.episodes = 2;
    w.encode_to_vec()
}

#[test]
fn a_spoofed_spec_for_the_next_episode_is_never_served() {
    let specs = specs(32);
    let evil_spec = flipped_next_spec(&specs[0], "h-spec");
    let attacked = run_under_attack("h-spec", &specs, move |s, keys, ready| {
        // Right after the last control of episode 0, and again while episode 1 is announced.
        let sub = s.declare_subscriber(keys.control()).wait().unwrap();
        let _ = ready.send(());
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(200)) else {
                continue;
            };
            let Ok(c) = v1::Control::decode_bytes(&sample.payload().to_bytes()) else {
                continue;
            };
            if c.episode == 0 && c.step == STEPS as u64 - 1 {
                for _ in 0..5 {
                    put(&s, &keys.spec(), evil_spec.clone());
                    std::thread::sleep(Duration::from_millis(2));
                }
                return;
            }
        }
    });
    // The spoof reached the controller: before episode 1 started (its policy was prepared for
    // the spoof too), or after (refused as a second spec for the episode in progress). Either
    // way episode 1 ran on the simulator's own spec: its physics equals the clean run's.
    let c = &attacked.controller;
    assert!(
        c.prepared >= 3 || refused(c, "conflicting-spec") >= 1,
        "{c:?}"
    );
    assert_clean_physics(&specs, &attacked);
}

#[test]
fn invalid_and_conflicting_specs_mid_episode_are_refused_whole() {
    let specs = specs(33);
    let spec0 = specs[0].clone();
    let attacked = run_under_attack("h-bad-spec", &specs, move |s, keys, ready| {
        watch_measurements(&s, &keys, ready, Duration::from_secs(20), |m| {
            if m.episode == 0 && m.step == 10 {
                for episode in [0, 1] {
                    let mut w = episode_to_wire(&EpisodeSpec {
                        episode,
                        ..spec0.clone()
                    });
                    w.run = "h-bad-spec".into();
                    w.initial = Some(v1::StateData {
                        dim: 3,
                        pure: true,
                        re: vec![1.0, 0.0, 0.0],
                        im: vec![0.0; 3],
                    });
                    put(&s, &keys.spec(), w.encode_to_vec());
                }
                // Models given by their operators, damaged: a non-Hermitian Hamiltonian and a
                // NaN entry.
                for (episode, damage) in [(0u64, 0usize), (1, 1)] {
                    let q = physics::models::Qubit::new(Default::default()).unwrap();
                    let custom = physics::models::CustomModel::spec_of(&q, "intruder");
                    let mut w = episode_to_wire(&EpisodeSpec {
                        episode,
                        model: physics::ModelSpec::Custom(std::sync::Arc::new(custom)),
                        ..spec0.clone()
                    });
                    w.run = "h-bad-spec".into();
                    if let Some(v1::model_spec::Model::Custom(c)) =
                        w.model.as_mut().and_then(|m| m.model.as_mut())
                    {
                        let h = c.h_control.as_mut().unwrap();
                        match damage {
                            0 => h.im[0] = 0.5,
                            _ => h.re[0] = f64::NAN,
                        }
                    }
                    put(&s, &keys.spec(), w.encode_to_vec());
                }
                let mut other = episode_to_wire(&EpisodeSpec {
                    dt: 0.01,
                    ..spec0.clone()
                });
                other.run = "h-bad-spec".into();
                put(&s, &keys.spec(), other.encode_to_vec());
                return false;
            }
            true
        });
    });
    assert_clean_physics(&specs, &attacked);
    let c = &attacked.controller;
    assert_eq!(refused(c, "invalid-spec"), 4, "{:?}", c.refused);
    assert_eq!(refused(c, "conflicting-spec"), 1, "{:?}", c.refused);
    assert_eq!(c.policy_errors, 0);
}

#[test]
fn puts_on_the_active_key_and_swaps_to_nobody_take_over_nothing() {
    let specs = specs(34);
    let paced = Box::new(Paced(build(&greedy()), PACE));
    let attacked = run_policy_under_attack("h-active", &specs, paced, |s, keys, ready| {
        put(
            &s,
            &keys.active(),
            v1::Active {
                controller: "evil".into(),
                ..Default::default()
            }
            .encode_to_vec(),
        );
        let mut refusals = 0;
        watch_measurements(&s, &keys, ready, Duration::from_secs(20), |m| {
            put(
                &s,
                &keys.control(),
                v1::Control {
                    episode: m.episode,
                    step: m.step,
                    lambda: vec![4.0],
                    controller: "evil".into(),
                }
                .encode_to_vec(),
            );
            if m.step == 5 {
                put(
                    &s,
                    &keys.active(),
                    v1::Active {
                        controller: "evil".into(),
                        ..Default::default()
                    }
                    .encode_to_vec(),
                );
                let reply = request_swap(&s, &keys, "evil", Duration::from_secs(5)).unwrap();
                assert!(!reply.accepted && reply.active == "greedy", "{reply:?}");
                assert!(reply.reason.contains("not ready"), "{reply:?}");
                refusals += 1;
            }
            !(m.episode == 1 && m.step + 1 == STEPS as u64)
        });
        assert_eq!(refusals, 2, "one refused swap per episode");
    });
    assert_clean_physics(&specs, &attacked);
    for r in &attacked.reports {
        assert!(
            rejections(r)
                .get("inactive-controller")
                .copied()
                .unwrap_or(0)
                >= STEPS as u32 - 2,
            "{:?}",
            r.outcome
        );
        assert!(r.active.iter().all(|a| a == "greedy"));
    }
}

#[test]
fn a_second_sender_under_the_controllers_id_is_detected_at_every_step() {
    let specs = specs(35);
    // Both senders take PACE per step, so whichever wins a step the other's control arrives
    // while the episode still runs.
    let paced = Box::new(Paced(build(&greedy()), PACE));
    let attacked = run_policy_under_attack("h-spoof", &specs, paced, |s, keys, ready| {
        watch_measurements(&s, &keys, ready, Duration::from_secs(20), |m| {
            std::thread::sleep(PACE);
            put(
                &s,
                &keys.control(),
                v1::Control {
                    episode: m.episode,
                    step: m.step,
                    lambda: vec![3.25],
                    controller: "greedy".into(),
                }
                .encode_to_vec(),
            );
            !(m.episode == 1 && m.step + 1 == STEPS as u64)
        });
    });
    // Without authentication the intruder may win a race, so the physics may differ; but no
    // step goes unnoticed: each step has two different controls under one id, and the second
    // one to arrive is counted as conflicting (on a loaded machine the intruder's last one or
    // two may arrive after the episode ended, when nothing is counted).
    for r in &attacked.reports {
        let n = rejections(r).get("conflicting").copied().unwrap_or(0);
        assert!(n >= STEPS as u32 - 3, "{:?}", r.outcome);
        assert_eq!(r.outcome.missing, 0);
    }
}

#[test]
fn garbage_on_every_key_changes_nothing_and_stalls_nobody() {
    let specs = specs(36);
    let attacked = run_under_attack("h-garbage", &specs, |s, keys, ready| {
        let garbage = [
            vec![],
            vec![0xff; 7],
            b"not a protobuf".to_vec(),
            vec![0x08; 300],
        ];
        let leaves = [
            keys.spec(),
            keys.measurement(),
            keys.control(),
            keys.active(),
            keys.shadow("greedy"),
            keys.history(),
            keys.truth(),
            messages::keys::controller_status(keys.prefix(), "greedy"),
        ];
        let mut swap_replies = Vec::new();
        watch_measurements(&s, &keys, ready, Duration::from_secs(20), |m| {
            if m.step % 7 == 3 {
                for key in &leaves {
                    for g in &garbage {
                        put(&s, key, g.clone());
                    }
                }
                for key in [keys.spec(), keys.history()] {
                    let _ = s.get(key).payload(vec![0xffu8; 5]).wait();
                }
                if let Ok(replies) = s.get(keys.swap()).payload(vec![0xffu8; 5]).wait()
                    && let Ok(reply) = replies.recv()
                    && let Ok(sample) = reply.into_result()
                {
                    swap_replies
                        .push(v1::SwapReply::decode_bytes(&sample.payload().to_bytes()).unwrap());
                }
            }
            !(m.episode == 1 && m.step + 1 == STEPS as u64)
        });
        assert!(!swap_replies.is_empty());
        assert!(
            swap_replies
                .iter()
                .all(|r| !r.accepted && r.reason.contains("malformed")),
            "{swap_replies:?}"
        );
    });
    assert_clean_physics(&specs, &attacked);
    assert!(refused(&attacked.controller, "malformed") > 0);
    for r in &attacked.reports {
        assert!(
            rejections(r).get("malformed").copied().unwrap_or(0) > 0,
            "{:?}",
            r.outcome
        );
    }
}

/// A policy that takes at least `.1` per step (then answers as `.0`).
struct Paced(Box<dyn Policy>, Duration);

impl Policy for Paced {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> policies::Result<()> {
        self.0.reset(spec)
    }

    fn act(&mut self, obs: &policies::Observation<'_>) -> policies::Result<f64> {
        std::thread::sleep(self.1);
        self.0.act(obs)
    }
}

fn greedy() -> PolicyConfig {
    "greedy".parse().unwrap()
}
