//! Tests of [`super`]: the recursion against brute force, and the policy against greedy and
//! against its own prediction.

use super::bellman::{Objective, bloch, density};
use super::*;
use crate::episode::{EnsembleSummary, Estimate, run_ensemble, run_episode};
use crate::{Greedy, GreedyConfig};
use physics::presets::FIG2;

/// Fig. 2's qubit over `steps` intervals.
fn fig2(steps: usize) -> EpisodeSpec {
    EpisodeSpec {
        steps,
        ..FIG2.spec()
    }
}

#[test]
fn the_recursion_on_a_grid_matches_brute_force_expectimax_on_a_short_horizon() {
    for objective in [Objective::Average, Objective::Final] {
        let config = OptimalConfig {
            objective,
            controls: 5,
            nodes: 3,
            ..OptimalConfig::default()
        };
        let problem = problem_of(&fig2(4), &config, "optimal").unwrap();
        let solution = problem.solve(41);
        for r in [
            [0.98, 0.0, 0.16],
            [0.0, 0.0, 1.0],
            [0.3, -0.4, 0.2],
            [-0.5, 0.5, -0.5],
        ] {
            let rho = density(r);
            let exact = problem.expectimax(&rho, 1);
            let grid = solution.grid.interpolate(solution.value(1), bloch(&rho));
            // Four rewards of at most 1: the grid's interpolation error stays below 0.5 %.
            assert!(
                (exact - grid).abs() < 0.005 * exact.abs().max(1.0),
                "{objective:?} at {r:?}: expectimax {exact}, grid {grid}"
            );
        }
    }
}

#[test]
fn action_values_match_brute_force_and_end_with_the_last_interval() {
    let config = OptimalConfig {
        controls: 5,
        nodes: 3,
        grid: 41,
        ..OptimalConfig::default()
    };
    let spec = fig2(4);
    let values = ActionValues::of(&spec, &config).unwrap();
    let problem = problem_of(&spec, &config, "optimal").unwrap();
    for r in [[0.98, 0.0, 0.16], [0.3, -0.4, 0.2]] {
        let rho = density(r);
        let mean = problem.kernel.record_mean(&rho) * problem.dt;
        let sd = (problem.dt / problem.eta).sqrt();
        for a in [-4.0, -1.0, 0.0, 2.0, 4.0] {
            // Decided at step 0 from rho_1, held over interval 1: E[V_2(rho_2)].
            let exact: f64 = problem
                .quadrature
                .iter()
                .map(|&(x, w)| w * problem.expectimax(&problem.step(&rho, a, mean + sd * x), 2))
                .sum();
            let table = values.value(r, 0, a).unwrap();
            assert!(
                (exact - table).abs() < 0.005 * exact.abs().max(1.0),
                "{r:?}, {a}: expectimax {exact}, table {table}"
            );
        }
        assert!(values.value(r, 2, 0.0).is_some());
        assert!(
            values.value(r, 3, 0.0).is_none(),
            "the last control holds over nothing"
        );
    }
}

/// `episodes` episodes of `spec` (episode `k` on noise stream `k`) under policies of `make`,
/// one thread.
fn ensemble(
    spec: &EpisodeSpec,
    episodes: u64,
    make: impl Fn() -> Box<dyn Policy> + Sync,
) -> EnsembleSummary {
    let spec_for = |k| EpisodeSpec {
        episode: k,
        ..spec.clone()
    };
    run_ensemble(spec_for, episodes, make, 1).unwrap()
}

#[test]
fn the_optimal_policy_beats_greedy_and_reaches_its_predicted_value() {
    let config = OptimalConfig {
        grid: 21,
        controls: 17,
        nodes: 5,
        online_controls: 65,
        ..OptimalConfig::default()
    };
    let spec = fig2(100);
    let predicted = predicted_value(&spec, &config).unwrap();
    let optimal = ensemble(&spec, 300, || Box::new(Optimal::new(config.clone())));
    let greedy = ensemble(&spec, 300, || {
        Box::new(Greedy::new(GreedyConfig::default()))
    });
    let Estimate { mean, sem } = optimal.average_fidelity();
    let Estimate {
        mean: gain,
        sem: gain_sem,
    } = optimal.paired(&greedy, |r| r.average).unwrap();
    // Greedy is myopic by about 0.03 in the time-averaged fidelity (paired, common noise).
    assert!(
        gain > 0.015 && gain > 5.0 * gain_sem,
        "optimal - greedy = {gain} +- {gain_sem}"
    );
    // The Monte Carlo value of the policy is the table's prediction, within the statistical
    // error and the interpolation error of a coarse grid (it converges from above: the value
    // is convex in the Bloch vector, so trilinear interpolation overestimates it).
    assert!(
        (mean - predicted).abs() < 4.0 * sem + 0.01,
        "Monte Carlo {mean} +- {sem}, predicted {predicted}"
    );
}

#[test]
fn the_final_objective_parks_and_rotates_instead_of_tracking() {
    let config = OptimalConfig {
        objective: Objective::Final,
        grid: 21,
        controls: 17,
        nodes: 5,
        online_controls: 65,
    };
    let spec = fig2(100);
    let optimal = ensemble(&spec, 200, || Box::new(Optimal::new(config.clone())));
    let park = ensemble(&spec, 200, || Box::new(crate::Park::new()));
    let Estimate {
        mean: o,
        sem: o_sem,
    } = optimal.final_fidelity();
    let p = park.final_fidelity().mean;
    // The optimum of the final fidelity is at least the open-loop schedule's (about 0.955).
    assert!(
        o > p - 3.0 * o_sem && o > 0.93,
        "optimal=final {o} +- {o_sem}, park {p}"
    );
    let predicted = predicted_value(&spec, &config).unwrap();
    assert!(
        (o - predicted).abs() < 4.0 * o_sem + 0.01,
        "{o} vs {predicted}"
    );
}

#[test]
fn one_policy_serving_other_setups_in_turn_acts_as_a_fresh_one_on_each() {
    let small = OptimalConfig {
        grid: 11,
        controls: 9,
        nodes: 3,
        online_controls: 17,
        ..OptimalConfig::default()
    };
    let fig4a = EpisodeSpec {
        steps: 20,
        ..physics::presets::FIG4A.spec()
    };
    let mut reused = Optimal::new(small.clone());
    for spec in [fig2(20), fig4a.clone(), fig2(20), fig4a] {
        let a = run_episode(&spec, &mut reused).unwrap().controls;
        let b = run_episode(&spec, &mut Optimal::new(small.clone()))
            .unwrap()
            .controls;
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b));
    }
}

#[test]
fn other_models_and_bad_sizes_are_refused() {
    let cavity = physics::presets::CAVITY.spec([0.0, 0.0, 1.0]).unwrap();
    let mut p = Optimal::new(OptimalConfig::default());
    assert!(matches!(
        p.reset(&cavity),
        Err(PolicyError::Unsupported { .. })
    ));
    let mut p = Optimal::new(OptimalConfig {
        grid: 2,
        ..OptimalConfig::default()
    });
    assert!(p.reset(&fig2(10)).is_err());
    let obs = Observation {
        step: 0,
        dr: &[0.0],
        applied: (0.0).into(),
    };
    assert!(matches!(p.act(&obs), Err(PolicyError::NotReset(_))));
    // A spec whose table would not fit is refused before anything is allocated.
    let mut p = Optimal::new(OptimalConfig::default());
    let long = EpisodeSpec {
        steps: 1_000_000,
        ..fig2(10)
    };
    match p.reset(&long) {
        Err(PolicyError::Unsupported { reason, .. }) => {
            assert!(
                reason.contains("GB") && reason.contains("fewer steps"),
                "{reason}"
            )
        }
        other => panic!("a 238 GB table was not refused: {:?}", other.err()),
    }
    assert_eq!(
        "optimal=final"
            .parse::<crate::PolicyConfig>()
            .unwrap()
            .to_string(),
        "optimal=final"
    );
    assert!("optimal=best".parse::<crate::PolicyConfig>().is_err());
}
