//! The greedy rule on blocks of [`LANES`] qubit trajectories ([`GreedyLanes`]): the closed form
//! of the module above, lane by lane, on the lanes' density matrices.
//!
//! Where the filter's model, scheme, step and initial state are the simulator's (a teacher
//! dataset), the filter's state is the true state bit for bit (the same kernel, the same
//! record, the same held control), so a batched episode applies the rule to the simulated
//! lanes themselves; `learning`'s batched dataset test checks that this gives the
//! one-trajectory dataset bit for bit.
//!
//! # Without the arctangent where the answer is a bound
//!
//! The rule's phase `phi* = atan2(B, A)` matters only when it lies in the feasible arc
//! `[lo, hi] = omega [theta_min, theta_max]`; outside it the answer is the bound nearer to
//! `phi*` on the circle. With an arc shorter than half a turn, which side `(A, B)` lies on is
//! the sign of its cross product with the bounds' directions (inside: left of `lo` and right
//! of `hi`), and which bound is nearer is the side of the arc's bisector. Where every sign is
//! clear by [`MARGIN`] (relative to `|A| + |B|`: about 1e-9 rad, against the 1e-15 rad to which
//! `atan2` and the scalar rule's comparisons are exact) the bound is returned without `atan2`;
//! otherwise `phi*` is computed, and where it lies in an arc within `(-pi, pi)` it is itself
//! the answer (the scalar rule's only feasible candidate); only what is left runs the scalar
//! rule's search. Either way the control is the scalar rule's, bit for bit (tested below on
//! random and on adversarial vectors).

use super::{BlochRotation, GreedyConfig};
use crate::Result;
use crate::common::{Bounds, target_projector};
use physics::{EpisodeSpec, LANES, QubitLanes};

/// The relative margin of the sign tests (see the module documentation).
pub const MARGIN: f64 = 1e-9;

/// The greedy rule of one qubit setup (target, bounds, step) for [`LANES`] trajectories.
#[derive(Clone, Debug)]
pub struct GreedyLanes {
    rotation: BlochRotation,
    bounds: Bounds,
    arc: Option<Arc>,
    name: String,
}

/// The feasible arc of phases, with the directions of its ends and of its bisector.
#[derive(Clone, Copy, Debug)]
struct Arc {
    lo: f64,
    hi: f64,
    /// Whether the arc lies within `(-pi, pi)`, the range of `atan2`: a `phi*` inside it is
    /// then the rule's only feasible phase.
    centred: bool,
    lo_dir: [f64; 2],
    hi_dir: [f64; 2],
    mid_dir: [f64; 2],
}

impl Arc {
    /// The arc `[lo, hi]`, where it is shorter than half a turn (else `None`: the scalar rule).
    fn new(lo: f64, hi: f64) -> Option<Self> {
        let len = hi - lo;
        if !(len > 0.0 && len < std::f64::consts::PI) {
            return None;
        }
        let dir = |p: f64| [p.cos(), p.sin()];
        let pi = std::f64::consts::PI;
        Some(Self {
            lo,
            hi,
            centred: lo > -pi && hi < pi,
            lo_dir: dir(lo),
            hi_dir: dir(hi),
            mid_dir: dir(0.5 * (lo + hi)),
        })
    }

    /// The bound the scalar rule returns for `(a, b)` when the signs are clear: `(a, b)`
    /// outside the arc and away from the bisector's antipode; `None` otherwise.
    #[inline]
    fn bound(&self, a: f64, b: f64) -> Option<f64> {
        let norm = a.abs() + b.abs();
        if !(norm > 1e-150 && norm < 1e150) {
            return None;
        }
        let m = MARGIN * norm;
        // The cross product d x (a, b): positive where (a, b) lies counter-clockwise of d.
        let side = |d: [f64; 2]| d[0] * b - d[1] * a;
        let outside = side(self.lo_dir) < -m || side(self.hi_dir) > m;
        if !outside {
            return None;
        }
        let mid = side(self.mid_dir);
        if mid < -m {
            Some(self.lo)
        } else if mid > m {
            Some(self.hi)
        } else {
            None
        }
    }
}

impl GreedyLanes {
    /// The rule of `config` for the episodes of `spec`, where the closed form serves them as
    /// the one-trajectory policy would: a qubit model, the spec's own detuning, a decision every
    /// interval (`None` otherwise: run the one-trajectory policy).
    pub fn of(config: &GreedyConfig, spec: &EpisodeSpec) -> Result<Option<Self>> {
        if config.force_numeric
            || config.assume_eps.is_some()
            || config.hold != 1
            || config.lookahead
        {
            return Ok(None);
        }
        // The lane rule knows no loop delay: its compensation is the one-trajectory policy's.
        if spec.delay_steps > 0 && config.compensate {
            return Ok(None);
        }
        // Nor a moving target, nor several controls (the one-trajectory policy refuses or
        // serves those).
        if spec.target_follows_drift || spec.controls() > 1 {
            return Ok(None);
        }
        spec.validate()?;
        let model = spec.model.build()?;
        if model.dim() != 2 {
            return Ok(None);
        }
        let name = "greedy".to_string();
        let p = target_projector(model.as_ref(), &spec.target, config.reduced, &name)?;
        let rotation = BlochRotation::new(&model.h_control().to_dense(), &p);
        let bounds = Bounds::of(spec);
        Ok(Some(Self::with(rotation, bounds, name)))
    }

    fn with(rotation: BlochRotation, bounds: Bounds, name: String) -> Self {
        let (tmin, tmax) = bounds.theta();
        let rate = rotation.rate();
        let arc = if rate > 0.0 {
            Arc::new(rate * tmin, rate * tmax)
        } else {
            None
        };
        Self {
            rotation,
            bounds,
            arc,
            name,
        }
    }

    /// The control of every lane of `s`, the filter states (as [`super::Greedy::act`]
    /// computes it from its filter's Bloch vector).
    pub fn act(&self, s: &QubitLanes, out: &mut [f64; LANES]) -> Result<()> {
        for (l, out) in out.iter_mut().enumerate() {
            // `qubit_bloch` of `[[r00, r01], [conj r01, r11]]`: 2 rho_10 = 2 conj(r01).
            let r = [2.0 * s.re01[l], 2.0 * -s.im01[l], s.r00[l] - s.r11[l]];
            *out = self.control(r)?;
        }
        Ok(())
    }

    /// The control for filter Bloch vector `r`.
    #[inline]
    fn control(&self, r: [f64; 3]) -> Result<f64> {
        let (tmin, tmax) = self.bounds.theta();
        let theta = match self.arc {
            Some(arc) => {
                let (a, b) = self.rotation.terms(r);
                let phi = match arc.bound(a, b) {
                    Some(phi) => phi,
                    None => {
                        let star = b.atan2(a);
                        // The scalar rule's unique feasible candidate `star + 0 TAU` is `star`
                        // itself, except for the sign of a zero.
                        if arc.centred && star != 0.0 && star >= arc.lo && star <= arc.hi {
                            star
                        } else {
                            super::best_phase(star, arc.lo, arc.hi)
                        }
                    }
                };
                (phi / self.rotation.rate()).clamp(tmin, tmax)
            }
            None => self.rotation.best_angle(r, tmin, tmax),
        };
        self.bounds.control(theta, &self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use physics::presets;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The scalar rule's control for `r`.
    fn scalar(g: &GreedyLanes, r: [f64; 3]) -> f64 {
        let (tmin, tmax) = g.bounds.theta();
        g.bounds
            .control(g.rotation.best_angle(r, tmin, tmax), "greedy")
            .unwrap()
    }

    fn rule(lambda_min: f64, lambda_max: f64, target: [f64; 3]) -> GreedyLanes {
        let spec = EpisodeSpec {
            lambda_min,
            lambda_max,
            initial_control: lambda_min.max(0.0),
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
            target: physics::TargetSpec::Bloch(target),
            ..presets::FIG2.spec()
        };
        GreedyLanes::of(&GreedyConfig::default(), &spec)
            .unwrap()
            .unwrap()
    }

    #[test]
    fn the_lane_rule_is_the_scalar_rule_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut bounds_taken = 0;
        for (lo, hi, target) in [
            (-4.0, 4.0, [0.0, 1.0, 0.0]),
            (-4.0, 4.0, [1.0, 0.0, 0.0]),
            (-1.0, 3.0, [0.0, 0.6, 0.8]),
            (0.5, 2.0, [0.0, 1.0, 0.0]),
            (-200.0, 200.0, [0.0, 1.0, 0.0]),
        ] {
            let g = rule(lo, hi, target);
            let arc = g.arc;
            let mut check = |r: [f64; 3]| {
                let got = g.control(r).unwrap();
                assert_eq!(got.to_bits(), scalar(&g, r).to_bits(), "{r:?} {lo} {hi}");
                if got == lo || got == hi {
                    bounds_taken += 1;
                }
            };
            for _ in 0..20_000 {
                let r: [f64; 3] = std::array::from_fn(|_| 2.0 * rng.random::<f64>() - 1.0);
                check(r);
            }
            // Vectors whose phase lies within a few ulp to 1e-6 rad of a bound, of the
            // bisector's antipode, and of the bisector, and the zero vector.
            if let Some(arc) = arc {
                let mid = 0.5 * (arc.lo + arc.hi);
                for p in [arc.lo, arc.hi, mid + std::f64::consts::PI, mid] {
                    for d in [0.0, 1e-15, -1e-15, 1e-12, -1e-12, 1e-9, -1e-9, 1e-6, -1e-6] {
                        for ulps in -8i64..=8 {
                            let t = f64::from_bits(((p + d).to_bits() as i64 + ulps) as u64);
                            check(point_with_phase(&g, t));
                        }
                    }
                }
            }
            for r in [
                [0.0, 0.0, 0.0],
                [0.0, 0.5, 0.0],
                [0.0, 0.5, -0.0],
                [0.5, 0.0, 0.0],
                [-0.0, 0.0, 0.5],
            ] {
                check(r);
            }
        }
        assert!(bounds_taken > 10_000, "the fast path was exercised");
    }

    /// A Bloch vector whose rule phase is `phase` to rounding: `(A, B)` is `(e1 . r, e2 . r)`
    /// with `e1 = n - (n . u) u` and `e2 = n x u`, orthogonal and of equal length.
    fn point_with_phase(g: &GreedyLanes, phase: f64) -> [f64; 3] {
        let (n, u) = (g.rotation.n, g.rotation.axis);
        let nu = crate::greedy::dot(n, u);
        let e1: [f64; 3] = std::array::from_fn(|i| n[i] - nu * u[i]);
        let e2 = crate::greedy::cross(n, u);
        let len2 = crate::greedy::dot(e1, e1);
        std::array::from_fn(|i| (phase.cos() * e1[i] + phase.sin() * e2[i]) / len2 * 0.9)
    }
}
