//! A policy's rule on blocks of [`LANES`] qubit trajectories ([`LaneRule`]), for callers that
//! step the lanes on the batched path and hold the true states: where the policy's filter
//! would be the true state bit for bit (its model, scheme, step and initial state are the
//! episode's), the rule applied to the simulated lanes gives each lane the control the policy
//! would answer alone (see [`crate::GreedyLanes`] and [`crate::PaqsLanes`]); a policy whose
//! answer is one fixed control (zero, constant) needs no state at all.

use crate::{GreedyLanes, Observation, PaqsLanes, Policy, Result};
use physics::{Controls, EpisodeSpec, LANES, QubitLanes};

/// The lane form of a filter-based policy ([`crate::Policy::lane_rule`]).
#[derive(Debug)]
pub enum LaneRule {
    /// The greedy rule, on the filter states after the newest record.
    Greedy(GreedyLanes),
    /// The PaQS rule, on the filter states before the newest record.
    Paqs(Box<PaqsLanes>),
    /// One control, whatever the state and record (zero, constant).
    Fixed(f64),
}

impl LaneRule {
    /// The one control `policy`, whose answer is fixed (zero, constant), gives on `spec`
    /// (reset on a copy), for an episode of one control; `None` for several.
    pub(crate) fn fixed<P: Policy + Clone>(policy: &P, spec: &EpisodeSpec) -> Result<Option<Self>> {
        if spec.controls() > 1 {
            return Ok(None);
        }
        let mut fixed = policy.clone();
        fixed.reset(spec)?;
        let answer = fixed.act_controls(&Observation {
            step: 0,
            dr: &[],
            applied: Controls::one(spec.initial_control),
        })?;
        Ok(Some(LaneRule::Fixed(answer.first())))
    }

    /// Whether [`LaneRule::act`] reads the states before the newest record (PaQS): a caller
    /// keeps a copy of the lanes before each step only then.
    pub fn reads_before(&self) -> bool {
        matches!(self, LaneRule::Paqs(_))
    }

    /// The control of every lane after a step: `before` and `after` are the lanes' filter
    /// states before and after the records `dr` of the interval, over which the controls
    /// `applied` were held (`before` is read only where [`LaneRule::reads_before`]).
    pub fn act(
        &self,
        before: &QubitLanes,
        after: &QubitLanes,
        applied: &[f64; LANES],
        dr: &[f64; LANES],
        out: &mut [f64; LANES],
    ) -> Result<()> {
        match self {
            LaneRule::Greedy(g) => g.act(after, out),
            LaneRule::Paqs(p) => p.act(before, applied, dr, out),
            LaneRule::Fixed(c) => {
                *out = [*c; LANES];
                Ok(())
            }
        }
    }
}
