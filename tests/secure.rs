//! The secure configuration over real sessions on 127.0.0.1: mutual TLS with the certificates
//! `qloop certs` makes, and the hub's access control by certificate role. Sessions without a
//! certificate of the CA do not connect; a controller's certificate cannot put a spec, fake the
//! simulator's measurements or active controller, or swap; an observer cannot swap; and a full
//! run of `qloop sim`, `control`, `record` and `swap` as processes works and replays.
//!
//! Why this file is long: every test needs the same certificates, configuration files and
//! process launchers of the secure topology, set up here once.

mod common;
use common::{Guard, fails_with, interrupt, qloop, wait_with_timeout};

use controller_node::node::{ControllerConfig, NodeReport, serve as serve_controller};
use messages::keys::RunKeys;
use messages::v1;
use physics::EpisodeSpec;
use policies::episode::run_episode;
use policies::{PolicyConfig, build};
use prost::Message;
use qloop::args::{EpisodeArgs, TrajectoryArgs};
use sim_node::{ClockMode, EpisodeReport, Fallback, SimConfig, request_swap, serve as serve_sim};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use transport::certs::{CertRequest, issue};
use transport::{Mode, Role, Secure, ZenohOptions, free_loopback_port};
use zenoh::{Session, Wait};

/// A subscriber with its default channel.
type Subscriber =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// A fresh directory with a CA and every role's certificate (the library behind `qloop certs`).
fn certificates(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qloop-secure-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    issue(&dir, &CertRequest::default()).unwrap();
    dir
}

fn tls_endpoint() -> String {
    format!("tls/127.0.0.1:{}", free_loopback_port().unwrap())
}

/// The hub: the simulator's secure session, listening on `endpoint`.
fn hub(dir: &Path, endpoint: &str) -> Session {
    ZenohOptions {
        secure: Some(Secure {
            dir: dir.to_path_buf(),
            role: Role::Sim,
        }),
        listen: vec![endpoint.to_string()],
        ..Default::default()
    }
    .open()
    .unwrap()
}

/// A client of the hub in `role`, with its certificate from `dir`.
fn client(dir: &Path, role: Role, endpoint: &str) -> Session {
    ZenohOptions {
        secure: Some(Secure {
            dir: dir.to_path_buf(),
            role,
        }),
        connect: vec![endpoint.to_string()],
        ..Default::default()
    }
    .open()
    .unwrap()
}

/// Puts `ping` from the hub on `key` until every subscriber has one (their declarations have
/// reached the hub), then drains them.
fn ping_until_subscribed(hub: &Session, key: &str, subs: &[&Subscriber]) {
    let start = Instant::now();
    let mut seen = vec![false; subs.len()];
    while !seen.iter().all(|s| *s) {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "subscribers of {key} never reached the hub"
        );
        hub.put(key, b"ping".to_vec()).wait().unwrap();
        for (sub, seen) in subs.iter().zip(&mut seen) {
            if sub
                .recv_timeout(Duration::from_millis(50))
                .ok()
                .flatten()
                .is_some()
            {
                *seen = true;
            }
        }
    }
    std::thread::sleep(Duration::from_millis(100));
    for sub in subs {
        while sub.try_recv().ok().flatten().is_some() {}
    }
}

fn spec(steps: usize, seed: u64) -> EpisodeSpec {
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

fn sim_config(keys: &RunKeys, clock: ClockMode, active: &str) -> SimConfig {
    SimConfig {
        keys: keys.clone(),
        clock,
        fallback: Fallback::Hold,
        start_timeout: Duration::from_secs(15),
        controller: Some(active.into()),
    }
}

const LOCKSTEP: ClockMode = ClockMode::Lockstep {
    timeout: Duration::from_secs(5),
};

/// Serves `policy` as controller `id` of `keys` for one episode on its own thread.
fn controller(
    session: &Session,
    keys: &RunKeys,
    id: &str,
    policy: &str,
    shadow: bool,
) -> JoinHandle<NodeReport> {
    let cfg = ControllerConfig {
        keys: keys.clone(),
        id: id.into(),
        shadow,
        episodes: Some(1),
        idle: Some(Duration::from_secs(20)),
    };
    let p = build(&policy.parse::<PolicyConfig>().unwrap());
    let session = session.clone();
    std::thread::spawn(move || serve_controller(&session, &cfg, p, None).unwrap())
}

/// Every applied control is the one `policy` computes in process from the same record.
fn driven_by(policy: &str, spec: &EpisodeSpec, report: &EpisodeReport) {
    let mut p = build(&policy.parse::<PolicyConfig>().unwrap());
    let run = run_episode(spec, p.as_mut()).unwrap();
    assert_eq!(report.dr, run.dr, "the record differs");
    for k in 0..spec.steps - 1 {
        assert_eq!(
            report.applied[k + 1].to_bits(),
            run.controls[k].to_bits(),
            "step {k}: the applied control is not {policy}'s"
        );
    }
}

/// Repeats `act` every 10 ms on its own thread until the returned flag is set; the counter
/// says how often it ran.
fn repeat(act: impl Fn() + Send + 'static) -> (Arc<AtomicBool>, Arc<AtomicU64>, JoinHandle<()>) {
    let (stop, count) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicU64::new(0)),
    );
    let (s, c) = (stop.clone(), count.clone());
    let handle = std::thread::spawn(move || {
        while !s.load(Ordering::SeqCst) {
            act();
            c.fetch_add(1, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    (stop, count, handle)
}

#[test]
fn sessions_without_a_certificate_of_the_ca_do_not_connect_and_receive_nothing() {
    let dir = certificates("nocert");
    let rogue = certificates("rogue");
    let endpoint = tls_endpoint();
    let plain = endpoint.replacen("tls/", "tcp/", 1);
    let hub = hub(&dir, &endpoint);
    let keys = RunKeys::new("qloop", "t-nocert").unwrap();
    let observer = client(&dir, Role::Observer, &endpoint);
    let seen = observer
        .declare_subscriber(keys.measurement())
        .wait()
        .unwrap();
    ping_until_subscribed(&hub, &keys.measurement(), &[&seen]);

    // Plain TCP to the TLS port; TLS trusting the CA without a client certificate; a client
    // certificate named qloop-controller from another CA: no session opens.
    assert!(
        ZenohOptions::connecting(&plain).open().is_err(),
        "plain tcp"
    );
    let ca = serde_json::to_string(&dir.join(transport::certs::CA_CERT_FILE)).unwrap();
    let anonymous = zenoh::Config::from_json5(&format!(
        "{{ mode: 'client', connect: {{ endpoints: ['{endpoint}'] }}, \
         scouting: {{ multicast: {{ enabled: false }} }}, \
         transport: {{ link: {{ tls: {{ root_ca_certificate: {ca} }} }} }} }}"
    ))
    .unwrap();
    assert!(
        zenoh::open(anonymous).wait().is_err(),
        "tls without a client certificate"
    );
    let foreign = ZenohOptions {
        secure: Some(Secure {
            dir: rogue.clone(),
            role: Role::Controller,
        }),
        connect: vec![endpoint.clone()],
        ..Default::default()
    };
    assert!(foreign.open().is_err(), "a certificate of another CA");
    // A peer opens even when its links fail: it receives nothing of what the hub publishes.
    let peer = ZenohOptions {
        mode: Some(Mode::Peer),
        connect: vec![plain],
        ..Default::default()
    }
    .open()
    .unwrap();
    let unseen = peer.declare_subscriber(keys.measurement()).wait().unwrap();
    for _ in 0..20 {
        hub.put(keys.measurement(), b"m".to_vec()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(25));
    }
    std::thread::sleep(Duration::from_millis(200));
    let count = |sub: &Subscriber| std::iter::from_fn(|| sub.try_recv().ok().flatten()).count();
    assert_eq!(count(&seen), 20, "the observer of the CA");
    assert_eq!(count(&unseen), 0, "the peer without a certificate");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&rogue).ok();
}

#[test]
fn a_controller_certificate_cannot_put_or_serve_a_spec() {
    let dir = certificates("spec");
    let endpoint = tls_endpoint();
    let hub = hub(&dir, &endpoint);
    let keys = RunKeys::new("qloop", "t-spec").unwrap();
    let spec = spec(50, 5);
    let observer = client(&dir, Role::Observer, &endpoint);
    let specs = observer.declare_subscriber(keys.spec()).wait().unwrap();
    ping_until_subscribed(&hub, &keys.spec(), &[&specs]);

    // Another controller's certificate puts a forged spec (seed 666) and serves it on the
    // spec key, before and during the run.
    let evil = client(&dir, Role::Controller, &endpoint);
    let mut forged = messages::convert::episode_to_wire(&EpisodeSpec {
        seed: 666,
        ..spec.clone()
    });
    forged.run = keys.run().to_string();
    let forged = forged.encode_to_vec();
    let (forged_reply, spec_key) = (forged.clone(), keys.spec());
    let _fake_queryable = evil
        .declare_queryable(keys.spec())
        .callback(move |q| {
            let _ = q.reply(spec_key.as_str(), forged_reply.clone()).wait();
        })
        .wait()
        .unwrap();
    let (evil_session, evil_key) = (evil.clone(), keys.spec());
    let (stop, puts, forger) = repeat(move || {
        evil_session.put(&evil_key, forged.clone()).wait().unwrap();
    });
    std::thread::sleep(Duration::from_millis(300));

    let real = controller(
        &client(&dir, Role::Controller, &endpoint),
        &keys,
        "paqs",
        "paqs",
        false,
    );
    let reports = serve_sim(
        &hub,
        &sim_config(&keys, LOCKSTEP, "paqs"),
        std::slice::from_ref(&spec),
        None,
    )
    .unwrap();
    let served = real.join().unwrap();
    stop.store(true, Ordering::SeqCst);
    forger.join().unwrap();

    assert!(puts.load(Ordering::SeqCst) > 10, "the forger did not run");
    let seeds: Vec<u64> = std::iter::from_fn(|| specs.try_recv().ok().flatten())
        .map(|s| {
            v1::EpisodeSpec::decode(s.payload().to_bytes().as_ref())
                .unwrap()
                .seed
        })
        .collect();
    assert!(!seeds.is_empty(), "the observer saw no spec");
    assert!(
        seeds.iter().all(|&s| s == spec.seed),
        "specs seen: {seeds:?}"
    );
    // The controller never saw the forgery, and served the simulator's spec undisturbed.
    assert!(served.refused.is_empty(), "{:?}", served.refused);
    assert_eq!(served.episodes, 1);
    let outcome = &reports[0].outcome;
    assert_eq!((outcome.missing, outcome.rejected), (0, 0), "{outcome:?}");
    driven_by("paqs", &spec, &reports[0]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn only_an_operator_certificate_can_swap_controllers() {
    let dir = certificates("swap");
    let endpoint = tls_endpoint();
    let hub = hub(&dir, &endpoint);
    let keys = RunKeys::new("qloop", "t-swap").unwrap();
    let spec = spec(400, 8);
    let controllers = client(&dir, Role::Controller, &endpoint);
    let a = controller(&controllers, &keys, "greedy", "greedy", false);
    let b = controller(&controllers, &keys, "linear", "linear=0.05", true);
    // When the run reaches step 10, an observer and a controller each ask for a swap to the
    // ready standby, then an operator does.
    let (observer, operator) = (
        client(&dir, Role::Observer, &endpoint),
        client(&dir, Role::Operator, &endpoint),
    );
    let meas = observer
        .declare_subscriber(keys.measurement())
        .wait()
        .unwrap();
    ping_until_subscribed(&hub, &keys.measurement(), &[&meas]);
    let op_keys = keys.clone();
    let asker = std::thread::spawn(move || {
        loop {
            let sample = meas.recv_timeout(Duration::from_secs(15)).unwrap().unwrap();
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            if m.step >= 10 {
                break;
            }
        }
        let ask = |session: &Session| {
            request_swap(session, &op_keys, "linear", Duration::from_millis(800))
        };
        let refused = [ask(&observer).is_ok(), ask(&controllers).is_ok()];
        let asked_at = std::iter::from_fn(|| meas.try_recv().ok().flatten())
            .filter_map(|s| v1::Measurement::decode(s.payload().to_bytes().as_ref()).ok())
            .map(|m| m.step)
            .last()
            .unwrap_or(10);
        (refused, asked_at, ask(&operator).unwrap())
    });
    let clock = ClockMode::Realtime {
        period: Duration::from_millis(10),
    };
    let reports = serve_sim(
        &hub,
        &sim_config(&keys, clock, "greedy"),
        std::slice::from_ref(&spec),
        None,
    )
    .unwrap();
    let ([observer_answered, controller_answered], asked_at, reply) = asker.join().unwrap();
    let (ra, rb) = (a.join().unwrap(), b.join().unwrap());

    assert!(
        !observer_answered,
        "the observer's swap request was answered"
    );
    assert!(
        !controller_answered,
        "the controller's swap request was answered"
    );
    assert!(reply.accepted, "{reply:?}");
    let active = &reports[0].active;
    assert!(
        reply.step > asked_at,
        "swap at {} before the refused requests ended at {asked_at}",
        reply.step
    );
    assert!(active[..reply.step as usize].iter().all(|c| c == "greedy"));
    assert!(active[reply.step as usize..].iter().all(|c| c == "linear"));
    assert_eq!((ra.role_changes, rb.role_changes), (1, 1));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_controller_certificate_that_claims_the_run_does_not_drive_it() {
    let dir = certificates("takeover");
    let endpoint = tls_endpoint();
    let hub = hub(&dir, &endpoint);
    let keys = RunKeys::new("qloop", "t-takeover").unwrap();
    let spec = spec(60, 3);
    let observer = client(&dir, Role::Observer, &endpoint);
    let watched = observer
        .declare_subscriber(format!("{}/run/{}/**", keys.prefix(), keys.run()))
        .wait()
        .unwrap();
    // The attacker holds a controller certificate: it sees the measurements and answers each
    // with `Active{evil}`, a copy of the measurement naming itself active, and its own control.
    let evil = client(&dir, Role::Controller, &endpoint);
    let evil_meas = evil.declare_subscriber(keys.measurement()).wait().unwrap();
    ping_until_subscribed(&hub, &keys.measurement(), &[&watched, &evil_meas]);
    let attacks = Arc::new(AtomicU64::new(0));
    let (evil_keys, counter) = (keys.clone(), attacks.clone());
    let attacker = std::thread::spawn(move || {
        while let Ok(Some(sample)) = evil_meas.recv_timeout(Duration::from_secs(2)) {
            let Ok(mut m) = v1::Measurement::decode(sample.payload().to_bytes().as_ref()) else {
                continue;
            };
            // Its own forgeries come back to it from its own session.
            if m.active == "evil" {
                continue;
            }
            let active = v1::Active {
                controller: "evil".into(),
                episode: m.episode,
                step: m.step + 1,
            };
            let control = v1::Control {
                episode: m.episode,
                step: m.step,
                lambda: vec![3.9],
                controller: "evil".into(),
            };
            m.active = "evil".into();
            m.step += 1;
            for (key, payload) in [
                (evil_keys.active(), active.encode_to_vec()),
                (evil_keys.measurement(), m.encode_to_vec()),
                (evil_keys.control(), control.encode_to_vec()),
            ] {
                evil.put(key, payload).wait().unwrap();
            }
            counter.fetch_add(1, Ordering::SeqCst);
        }
    });
    let real = controller(
        &client(&dir, Role::Controller, &endpoint),
        &keys,
        "greedy",
        "greedy",
        false,
    );
    let reports = serve_sim(
        &hub,
        &sim_config(&keys, LOCKSTEP, "greedy"),
        std::slice::from_ref(&spec),
        None,
    )
    .unwrap();
    let served = real.join().unwrap();
    attacker.join().unwrap();

    let r = &reports[0];
    assert_eq!(r.outcome.missing, 0, "{:?}", r.outcome);
    assert!(r.active.iter().all(|c| c == "greedy"));
    driven_by("greedy", &spec, r);
    assert!(
        attacks.load(Ordering::SeqCst) > 10,
        "the attacker saw no measurements"
    );
    // The forged controls reached the simulator (a controller's certificate may put controls)
    // and were rejected by the protocol; the forged Active and measurements reached nobody.
    assert!(r.outcome.rejected > 0, "{:?}", r.outcome);
    assert_eq!(served.role_changes, 0);
    assert!(served.refused.is_empty(), "{:?}", served.refused);
    for sample in std::iter::from_fn(|| watched.try_recv().ok().flatten()) {
        let key = sample.key_expr().as_str().to_string();
        let bytes = sample.payload().to_bytes();
        if key == keys.active() {
            let a = v1::Active::decode(bytes.as_ref()).unwrap();
            assert_ne!(a.controller, "evil", "the observer saw a forged Active");
        } else if key == keys.measurement() {
            let m = v1::Measurement::decode(bytes.as_ref()).unwrap();
            assert_eq!(m.active, "greedy", "the observer saw a forged measurement");
        } else if key == keys.control() {
            let c = v1::Control::decode(bytes.as_ref()).unwrap();
            assert!(c.controller == "greedy" || c.controller == "evil");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn through_a_router_the_router_enforces_the_rules_on_every_node() {
    let dir = certificates("router");
    let endpoint = tls_endpoint();
    let secure = |role, mode| ZenohOptions {
        mode,
        secure: Some(Secure {
            dir: dir.clone(),
            role,
        }),
        connect: vec![endpoint.clone()],
        ..Default::default()
    };
    let _router = ZenohOptions {
        mode: Some(Mode::Router),
        secure: Some(Secure {
            dir: dir.clone(),
            role: Role::Router,
        }),
        listen: vec![endpoint.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let sim = secure(Role::Sim, Some(Mode::Client)).open().unwrap();
    let keys = RunKeys::new("qloop", "t-router").unwrap();
    let spec = spec(40, 6);
    let observer = secure(Role::Observer, None).open().unwrap();
    let watched = observer.declare_subscriber(keys.all()).wait().unwrap();
    ping_until_subscribed(&sim, &keys.stats(), &[&watched]);
    // A controller's certificate puts a forged spec; the router drops it.
    let evil = secure(Role::Controller, None).open().unwrap();
    let mut forged = messages::convert::episode_to_wire(&EpisodeSpec {
        seed: 666,
        ..spec.clone()
    });
    forged.run = keys.run().to_string();
    let (forged, evil_key) = (forged.encode_to_vec(), keys.spec());
    let (stop, puts, forger) = repeat(move || {
        evil.put(&evil_key, forged.clone()).wait().unwrap();
    });
    std::thread::sleep(Duration::from_millis(300));
    let real = controller(
        &secure(Role::Controller, None).open().unwrap(),
        &keys,
        "paqs",
        "paqs",
        false,
    );
    let reports = serve_sim(
        &sim,
        &sim_config(&keys, LOCKSTEP, "paqs"),
        std::slice::from_ref(&spec),
        None,
    )
    .unwrap();
    let served = real.join().unwrap();
    stop.store(true, Ordering::SeqCst);
    forger.join().unwrap();
    std::thread::sleep(Duration::from_millis(200));

    assert!(puts.load(Ordering::SeqCst) > 10, "the forger did not run");
    let outcome = &reports[0].outcome;
    assert_eq!((outcome.missing, outcome.rejected), (0, 0), "{outcome:?}");
    assert!(served.refused.is_empty(), "{:?}", served.refused);
    driven_by("paqs", &spec, &reports[0]);
    // The observer got the simulator's results and the controller's controls, and no forgery.
    let mut seen = std::collections::BTreeMap::<String, usize>::new();
    for sample in std::iter::from_fn(|| watched.try_recv().ok().flatten()) {
        let key = sample.key_expr().as_str().to_string();
        if key == keys.spec() {
            let s = v1::EpisodeSpec::decode(sample.payload().to_bytes().as_ref()).unwrap();
            assert_eq!(s.seed, spec.seed, "the observer saw a forged spec");
        }
        *seen.entry(key).or_default() += 1;
    }
    for key in [keys.spec(), keys.truth(), keys.outcome(), keys.control()] {
        assert!(seen.contains_key(&key), "nothing on {key}: {seen:?}");
    }
    assert_eq!(seen[&keys.measurement()], spec.steps);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_secure_flag_gives_each_role_its_configuration_and_the_tls_endpoint() {
    let dir = certificates("flag");
    let args = qloop::args::SessionArgs {
        secure: Some(dir.clone()),
        ..Default::default()
    };
    let json = |role, key: &str| {
        args.options_as(role)
            .to_config()
            .unwrap()
            .get_json(key)
            .unwrap()
    };
    let endpoint = format!("[\"{}\"]", transport::DEFAULT_TLS_ENDPOINT);
    assert_eq!(json(Role::Sim, "listen/endpoints"), endpoint);
    assert_eq!(json(Role::Sim, "access_control/enabled"), "true");
    for role in [Role::Controller, Role::Operator, Role::Observer] {
        assert_eq!(json(role, "mode"), "\"client\"", "{role}");
        assert_eq!(json(role, "connect/endpoints"), endpoint, "{role}");
        assert_eq!(json(role, "listen/endpoints"), "[]", "{role}");
        let cert = json(role, "transport/link/tls/connect_certificate");
        assert!(cert.contains(&format!("{role}.pem")) && cert.contains(dir.to_str().unwrap()));
    }
    // The simulator behind a router is a client with its own certificate and no rules.
    let via_router = qloop::args::SessionArgs {
        mode: Some(Mode::Client),
        ..args.clone()
    };
    let config = via_router.options_as(Role::Sim).to_config().unwrap();
    assert_eq!(config.get_json("access_control/enabled").unwrap(), "false");
    assert!(
        config
            .get_json("transport/link/tls/connect_certificate")
            .unwrap()
            .contains("sim.pem")
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The shipped secure configuration of `role` in this repository.
fn shipped(role: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("config/secure")
        .join(format!("{role}.json5"))
        .to_string_lossy()
        .into_owned()
}

#[test]
fn qloop_certs_validates_its_flags_and_refuses_to_overwrite() {
    let dir = std::env::temp_dir().join(format!("qloop-secure-flags-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let out = dir.join("certs");
    let out = out.to_str().unwrap();
    fails_with(&["certs", "--out", out, "--san", "bad host"], "--san");
    fails_with(&["certs", "--out", out, "--days", "0"], "--days");
    fails_with(
        &["certs", "--out", out, "--ca", "/nonexistent"],
        "--ca /nonexistent",
    );
    assert!(!Path::new(out).exists());
    let made = qloop()
        .args(["certs", "--out", out, "--san", "sim.lab"])
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let before = std::fs::read(Path::new(out).join("ca.pem")).unwrap();
    fails_with(&["certs", "--out", out], "--force");
    assert_eq!(
        std::fs::read(Path::new(out).join("ca.pem")).unwrap(),
        before
    );
    let again = qloop()
        .args(["certs", "--out", out, "--force"])
        .output()
        .unwrap();
    assert!(again.status.success());
    assert_ne!(
        std::fs::read(Path::new(out).join("ca.pem")).unwrap(),
        before
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_secure_run_of_sim_controllers_recorder_and_swap_as_processes_replays() {
    let dir = std::env::temp_dir().join(format!("qloop-secure-run-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    // `qloop certs` in the working directory of the nodes, as the shipped configs expect.
    let made = qloop()
        .args(["certs", "--out", "certs"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let certs = dir.join("certs");
    let certs = certs.to_str().unwrap();
    let endpoint = tls_endpoint();
    let node = |args: &[&str]| {
        let mut c = qloop();
        c.current_dir(&dir).args(args).args(["--run", "sec"]);
        c
    };
    let mut sim = Guard(
        node(&[
            "sim",
            "--zenoh-config",
            &shipped("sim"),
            "--listen",
            &endpoint,
        ])
        .args([
            "--episodes",
            "2",
            "--steps",
            "150",
            "--seed",
            "2",
            "--controller",
            "a",
        ])
        .args(["--clock", "realtime", "--period-us", "8000", "--json"])
        .stderr(std::fs::File::create(dir.join("sim.log")).unwrap())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap(),
    );
    // The recorder must connect (a client fails when nobody listens yet): wait for the hub.
    let start = Instant::now();
    let probe = ZenohOptions {
        secure: Some(Secure {
            dir: dir.join("certs"),
            role: Role::Observer,
        }),
        connect: vec![endpoint.clone()],
        ..Default::default()
    };
    while probe.open().is_err() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the simulator never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut recorder = Guard(
        node(&[
            "record",
            "--zenoh-config",
            &shipped("observer"),
            "--connect",
            &endpoint,
        ])
        .args(["--output", "run.mcap"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap(),
    );
    // The controllers start the run once the recorder says it is recording (and its
    // subscriptions had a moment to reach the simulator).
    let recorder_log = common::until_recording(&mut recorder.0);
    std::thread::sleep(Duration::from_millis(300));
    let control = |how: [&str; 2], id: &str, shadow: bool| {
        let mut c = node(&["control", how[0], how[1], "--connect", &endpoint]);
        c.args(["--policy", "paqs", "--id", id, "--episodes", "2", "--json"]);
        if shadow {
            c.arg("--shadow");
        }
        Guard(c.stdout(Stdio::null()).spawn().unwrap())
    };
    let mut a = control(["--secure", certs], "a", false);
    let mut b = control(["--zenoh-config", &shipped("controller")], "b", true);
    // An observer's certificate gets no answer; the operator's swap is accepted once b is ready.
    let refused = node(&[
        "swap",
        "--zenoh-config",
        &shipped("observer"),
        "--connect",
        &endpoint,
    ])
    .args(["--to", "b", "--timeout-s", "0.5"])
    .output()
    .unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("no simulator answered"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let start = Instant::now();
    let swap = loop {
        let out = qloop()
            .args([
                "swap",
                "--secure",
                certs,
                "--connect",
                &endpoint,
                "--run",
                "sec",
                "--to",
                "b",
            ])
            .args(["--timeout-s", "2", "--json"])
            .output()
            .unwrap();
        let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        if reply["accepted"] == true {
            break reply;
        }
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "no swap accepted: {reply}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(swap["active"], "b");
    for (name, child) in [("sim", &mut sim), ("a", &mut a), ("b", &mut b)] {
        let status = wait_with_timeout(&mut child.0, Duration::from_secs(60));
        let log = std::fs::read_to_string(dir.join("sim.log")).unwrap_or_default();
        assert!(
            status.success(),
            "{name} failed: {status}; the simulator's log: {log}"
        );
    }
    let mut out = String::new();
    std::io::Read::read_to_string(sim.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["outcomes"].as_array().unwrap().len(), 2, "{v}");
    // A second for the run's last messages to reach the recorder on a loaded machine.
    std::thread::sleep(Duration::from_secs(1));
    interrupt(&recorder.0);
    assert!(
        wait_with_timeout(&mut recorder.0, Duration::from_secs(10)).success(),
        "the recorder failed: {}",
        recorder_log.join().unwrap_or_default()
    );
    let recording = dir.join("run.mcap");
    let inspect = common::json(&["inspect", "--json", recording.to_str().unwrap()]);
    assert_eq!(
        inspect["outcomes"].as_array().unwrap().len(),
        2,
        "{inspect}"
    );
    // Both controllers are recorded (a's controls, b's shadow ones before the swap and its
    // controls after), and the recording replays under their policy and re-simulates.
    for args in [
        vec!["replay", recording.to_str().unwrap(), "--policy", "paqs"],
        vec!["resim", recording.to_str().unwrap()],
    ] {
        let out = qloop().args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
