//! The Ising chain over real Zenoh sessions on 127.0.0.1: the simulator's outcome carries the
//! final energy `<H(lambda_T)>`, and the sweep and the decision transformer serve it as they
//! run in process.

use controller_node::node::{ControllerConfig, serve as serve_controller};
use learning::DecisionTransformerPolicy;
use learning::refine::{IsingTask, RefineConfig, refine, save_refined};
use messages::keys::RunKeys;
use nalgebra::DMatrix;
use num_complex::Complex64;
use physics::models::IsingParams;
use physics::operators::{on_site, sigma_x, sigma_z};
use physics::{EpisodeSpec, ModelSpec, Simulator, State};
use policies::Policy;
use policies::Sweep;
use policies::episode::run_episode;
use qloop::args::{EpisodeArgs, ModelArgs, TrajectoryArgs};
use sim_node::{ClockMode, EpisodeReport, SimConfig, serve as serve_sim};
use std::time::Duration;
use transport::{ZenohOptions, free_loopback_port, loopback_endpoint};

type C = Complex64;

fn specs(n: usize, steps: usize, episodes: u64) -> Vec<EpisodeSpec> {
    EpisodeArgs {
        trajectory: TrajectoryArgs {
            model: ModelArgs::ising(n, None),
            seed: Some(11),
            steps: Some(steps),
            ..Default::default()
        },
        episodes: Some(episodes),
        ..Default::default()
    }
    .specs(episodes)
    .unwrap()
}

fn serve(run: &str, policy: Box<dyn Policy>, specs: &[EpisodeSpec]) -> Vec<EpisodeReport> {
    let endpoint = loopback_endpoint(free_loopback_port().expect("free port"));
    let sim_session = ZenohOptions::listening(&endpoint).open().unwrap();
    let ctrl_session = ZenohOptions::connecting(&endpoint).open().unwrap();
    let keys = RunKeys::new("qloop", run).unwrap();
    let id = policy.name().to_string();
    let ccfg = ControllerConfig {
        keys: keys.clone(),
        id: id.clone(),
        episodes: Some(specs.len() as u64),
        idle: Some(Duration::from_secs(20)),
        ..ControllerConfig::default()
    };
    let controller =
        std::thread::spawn(move || serve_controller(&ctrl_session, &ccfg, policy, None));
    let scfg = SimConfig {
        keys,
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(5),
        },
        start_timeout: Duration::from_secs(10),
        controller: Some(id),
        ..SimConfig::default()
    };
    let reports = serve_sim(&sim_session, &scfg, specs, None).unwrap();
    controller.join().unwrap().unwrap();
    reports
}

/// `<psi|H(lambda)|psi>` with `H` built here from Kronecker products.
fn dense_energy(p: &IsingParams, lambda: f64, state: &State) -> f64 {
    let State::Pure(psi) = state else {
        panic!("the sse scheme keeps a state vector")
    };
    let n = p.n;
    let dim = 1 << n;
    let mut h = DMatrix::<C>::zeros(dim, dim);
    for i in 0..n {
        h += on_site(&sigma_z(), i, n).to_dense() * C::from(lambda);
        h += on_site(&sigma_x(), i, n).to_dense() * C::from(p.h);
        if i + 1 < n {
            h += on_site(&sigma_x(), i, n).to_dense()
                * on_site(&sigma_x(), i + 1, n).to_dense()
                * C::from(p.g);
        }
    }
    (psi.adjoint() * h * psi)[(0, 0)].re
}

#[test]
fn the_outcome_energy_is_the_final_energy_of_h_lambda_t() {
    let specs = specs(3, 200, 2);
    let ModelSpec::Ising(p) = &specs[0].model else {
        unreachable!()
    };
    assert_eq!(specs[0].initial_control, p.lambda_0);
    assert!(specs[0].in_bounds(p.lambda_t));
    let reports = serve("t-ising-outcome", Box::new(Sweep::new()), &specs);
    for (spec, report) in specs.iter().zip(&reports) {
        // The true final state re-simulated from the spec and the sweep's controls.
        let mut sim = Simulator::new(spec.clone()).unwrap();
        let mut policy = Sweep::new();
        policy.reset(spec).unwrap();
        let mut lambda = spec.initial_control;
        for k in 0..spec.steps {
            let dr = sim.advance(lambda).unwrap().unwrap().to_vec();
            lambda = policy
                .act(&policies::Observation {
                    step: k as u64,
                    dr: &dr,
                    applied: lambda.into(),
                })
                .unwrap();
        }
        let e = dense_energy(p, p.lambda_t, sim.state());
        assert!(
            (report.outcome.final_energy - e).abs() < 1e-9 * e.abs(),
            "outcome {} vs tr[H(lambda_T) rho_T] {e}",
            report.outcome.final_energy
        );
        assert_eq!(report.outcome.missing, 0);
        assert_eq!(report.outcome.rejected, 0);
    }
}

#[test]
fn the_decision_transformer_serves_the_chain_as_in_process() {
    let dir = std::env::temp_dir().join(format!("qloop-dt-{}", std::process::id()));
    let cfg = RefineConfig {
        task: IsingTask {
            steps: 200,
            ..IsingTask::tiny(3)
        },
        model: learning::DtConfig::tiny(),
        pretrain: 16,
        iterations: 1,
        rollouts: 8,
        mutants: 8,
        buffer: 16,
        pretrain_steps: 20,
        finetune_steps: 5,
        batch: 8,
        ..RefineConfig::default()
    };
    save_refined(&dir, &refine(&cfg, &|_| {}).unwrap()).unwrap();
    let loaded = learning::policy_by_name("decision-transformer", dir.to_str()).unwrap();
    let specs = specs(3, 200, 2);
    let reports = serve("t-ising-dt", loaded, &specs);
    for (spec, report) in specs.iter().zip(&reports) {
        let mut p = DecisionTransformerPolicy::load(&dir).unwrap();
        let run = run_episode(spec, &mut p).unwrap();
        assert_eq!(
            report.dr, run.dr,
            "episode {}: records differ",
            spec.episode
        );
        assert_eq!(
            report.outcome.final_energy.to_bits(),
            run.final_energy().to_bits()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
