//! Table-driven tests of the two sessions, driven directly with bytes: what each accepts,
//! refuses and counts, and who is active when.

use messages::convert::episode_to_wire;
use messages::v1;
use physics::models::QubitParams;
use physics::{Controls, EpisodeSpec, ModelSpec, Scheme, State, StateData, TargetSpec};
use prost::Message;
use protocol::{
    ControlEvent, ControllerSession, FallbackRule, InputRejection, MeasurementEvent, Rejection,
    Role, SimSession, SpecEvent, StatusEvent, spec_digest,
};

fn spec(episode: u64) -> EpisodeSpec {
    EpisodeSpec {
        model: ModelSpec::Qubit(QubitParams::default()),
        scheme: Scheme::Rouchon,
        dt: 0.03,
        steps: 10,
        seed: 0,
        episode,
        initial: StateData::from_state(&State::from_bloch([0.0, 0.0, 1.0]).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -4.0,
        lambda_max: 4.0,
        initial_control: 0.0,
        delay_steps: 0,
        detector_bandwidth: 0.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
    }
}

fn wire(spec: &EpisodeSpec) -> Vec<u8> {
    let mut w = episode_to_wire(spec);
    w.run = "r".into();
    w.encode_to_vec()
}

fn status(id: &str, episode: u64, digest: u64, active: bool) -> Vec<u8> {
    v1::ControllerStatus {
        id: id.into(),
        policy: "p".into(),
        run: "r".into(),
        active,
        episode,
        step: 0,
        spec_digest: digest,
    }
    .encode_to_vec()
}

fn control(id: &str, episode: u64, step: u64, lambda: &[f64]) -> Vec<u8> {
    v1::Control {
        episode,
        step,
        lambda: lambda.to_vec(),
        controller: id.into(),
    }
    .encode_to_vec()
}

fn swap(to: &str) -> Vec<u8> {
    v1::SwapRequest {
        controller: to.into(),
    }
    .encode_to_vec()
}

/// A simulator session of run "r" serving episode 2, with `a` and `b` ready and `a` active.
fn started() -> (SimSession, u64) {
    let mut s = SimSession::new("r", Some("a".into()), FallbackRule::Hold, false);
    let w = wire(&spec(2));
    let d = spec_digest(&w);
    s.begin(spec(2), w);
    for id in ["a", "b"] {
        assert!(matches!(
            s.on_status(&status(id, 2, d, id == "a")),
            StatusEvent::Ready { .. }
        ));
    }
    assert!(s.can_start());
    s.start();
    (s, d)
}

#[test]
fn the_simulator_counts_a_controller_ready_only_for_its_own_spec() {
    let mut s = SimSession::new("r", None, FallbackRule::Hold, false);
    let w = wire(&spec(2));
    let d = spec_digest(&w);
    s.begin(spec(2), w);
    let cases: [(Vec<u8>, StatusEvent); 5] = [
        (vec![0xff, 0x01], StatusEvent::Malformed),
        (status("a", 3, d, true), StatusEvent::Ignored),
        (status("a/b", 2, d, true), StatusEvent::Ignored),
        (
            status("a", 2, d ^ 1, true),
            StatusEvent::WrongSpec { id: "a".into() },
        ),
        (
            status("b", 2, d, false),
            StatusEvent::Ready {
                id: "b".into(),
                became_active: false,
            },
        ),
    ];
    for (payload, want) in cases {
        assert_eq!(s.on_status(&payload), want);
    }
    // A standby alone does not start the episode until it is handed the run.
    assert!(!s.can_start());
    assert_eq!(s.hand_over(), Some("b".into()));
    assert!(s.can_start());
}

/// A status that says its sender served episode `episode` up to `step`.
fn progress(id: &str, run: &str, episode: u64, step: u64, digest: u64) -> Vec<u8> {
    v1::ControllerStatus {
        id: id.into(),
        policy: "p".into(),
        run: run.into(),
        active: false,
        episode,
        step,
        spec_digest: digest,
    }
    .encode_to_vec()
}

#[test]
fn the_run_ends_only_when_every_controller_heard_of_served_the_last_step() {
    let (mut s, d) = started();
    // `c` lags: its only status names an older episode, so it was never ready in time, and
    // it still has this episode's measurements to serve.
    s.on_status(&progress("c", "r", 0, 0, 1));
    // Statuses of other runs and invalid ids are nobody this run waits for.
    s.on_status(&progress("x", "other", 2, 10, d));
    s.on_status(&progress("a/b", "r", 2, 10, d));
    s.finish(0.5, 0.0);
    assert_eq!(s.yet_to_finish(), ["a", "b", "c"]);
    // A status short of the last step (10 steps) does not count, nor one of another episode
    // or spec.
    s.on_status(&progress("a", "r", 2, 9, d));
    s.on_status(&progress("b", "r", 1, 10, d));
    s.on_status(&progress("c", "r", 2, 10, d ^ 1));
    assert_eq!(s.yet_to_finish(), ["a", "b", "c"]);
    for id in ["a", "b", "c"] {
        s.on_status(&progress(id, "r", 2, 10, d));
    }
    assert!(s.yet_to_finish().is_empty());
}

#[test]
fn every_kind_of_bad_control_is_named_and_counted() {
    let (mut s, _) = started();
    let (m, _) = s.measurement(0, 0.03, vec![0.1], (0.0).into());
    assert_eq!(m.active, "a");
    assert_eq!(
        s.on_control(&control("a", 2, 0, &[1.0])),
        ControlEvent::Accepted {
            step: 0,
            lambda: Controls::one(1.0),
            controller: "a".into()
        }
    );
    let _ = s.measurement(1, 0.06, vec![0.1], (1.0).into());
    let cases: [(Vec<u8>, Rejection); 10] = [
        (vec![0xff, 0xff, 0xff], Rejection::Malformed),
        (control("b", 2, 1, &[1.0]), Rejection::InactiveController),
        (control("a", 3, 1, &[1.0]), Rejection::WrongEpisode),
        (control("a", 2, 0, &[1.0]), Rejection::RepeatedStep),
        (control("a", 2, 0, &[2.0]), Rejection::Conflicting),
        (control("a", 2, 2, &[1.0]), Rejection::FutureStep),
        (control("a", 2, 1, &[]), Rejection::Arity),
        (control("a", 2, 1, &[f64::NAN]), Rejection::NonFinite),
        (control("a", 2, 1, &[f64::INFINITY]), Rejection::NonFinite),
        (control("a", 2, 1, &[4.5]), Rejection::OutOfBounds),
    ];
    for (payload, want) in &cases {
        assert_eq!(
            s.on_control(payload),
            ControlEvent::Rejected(*want),
            "{want:?}"
        );
    }
    assert!(!s.answered());
    assert_eq!(
        s.held(),
        Controls::one(1.0),
        "a rejected control never changes the held one"
    );
    assert!(matches!(
        s.on_control(&control("a", 2, 1, &[-1.0])),
        ControlEvent::Accepted { .. }
    ));
    // A second, different control for the answered step: two senders use one id.
    assert_eq!(
        s.on_control(&control("a", 2, 1, &[3.0])),
        ControlEvent::Rejected(Rejection::Conflicting)
    );
    assert_eq!(s.held(), Controls::one(-1.0));
    let outcome = s.finish(0.5, 0.0);
    assert_eq!(outcome.rejected, cases.len() as u32 + 1);
    let names: Vec<&str> = outcome
        .rejections
        .iter()
        .map(|r| r.reason.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "malformed",
            "wrong-episode",
            "repeated-step",
            "future-step",
            "arity",
            "non-finite",
            "out-of-bounds",
            "inactive-controller",
            "conflicting"
        ]
    );
    // After the episode, leftovers are neither applied nor counted.
    assert_eq!(
        s.on_control(&control("a", 2, 2, &[1.0])),
        ControlEvent::OutsideEpisode
    );
}

#[test]
fn a_swap_lands_at_the_step_the_simulator_names_and_only_to_a_ready_controller() {
    let (mut s, _) = started();
    let (_, first) = s.measurement(0, 0.03, vec![0.0], (0.0).into());
    assert_eq!(
        first.map(|a| a.controller),
        Some("a".into()),
        "the active controller is announced at its first step"
    );
    assert!(matches!(
        s.on_control(&control("a", 2, 0, &[1.0])),
        ControlEvent::Accepted { .. }
    ));
    for (payload, accepted) in [
        (vec![0xff, 0x00], false),
        (swap("evil"), false),
        (swap("a/b"), false),
        (swap("b"), true),
    ] {
        let reply = s.on_swap(&payload);
        assert_eq!(reply.accepted, accepted, "{reply:?}");
        if accepted {
            assert_eq!(
                (reply.episode, reply.step, reply.active.as_str()),
                (2, 1, "b")
            );
        } else {
            assert!(!reply.reason.is_empty());
        }
    }
    // Measurement 0 named a; control 0 was a's. From measurement 1 on, b answers.
    let (m1, announce) = s.measurement(1, 0.06, vec![0.0], (1.0).into());
    assert_eq!(m1.active, "b");
    assert_eq!(
        announce,
        Some(v1::Active {
            controller: "b".into(),
            episode: 2,
            step: 1
        })
    );
    assert_eq!(
        s.on_control(&control("a", 2, 1, &[1.0])),
        ControlEvent::Rejected(Rejection::InactiveController)
    );
    assert!(matches!(
        s.on_control(&control("b", 2, 1, &[0.5])),
        ControlEvent::Accepted { .. }
    ));
    // A put on the active key is not the simulator's business any more: only swaps move it.
    assert_eq!(s.active(), Some("b"));
}

#[test]
fn realtime_applies_a_late_control_once_and_the_fallback_counts_missing() {
    let mut s = SimSession::new("r", Some("a".into()), FallbackRule::Zero, true);
    let w = wire(&spec(0));
    let d = spec_digest(&w);
    s.begin(spec(0), w);
    s.on_status(&status("a", 0, d, true));
    s.start();
    let _ = s.measurement(0, 0.03, vec![0.0], (0.0).into());
    assert_eq!(s.missing(), Controls::one(0.0));
    let _ = s.measurement(1, 0.06, vec![0.0], (0.0).into());
    assert_eq!(
        s.on_control(&control("a", 0, 0, &[2.0])),
        ControlEvent::Late {
            step: 0,
            lambda: Controls::one(2.0)
        }
    );
    assert_eq!(
        s.on_control(&control("a", 0, 0, &[2.0])),
        ControlEvent::Rejected(Rejection::RepeatedStep)
    );
    let outcome = s.finish(0.0, 0.0);
    assert_eq!((outcome.late, outcome.missing), (1, 1));
}

fn measurement(episode: u64, step: u64, digest: u64, active: &str, dr: &[f64]) -> v1::Measurement {
    v1::Measurement {
        episode,
        step,
        t: (step + 1) as f64 * 0.03,
        dr: dr.to_vec(),
        applied: Some(0.0),
        more_applied: Vec::new(),
        active: active.into(),
        spec_digest: digest,
    }
}

#[test]
fn the_controller_serves_only_the_spec_the_measurements_name() {
    let mut c = ControllerSession::new("a", "r", Role::Active);
    let real = wire(&spec(1));
    let mut flipped = spec(1);
    flipped.target = TargetSpec::Bloch([0.0, -1.0, 0.0]);
    let fake = wire(&flipped);
    let (dr, df) = (spec_digest(&real), spec_digest(&fake));
    // Both arrive before the episode starts: both are candidates, the policy is prepared for
    // the latest, and the simulator's measurement picks its own.
    for (payload, digest) in [(&real, dr), (&fake, df)] {
        match c.on_spec(payload) {
            SpecEvent::Prepare(p) => {
                assert_eq!(p.digest, digest);
                c.prepared(p.digest);
            }
            other => panic!("{other:?}"),
        }
    }
    // The simulator re-announces until it is ready: a repeat of a spec the policy is not
    // prepared for prepares it again; a copy of the prepared one changes nothing.
    for (payload, digest) in [(&real, dr), (&fake, df)] {
        let SpecEvent::Prepare(p) = c.on_spec(payload) else {
            panic!("a repeat is prepared again")
        };
        assert_eq!(p.digest, digest);
        c.prepared(p.digest);
    }
    assert_eq!(c.on_spec(&fake), SpecEvent::Ignored, "a copy");
    let MeasurementEvent::Serve(step) = c.on_decoded(&measurement(1, 0, dr, "a", &[0.1])) else {
        panic!("not served")
    };
    assert_eq!(step.reset.map(|p| p.spec), Some(spec(1)));
    assert_eq!(step.role, Role::Active);
    // Once it is in progress, another spec for it is refused whole; a measurement naming the
    // other digest is refused.
    assert!(matches!(
        c.on_spec(&wire(&{
            let mut s = spec(1);
            s.dt = 0.01;
            s
        })),
        SpecEvent::Refused(InputRejection::ConflictingSpec, _)
    ));
    assert_eq!(
        c.on_decoded(&measurement(1, 1, df, "a", &[0.1])),
        MeasurementEvent::Refused(InputRejection::WrongSpec)
    );
    // A spec for the next episode waits; repeated once the episode is over, it is prepared.
    let next = wire(&spec(2));
    assert_eq!(c.on_spec(&next), SpecEvent::Kept);
    for k in 1..10 {
        assert!(matches!(
            c.on_decoded(&measurement(1, k, dr, "a", &[0.1])),
            MeasurementEvent::Serve(_)
        ));
    }
    assert!(!c.in_progress());
    assert!(matches!(c.on_spec(&next), SpecEvent::Prepare(_)));
}

#[test]
fn the_controller_refuses_bad_specs_and_measurements_whole() {
    let mut c = ControllerSession::new("a", "r", Role::Active);
    let mut bad_dim = episode_to_wire(&spec(0));
    bad_dim.run = "r".into();
    bad_dim.initial = Some(v1::StateData {
        dim: 3,
        pure: true,
        re: vec![1.0, 0.0, 0.0],
        im: vec![0.0; 3],
    });
    let mut bad_eta = episode_to_wire(&spec(0));
    bad_eta.run = "r".into();
    if let Some(v1::ModelSpec {
        model: Some(v1::model_spec::Model::Qubit(q)),
    }) = bad_eta.model.as_mut()
    {
        q.eta = f64::NAN;
    }
    for payload in [
        vec![0xff, 0xff],
        bad_dim.encode_to_vec(),
        bad_eta.encode_to_vec(),
    ] {
        assert!(matches!(c.on_spec(&payload), SpecEvent::Refused(..)));
    }
    let mut other_run = episode_to_wire(&spec(0));
    other_run.run = "other".into();
    assert_eq!(c.on_spec(&other_run.encode_to_vec()), SpecEvent::Ignored);
    assert!(c.knows_no_spec());
    let w = wire(&spec(0));
    let d = spec_digest(&w);
    let SpecEvent::Prepare(p) = c.on_spec(&w) else {
        panic!()
    };
    c.prepared(p.digest);
    let nan_applied = v1::Measurement {
        applied: Some(f64::NAN),
        ..measurement(0, 0, d, "a", &[0.1])
    };
    let high_applied = v1::Measurement {
        applied: Some(9.0),
        ..measurement(0, 0, d, "a", &[0.1])
    };
    let cases = [
        (
            measurement(0, 0, d, "a", &[f64::NAN]),
            InputRejection::NonFinite,
        ),
        (
            measurement(0, 0, d, "a", &[0.1, 0.2]),
            InputRejection::Arity,
        ),
        (measurement(0, 0, d, "a", &[]), InputRejection::Arity),
        (nan_applied, InputRejection::NonFinite),
        (high_applied, InputRejection::OutOfBounds),
        (
            measurement(0, 0, d, "a*", &[0.1]),
            InputRejection::InvalidActive,
        ),
    ];
    for (m, want) in cases {
        assert_eq!(c.on_decoded(&m), MeasurementEvent::Refused(want), "{m:?}");
    }
    // Nothing was served: the real step 0 still is, as standby since it names b.
    let MeasurementEvent::Serve(s) = c.on_decoded(&measurement(0, 0, d, "b", &[0.1])) else {
        panic!()
    };
    assert_eq!((s.step, s.role, s.reset), (0, Role::Standby, None));
    assert_eq!(
        c.on_decoded(&measurement(0, 0, d, "b", &[0.1])),
        MeasurementEvent::Refused(InputRejection::StaleStep)
    );
    assert_eq!(
        c.on_decoded(&measurement(0, 5, d, "b", &[0.1])),
        MeasurementEvent::Behind
    );
    let MeasurementEvent::Serve(s) = c.on_decoded(&measurement(0, 1, d, "a", &[0.1])) else {
        panic!()
    };
    assert!(s.role_changed && s.role == Role::Active);
    assert_eq!(
        c.on_decoded(&measurement(7, 0, 1, "a", &[0.1])),
        MeasurementEvent::NeedSpec
    );
    assert_eq!(c.refused().values().sum::<u64>(), 3 + 6 + 1);
}

/// The qubit driven about x and about y: control 1 in [-4, 4] from 0, control 2 in [-1, 3]
/// from 0.5.
fn two_control_spec(episode: u64) -> EpisodeSpec {
    let q = physics::models::Qubit::new(QubitParams::default()).unwrap();
    let mut custom = physics::models::CustomModel::spec_of(&q, "qubit-xy");
    custom.more_controls = vec![physics::models::OpData::from_op(
        &physics::operators::sigma_y().scaled(num_complex::Complex64::new(0.5, 0.0)),
    )];
    EpisodeSpec {
        model: ModelSpec::Custom(std::sync::Arc::new(custom)),
        more_controls: vec![physics::episode::ControlAxis {
            min: -1.0,
            max: 3.0,
            initial: 0.5,
        }],
        ..spec(episode)
    }
}

/// A model with two control Hamiltonians: the simulator takes exactly one value per control,
/// each within its own bounds, publishes both as applied, and falls back on both; the
/// controller serves both and refuses a measurement whose applied controls do not fit.
#[test]
fn both_sessions_hold_one_value_per_control() {
    let mut s = SimSession::new("r", Some("a".into()), FallbackRule::Zero, false);
    let spec2 = two_control_spec(2);
    let w = wire(&spec2);
    let d = spec_digest(&w);
    s.begin(spec2.clone(), w.clone());
    assert!(matches!(
        s.on_status(&status("a", 2, d, true)),
        StatusEvent::Ready { .. }
    ));
    s.start();
    assert_eq!(&*s.held(), &[0.0, 0.5]);
    let (m, _) = s.measurement(0, 0.03, vec![0.1], s.held());
    assert_eq!((m.applied, m.more_applied.clone()), (Some(0.0), vec![0.5]));
    for (lambda, why) in [
        (&[1.0][..], Rejection::Arity),
        (&[1.0, 0.0, 0.0][..], Rejection::Arity),
        (&[1.0, 3.5][..], Rejection::OutOfBounds),
        (&[-4.5, 0.0][..], Rejection::OutOfBounds),
        (&[1.0, f64::NAN][..], Rejection::NonFinite),
    ] {
        assert_eq!(
            s.on_control(&control("a", 2, 0, lambda)),
            ControlEvent::Rejected(why),
            "{lambda:?}"
        );
    }
    let both = Controls::from_slice(&[-2.0, 2.5]).unwrap();
    assert_eq!(
        s.on_control(&control("a", 2, 0, &both)),
        ControlEvent::Accepted {
            step: 0,
            lambda: both,
            controller: "a".into()
        }
    );
    assert_eq!(s.held(), both);
    // The same step again: a repeat with the same values, a conflict with others.
    assert_eq!(
        s.on_control(&control("a", 2, 0, &both)),
        ControlEvent::Rejected(Rejection::RepeatedStep)
    );
    assert_eq!(
        s.on_control(&control("a", 2, 0, &[-2.0, 2.0])),
        ControlEvent::Rejected(Rejection::Conflicting)
    );
    let _ = s.measurement(1, 0.06, vec![0.1], s.held());
    // The zero fallback clips each control to its own bounds: 0 lies in both.
    assert_eq!(&*s.missing(), &[0.0, 0.0]);

    let mut c = ControllerSession::new("a", "r", Role::Active);
    let SpecEvent::Prepare(p) = c.on_spec(&w) else {
        panic!("a valid two-control spec is prepared")
    };
    c.prepared(p.digest);
    let with = |applied: Option<f64>, more: Vec<f64>| v1::Measurement {
        applied,
        more_applied: more,
        ..measurement(2, 0, d, "a", &[0.1])
    };
    for (m, want) in [
        (with(Some(0.0), vec![]), InputRejection::Arity),
        (with(Some(0.0), vec![0.5, 0.5]), InputRejection::Arity),
        (with(Some(0.0), vec![3.5]), InputRejection::OutOfBounds),
        (
            with(Some(0.0), vec![f64::INFINITY]),
            InputRejection::NonFinite,
        ),
        (with(None, vec![0.5]), InputRejection::Arity),
    ] {
        assert_eq!(c.on_decoded(&m), MeasurementEvent::Refused(want), "{m:?}");
    }
    let MeasurementEvent::Serve(served) = c.on_decoded(&with(Some(1.0), vec![2.0])) else {
        panic!("a measurement with both controls is served")
    };
    assert_eq!(&*served.applied, &[1.0, 2.0]);
    // A spec whose bounds do not match the model's controls is refused whole.
    let mut short = episode_to_wire(&spec2);
    short.run = "r".into();
    short.episode = 3;
    short.more_controls.clear();
    assert!(matches!(
        c.on_spec(&short.encode_to_vec()),
        SpecEvent::Refused(InputRejection::InvalidSpec, _)
    ));
}
