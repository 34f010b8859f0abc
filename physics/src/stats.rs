//! The statistics every report uses, written once: nearest-rank percentiles and the mean with
//! its standard error.

/// The `p` quantile (`0 <= p <= 1`) of `sorted` (ascending) by nearest rank: the element at
/// index `round(p (n - 1))`; `None` when `sorted` is empty.
pub fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    let n = sorted.len();
    let last = n.checked_sub(1)?;
    sorted
        .get(((p * last as f64).round() as usize).min(last))
        .copied()
}

/// Mean and standard error of `xs` (unbiased sample variance; s.e. 0 for one value, both NaN
/// for none).
pub fn mean_sem(xs: impl IntoIterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = xs.into_iter().collect();
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_ranks() {
        let v: Vec<f64> = (0..101).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), Some(50.0));
        assert_eq!(percentile(&v, 0.99), Some(99.0));
        assert_eq!(percentile(&v, 1.0), Some(100.0));
        assert_eq!(percentile(&v, 0.0), Some(0.0));
        assert_eq!(percentile(&[3.0, 7.0], 0.5), Some(7.0));
        assert_eq!(percentile(&[], 0.5), None);
    }

    #[test]
    fn mean_and_standard_error_match_the_textbook_values() {
        // 1..=4: mean 2.5, sample variance 5/3, s.e. sqrt(5/12).
        let (m, s) = mean_sem([1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m, 2.5);
        assert!((s - (5.0f64 / 12.0).sqrt()).abs() < 1e-15);
        assert_eq!(mean_sem([7.0]), (7.0, 0.0));
        assert!(mean_sem([]).0.is_nan());
    }
}
