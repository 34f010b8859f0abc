//! A detector of finite bandwidth: the first-order low-pass filter a lab's amplifier chain puts
//! on the homodyne record, and its exact inverse for the controller's filter.
//!
//! Per interval and channel the published value is `y_k = a y_{k-1} + (1 - a) dr_k` with
//! `a = exp(-B dt)` and `y_{-1} = 0`: the record `dr` (in its own units) through a one-pole
//! filter of bandwidth `B` (an angular rate, in the model's units). As `B dt -> infinity`,
//! `y = dr`. The inverse `dr_k = (y_k - a y_{k-1}) / (1 - a)` recovers the record to rounding
//! (relative error about `1e-16 / (1 - a)`), so a filter that knows `B` (the spec says it) loses
//! nothing; one that does not reads a delayed, smoothed record.

/// The detector of one episode: its pole and each channel's last output.
#[derive(Clone, Debug, PartialEq)]
pub struct Detector {
    a: f64,
    last: Vec<f64>,
}

impl Detector {
    /// A detector of bandwidth `bandwidth > 0` sampled every `dt`, for `channels` channels.
    pub fn new(bandwidth: f64, dt: f64, channels: usize) -> Self {
        Self {
            a: (-bandwidth * dt).exp(),
            last: vec![0.0; channels],
        }
    }

    /// The detector of an episode's spec (`None` for an ideal detector, bandwidth 0).
    pub fn of(spec: &crate::EpisodeSpec, channels: usize) -> Option<Self> {
        (spec.detector_bandwidth > 0.0)
            .then(|| Self::new(spec.detector_bandwidth, spec.dt, channels))
    }

    /// The published values `y` of this interval's record `dr` (the simulator's side).
    pub fn output(&mut self, dr: &[f64], y: &mut [f64]) {
        for ((y, &d), last) in y.iter_mut().zip(dr).zip(&mut self.last) {
            *y = self.a * *last + (1.0 - self.a) * d;
            *last = *y;
        }
    }

    /// The record `dr` of this interval's published values `y` (the filter's side).
    pub fn recover(&mut self, y: &[f64], dr: &mut [f64]) {
        for ((d, &y), last) in dr.iter_mut().zip(y).zip(&mut self.last) {
            *d = (y - self.a * *last) / (1.0 - self.a);
            *last = y;
        }
    }

    /// Back to the start of an episode (no output yet).
    pub fn reset(&mut self) {
        self.last.iter_mut().for_each(|v| *v = 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inverse_recovers_the_record_and_a_step_relaxes_at_the_bandwidth() {
        let (b, dt) = (20.0, 0.01);
        let mut fwd = Detector::new(b, dt, 2);
        let mut inv = Detector::new(b, dt, 2);
        let (mut y, mut back) = ([0.0; 2], [0.0; 2]);
        let mut worst: f64 = 0.0;
        for k in 0..500 {
            let dr = [
                (0.37 * k as f64).sin() * 0.1,
                if k >= 100 { 1.0 } else { 0.0 },
            ];
            fwd.output(&dr, &mut y);
            inv.recover(&y, &mut back);
            worst = worst
                .max((back[0] - dr[0]).abs())
                .max((back[1] - dr[1]).abs());
            if k == 100 + 9 {
                // A unit step has relaxed to 1 - a^(n+1) after n + 1 intervals.
                let expect = 1.0 - (-b * dt * 10.0f64).exp();
                assert!((y[1] - expect).abs() < 1e-12, "{} vs {expect}", y[1]);
            }
        }
        assert!(worst < 1e-13, "recovered record off by {worst}");
    }
}
