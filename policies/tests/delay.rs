//! The loop delay (docs/physics.md, "Loop delay"): holding a qubit at `+y` under a QND
//! measurement of `sz` (`eta = 1`, rate `k`), the compensated greedy rule loses
//! `1 - F = k (K + 1) dt / 2` to a delay of `K` intervals, to first order in `k tau`; the
//! uncompensated rule, which corrects the same error `K + 1` times, loses far more.

use physics::model_file::{ModelFile, overrides};
use physics::{EpisodeSpec, ModelSpec, Scheme, State, StateData, TargetSpec};
use policies::episode::run_episode;
use policies::registry::{PolicyConfig, build};
use std::sync::Arc;

const K_RATE: f64 = 1.0;
const DT: f64 = 0.002;
const STEPS: usize = 1500;
/// Steps left out before the steady state is measured (the loop settles within a few
/// delays).
const BURN_IN: usize = 300;

fn spec(delay_steps: usize, episode: u64) -> EpisodeSpec {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../systems/qubit-dispersive.toml");
    let file = ModelFile::read(
        &path,
        &overrides(&[
            ("omega", 0.0),
            ("delta", 0.0),
            ("eta", 1.0),
            ("k", K_RATE),
            ("gamma1", 0.0),
            ("gamma_phi", 0.0),
        ]),
    )
    .unwrap();
    EpisodeSpec {
        model: ModelSpec::Custom(Arc::new(file.spec)),
        scheme: Scheme::Rouchon,
        dt: DT,
        steps: STEPS,
        seed: 77,
        episode,
        initial: StateData::from_state(&State::from_bloch([0.0, 1.0, 0.0]).unwrap()),
        target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
        lambda_min: -300.0,
        lambda_max: 300.0,
        initial_control: 0.0,
        delay_steps,
        detector_bandwidth: 0.0,
        more_controls: Vec::new(),
        target_follows_drift: false,
    }
}

/// The steady-state infidelity of `policy` at delay `delay_steps`: its mean over the episodes
/// and its standard error (from the spread of the episodes' own means).
fn infidelity(policy: &str, delay_steps: usize, episodes: u64) -> (f64, f64) {
    let mut p = build(&policy.parse::<PolicyConfig>().unwrap());
    let per_episode: Vec<f64> = (0..episodes)
        .map(|e| {
            let run = run_episode(&spec(delay_steps, e), p.as_mut()).unwrap();
            let late = &run.fidelity[BURN_IN..];
            late.iter().map(|f| 1.0 - f).sum::<f64>() / late.len() as f64
        })
        .collect();
    let n = per_episode.len() as f64;
    let mean = per_episode.iter().sum::<f64>() / n;
    let var = per_episode.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

#[test]
fn delay_costs_fidelity_linearly_in_k_tau() {
    println!("K   law        greedy                uncompensated         paqs");
    for delay in [0usize, 1, 2, 4, 8] {
        let law = K_RATE * (delay as f64 + 1.0) * DT / 2.0;
        let (m, se) = infidelity("greedy", delay, 48);
        let (q, qse) = infidelity("paqs", delay, 16);
        let (u, use_) = if delay > 0 {
            infidelity("greedy=uncompensated", delay, 16)
        } else {
            (m, se)
        };
        println!(
            "{delay:<3} {law:.5}    {m:.5} ± {se:.5}    {u:.5} ± {use_:.5}    {q:.5} ± {qse:.5}"
        );
        assert!(
            (q - law).abs() <= 0.15 * law + 4.0 * qse,
            "K = {delay}: paqs 1 - F = {q} ± {qse}, the law gives {law}"
        );
        // First order in k tau: the higher orders grow with the delay (about 4% of the law at
        // K = 8, where k (tau + dt) = 0.018).
        assert!(
            (m - law).abs() <= 0.08 * law + 4.0 * se,
            "K = {delay}: 1 - F = {m} ± {se}, the law gives {law}"
        );
        if delay >= 1 {
            assert!(
                u > 3.0 * m,
                "K = {delay}: uncompensated {u} is not far above compensated {m}"
            );
        }
    }
}

#[test]
fn a_delayed_control_acts_on_the_interval_k_plus_one_plus_delay() {
    let s = spec(3, 0);
    let mut p = build(&"constant=1.5".parse::<PolicyConfig>().unwrap());
    let run = run_episode(
        &EpisodeSpec {
            steps: 10,
            ..s.clone()
        },
        p.as_mut(),
    )
    .unwrap();
    for k in 0..10 {
        let expected = if k <= 3 { 0.0 } else { 1.5 };
        assert_eq!(run.applied(&s, k), Some(expected), "interval {k}");
    }
}

/// Compensation predicts with dense matrices: refused, with the reason, above dimension 64,
/// where the uncompensated rule still serves.
#[test]
fn compensation_is_refused_on_large_models() {
    let chain = physics::models::IsingParams {
        n: 7,
        ..Default::default()
    };
    let model = ModelSpec::Ising(chain.clone()).build().unwrap();
    let ground = physics::spectrum::ground_state(model.as_ref(), chain.lambda_0)
        .unwrap()
        .ground_state;
    let spec = EpisodeSpec {
        model: ModelSpec::Ising(chain),
        scheme: Scheme::Sse,
        initial: StateData::from_state(&State::Pure(ground.clone())),
        target: TargetSpec::Pure {
            re: ground.iter().map(|z| z.re).collect(),
            im: ground.iter().map(|z| z.im).collect(),
        },
        steps: 10,
        ..spec(2, 0)
    };
    let mut g = build(&"greedy".parse::<PolicyConfig>().unwrap());
    let err = g.reset(&spec).unwrap_err().to_string();
    assert!(err.contains("up to dimension 64"), "{err}");
    let mut u = build(&"greedy=uncompensated".parse::<PolicyConfig>().unwrap());
    assert!(u.reset(&spec).is_ok());
}
