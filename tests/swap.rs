//! Hot swap and shadow mode: a standby controller follows the run, publishes on its shadow key
//! and takes over from the step the simulator names in its reply to a swap request; swaps within one episode lose and double no
//! step, and both controllers' controls are recorded.

use controller_node::node::{ControllerConfig, serve as serve_controller};
use messages::keys::RunKeys;
use messages::v1;
use policies::{PolicyConfig, build};
use prost::Message;
use qloop::args::{EpisodeArgs, TrajectoryArgs};
use qloop::replay::{episodes, shadow_disagreement};
use recordings::{McapLog, Recorder, read_recording};
use sim_node::{ClockMode, SimConfig, request_swap, serve as serve_sim};
use std::time::Duration;
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint, wait_until_reachable};
use zenoh::Wait;

#[test]
fn swapping_controllers_within_an_episode_loses_no_step() {
    let spec = EpisodeArgs {
        trajectory: TrajectoryArgs {
            steps: Some(80),
            seed: Some(9),
            ..Default::default()
        },
        episodes: Some(1),
        ..Default::default()
    }
    .specs(1)
    .unwrap()
    .remove(0);
    let endpoint = loopback_endpoint(free_loopback_port().unwrap());
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let ctrl_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let rec_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let op_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", "t-swap").unwrap();
    let dir = std::env::temp_dir().join(format!("qloop-swap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("swap.mcap");
    let log = McapLog::create(&path).unwrap().shared();
    let recorder = Recorder::start(&rec_session, &[keys.all()], log.clone()).unwrap();
    wait_until_reachable(
        &sim_session,
        &rec_session,
        "qloop/test/rec-ready",
        Duration::from_secs(10),
    )
    .unwrap();

    let node = |id: &str, shadow: bool, policy: &str| {
        let cfg = ControllerConfig {
            keys: keys.clone(),
            id: id.into(),
            shadow,
            episodes: Some(1),
            idle: Some(Duration::from_secs(20)),
        };
        let p = build(&policy.parse::<PolicyConfig>().unwrap());
        let session = ctrl_session.clone();
        std::thread::spawn(move || serve_controller(&session, &cfg, p, None))
    };
    let a = node("greedy", false, "greedy");
    let b = node("linear", true, "linear=0.05");
    // The operator swaps when the simulator reaches steps 15, 35 and 55.
    let (op_keys, swaps) = (
        keys.clone(),
        [(15u64, "linear"), (35, "greedy"), (55, "linear")],
    );
    let operator = std::thread::spawn(move || {
        let meas = op_session
            .declare_subscriber(op_keys.measurement())
            .wait()
            .unwrap();
        let mut replies = Vec::new();
        while replies.len() < swaps.len() {
            let Ok(Some(sample)) = meas.recv_timeout(Duration::from_secs(10)) else {
                panic!("no measurement")
            };
            let m = v1::Measurement::decode(sample.payload().to_bytes().as_ref()).unwrap();
            let (at, to) = swaps[replies.len()];
            if m.step == at {
                let reply =
                    request_swap(&op_session, &op_keys, to, Duration::from_secs(5)).unwrap();
                assert!(reply.accepted, "{reply:?}");
                replies.push(reply);
            }
        }
        replies
    });
    let cfg = SimConfig {
        keys: keys.clone(),
        // A step lost in the swap would wait out this timeout and count as missing; 5 s keeps
        // a starved thread on a loaded machine from looking like one.
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(5),
        },
        start_timeout: Duration::from_secs(10),
        controller: Some("greedy".into()),
        ..SimConfig::default()
    };
    let reports = serve_sim(&sim_session, &cfg, std::slice::from_ref(&spec), None).unwrap();
    let replies = operator.join().unwrap();
    let (ra, rb) = (a.join().unwrap().unwrap(), b.join().unwrap().unwrap());
    std::thread::sleep(Duration::from_millis(200));
    recorder.stop().unwrap();
    log.finish().unwrap();

    let r = &reports[0];
    assert_eq!(r.outcome.missing, 0, "a step ran on the fallback");
    assert_eq!(
        r.applied.len(),
        spec.steps,
        "one applied control per interval"
    );
    // Each swap lands exactly where the simulator said: the measurements name the old
    // controller before the reply's step and the new one from it on.
    for (i, reply) in replies.iter().enumerate() {
        let until = replies.get(i + 1).map_or(spec.steps as u64, |r| r.step);
        for k in reply.step..until {
            assert_eq!(r.active[k as usize], reply.active, "step {k}");
        }
        assert_ne!(r.active[reply.step as usize - 1], reply.active);
    }
    assert_eq!(ra.role_changes, 3);
    assert_eq!(rb.role_changes, 3);
    assert!(ra.shadow_controls > 0 && rb.shadow_controls > 0 && ra.controls > 0 && rb.controls > 0);
    // Against the recording: every applied control is one controller's control of the
    // previous step; early steps are greedy's, late ones linear's.
    let rec = read_recording(&path).unwrap();
    let eps = episodes(&rec).unwrap();
    let ep = &eps[0];
    let value_of = |who: &str, k: u64| -> Option<f64> {
        ep.controls
            .iter()
            .find(|c| c.step == k && c.controller == who)
            .map(|c| c.lambda[0])
            .or_else(|| ep.shadow.get(who).and_then(|s| s.get(&k).copied()))
    };
    let mut by = std::collections::BTreeMap::new();
    for k in 0..spec.steps as u64 - 1 {
        let applied = ep.truth[&(k + 1)].lambda;
        let owner = ["greedy", "linear"]
            .into_iter()
            .find(|w| value_of(w, k).is_some_and(|v| v.to_bits() == applied.to_bits()));
        let owner =
            owner.unwrap_or_else(|| panic!("step {k}: applied {applied} is nobody's control"));
        *by.entry(owner).or_insert(0) += 1;
        if k < 10 {
            assert_eq!(owner, "greedy", "step {k}");
        }
        if k > 60 {
            assert_eq!(owner, "linear", "step {k}");
        }
    }
    assert!(by["greedy"] >= 30 && by["linear"] >= 30, "{by:?}");
    // Both standby streams were recorded and are compared with the applied controls.
    let d = shadow_disagreement(&eps);
    let names: Vec<&str> = d.iter().map(|x| x.controller.as_str()).collect();
    assert!(
        names.contains(&"linear") && names.contains(&"greedy"),
        "{names:?}"
    );
    assert!(d.iter().all(|x| x.steps > 0 && x.max_abs > 0.0));
    std::fs::remove_dir_all(&dir).ok();
}
