//! The control values of one interval: one per control Hamiltonian of the model
//! (`H = H_drift + sum_k lambda_k H_k`), at most [`MAX_CONTROLS`]. A small `Copy` value, so a
//! held control is as cheap to pass around as the single `f64` of a one-control model.

use std::ops::{Deref, DerefMut};

/// Most control Hamiltonians of a model (sx, sy and sz drives and one more).
pub const MAX_CONTROLS: usize = 4;

/// One value per control Hamiltonian, `1..=`[`MAX_CONTROLS`] of them.
#[derive(Clone, Copy)]
pub struct Controls {
    len: u8,
    values: [f64; MAX_CONTROLS],
}

impl Controls {
    /// The single control of a one-control model.
    pub fn one(lambda: f64) -> Self {
        let mut values = [0.0; MAX_CONTROLS];
        values[0] = lambda;
        Self { len: 1, values }
    }

    /// `n` copies of `lambda` (`n` clamped to `1..=MAX_CONTROLS`).
    pub fn splat(lambda: f64, n: usize) -> Self {
        Self {
            len: n.clamp(1, MAX_CONTROLS) as u8,
            values: [lambda; MAX_CONTROLS],
        }
    }

    /// The values of `v`, or `None` unless it holds `1..=MAX_CONTROLS` of them.
    pub fn from_slice(v: &[f64]) -> Option<Self> {
        if v.is_empty() || v.len() > MAX_CONTROLS {
            return None;
        }
        let mut values = [0.0; MAX_CONTROLS];
        values[..v.len()].copy_from_slice(v);
        Some(Self {
            len: v.len() as u8,
            values,
        })
    }

    /// `first` followed by `rest` (the wire's `applied` and `more_applied`, `lambda` and
    /// `more_lambda`), or `None` unless they are at most [`MAX_CONTROLS`].
    pub fn from_parts(first: f64, rest: &[f64]) -> Option<Self> {
        if rest.len() >= MAX_CONTROLS {
            return None;
        }
        let mut values = [0.0; MAX_CONTROLS];
        values[0] = first;
        values[1..=rest.len()].copy_from_slice(rest);
        Some(Self {
            len: 1 + rest.len() as u8,
            values,
        })
    }

    /// The first control (the only one of a one-control model).
    pub fn first(&self) -> f64 {
        self.values[0]
    }
}

impl PartialEq for Controls {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl From<f64> for Controls {
    fn from(lambda: f64) -> Self {
        Self::one(lambda)
    }
}

impl Deref for Controls {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        &self.values[..self.len as usize]
    }
}

impl DerefMut for Controls {
    fn deref_mut(&mut self) -> &mut [f64] {
        &mut self.values[..self.len as usize]
    }
}

impl std::fmt::Debug for Controls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match **self {
            [one] => write!(f, "{one:?}"),
            ref all => write!(f, "{all:?}"),
        }
    }
}

impl std::fmt::Display for Controls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (k, v) in self.iter().enumerate() {
            if k > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{v}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn controls_hold_what_they_were_given() {
        assert_eq!(&*Controls::one(0.5), &[0.5]);
        assert_eq!(&*Controls::from_slice(&[1.0, -2.0]).unwrap(), &[1.0, -2.0]);
        assert!(Controls::from_slice(&[]).is_none());
        assert!(Controls::from_slice(&[0.0; MAX_CONTROLS + 1]).is_none());
        assert_eq!(
            Controls::splat(3.0, 2),
            Controls::from_slice(&[3.0, 3.0]).unwrap()
        );
        assert_eq!(
            Controls::from_slice(&[1.0, 2.0]).unwrap().to_string(),
            "1, 2"
        );
        assert_eq!(
            Controls::from_parts(1.0, &[2.0, 3.0]),
            Controls::from_slice(&[1.0, 2.0, 3.0])
        );
        assert!(Controls::from_parts(1.0, &[0.0; MAX_CONTROLS]).is_none());
        assert_ne!(
            Controls::one(1.0),
            Controls::from_slice(&[1.0, 0.0]).unwrap()
        );
    }
}
