//! A value function on the Bloch ball: values at the nodes of a uniform `n^3` grid over the
//! cube `[-1, 1]^3`, read between nodes by trilinear interpolation. Nodes outside the ball hold
//! the value of their projection onto the sphere, so interpolation near the surface reads a
//! smooth continuation.

/// Nodes up to this many grid spacings outside the ball keep their own position (the Bellman
/// update is an analytic formula in the Bloch vector, so it extends smoothly past the
/// surface); farther ones are projected onto that shell.
const SHELL: f64 = 2.0;

/// The grid (its size and spacing; the values live in slices of [`BlochGrid::len`] numbers).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlochGrid {
    n: usize,
    h: f64,
}

impl BlochGrid {
    /// `n` points per axis, `n >= 2`.
    pub fn new(n: usize) -> Self {
        let n = n.max(2);
        Self {
            n,
            h: 2.0 / (n - 1) as f64,
        }
    }

    /// Points per axis.
    pub fn points(&self) -> usize {
        self.n
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n * self.n * self.n
    }

    /// Always false (a grid has at least 8 nodes).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The Bloch vector a node stands for: its position, projected onto the ball.
    pub fn node(&self, index: usize) -> [f64; 3] {
        let n = self.n;
        let (ix, iy, iz) = (index / (n * n), (index / n) % n, index % n);
        let r = [ix, iy, iz].map(|i| -1.0 + i as f64 * self.h);
        let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        let shell = 1.0 + SHELL * self.h;
        if len > shell {
            r.map(|c| c * shell / len)
        } else {
            r
        }
    }

    /// The value at `r` interpolated from `values` (points outside the cube are clamped
    /// onto it).
    #[inline]
    pub fn interpolate(&self, values: &[f64], r: [f64; 3]) -> f64 {
        let n = self.n;
        let last = (n - 1) as f64;
        let cell = |c: f64| {
            let t = ((c + 1.0) / self.h).clamp(0.0, last);
            let i = (t as usize).min(n - 2);
            (i, t - i as f64)
        };
        let ((ix, fx), (iy, fy), (iz, fz)) = (cell(r[0]), cell(r[1]), cell(r[2]));
        let at = |x: usize, y: usize, z: usize| values[(x * n + y) * n + z];
        let lerp = |a: f64, b: f64, f: f64| a + (b - a) * f;
        let plane = |x: usize| {
            lerp(
                lerp(at(x, iy, iz), at(x, iy, iz + 1), fz),
                lerp(at(x, iy + 1, iz), at(x, iy + 1, iz + 1), fz),
                fy,
            )
        };
        lerp(plane(ix), plane(ix + 1), fx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_is_exact_for_affine_functions_and_nodes_are_in_the_ball() {
        let g = BlochGrid::new(7);
        let f = |r: [f64; 3]| 0.3 + 0.5 * r[0] - 0.2 * r[1] + 0.7 * r[2];
        // Values of an affine function at the raw (unprojected) node positions.
        let n = g.points();
        let values: Vec<f64> = (0..g.len())
            .map(|i| {
                let (ix, iy, iz) = (i / (n * n), (i / n) % n, i % n);
                f([ix, iy, iz].map(|k| -1.0 + k as f64 * 2.0 / (n - 1) as f64))
            })
            .collect();
        for r in [
            [0.1, -0.35, 0.62],
            [0.0, 0.0, 0.0],
            [-0.99, 0.99, 0.01],
            [1.0, 1.0, -1.0],
        ] {
            assert!((g.interpolate(&values, r) - f(r)).abs() < 1e-12, "{r:?}");
        }
        // Clamped outside the cube.
        assert!((g.interpolate(&values, [2.0, 0.0, 0.0]) - f([1.0, 0.0, 0.0])).abs() < 1e-12);
        for i in 0..g.len() {
            let r = g.node(i);
            let len = r.iter().map(|c| c * c).sum::<f64>().sqrt();
            assert!(len <= 1.0 + SHELL * 2.0 / 6.0 + 1e-12, "{r:?}");
        }
    }
}
