//! The seeded random source of one MBPO instance.
//!
//! Every random draw of the core (initial weights, exploration actions, policy noise, model
//! noise, batch indices, bootstrap) comes from one of these, never from libtorch's global
//! generator, which all instances in a process share: a CPU run is reproducible from its seed
//! even while other instances run in other threads.

use rand::rngs::StdRng;
use rand::{Rng as _, SeedableRng};
use tch::{Device, Tensor};

/// Seeded generator with the draws the core needs.
#[derive(Debug, Clone)]
pub struct Rng {
    inner: StdRng,
}

impl Rng {
    /// A generator seeded from `seed`.
    pub fn new(seed: u64) -> Self {
        Rng { inner: StdRng::seed_from_u64(seed) }
    }

    /// A fresh `u64` (to seed something else).
    pub fn next_u64(&mut self) -> u64 {
        self.inner.random()
    }

    /// Uniform integer in `[0, upper)`; `upper` must be positive.
    pub fn below(&mut self, upper: usize) -> usize {
        self.inner.random_range(0..upper)
    }

    /// `n` uniform floats in `[lo, hi)`.
    pub fn uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.inner.random_range(lo..hi)).collect()
    }

    /// `n` standard normal floats (Box–Muller in f64).
    pub fn normal(&mut self, n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n + 1);
        while out.len() < n {
            // u1 in (0, 1] keeps the log finite.
            let u1: f64 = 1.0 - self.inner.random::<f64>();
            let u2: f64 = self.inner.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
            out.push((r * c) as f32);
            out.push((r * s) as f32);
        }
        out.truncate(n);
        out
    }

    /// `n` normal floats with standard deviation `std`, redrawn until within two deviations
    /// (the truncated normal MBPO initialises its model weights with).
    pub fn truncated_normal(&mut self, n: usize, std: f32) -> Vec<f32> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            out.extend(self.normal(n - out.len()).into_iter().filter(|z| z.abs() <= 2.0).map(|z| z * std));
        }
        out
    }

    /// A standard normal tensor of `shape` on `device`.
    pub fn normal_tensor(&mut self, shape: &[i64], device: Device) -> Tensor {
        let n = shape.iter().product::<i64>().max(0) as usize;
        Tensor::from_slice(&self.normal(n)).view(shape).to_device(device)
    }

    /// `n` uniform indices in `[0, upper)` as an `i64` tensor on `device`.
    pub fn index_tensor(&mut self, n: usize, upper: usize, device: Device) -> Tensor {
        let idx: Vec<i64> = (0..n).map(|_| self.inner.random_range(0..upper) as i64).collect();
        Tensor::from_slice(&idx).to_device(device)
    }

    /// Shuffles `values` in place (Fisher–Yates).
    pub fn shuffle<T>(&mut self, values: &mut [T]) {
        for i in (1..values.len()).rev() {
            let j = self.inner.random_range(0..=i);
            values.swap(i, j);
        }
    }

    /// A random permutation of `0..n` as an `i64` tensor on `device`.
    pub fn permutation(&mut self, n: usize, device: Device) -> Tensor {
        let mut idx: Vec<i64> = (0..n as i64).collect();
        self.shuffle(&mut idx);
        Tensor::from_slice(&idx).to_device(device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_draws() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        assert_eq!(a.normal(5), b.normal(5));
        assert_eq!(a.below(100), b.below(100));
        assert_ne!(Rng::new(8).normal(5), Rng::new(7).normal(5));
    }

    #[test]
    fn normal_has_unit_moments() {
        let z = Rng::new(1).normal(200_001);
        let n = z.len() as f64;
        let mean = z.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = z.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.01, "mean {mean} var {var}");
        let t = Rng::new(2).truncated_normal(10_000, 0.5);
        assert!(t.iter().all(|v| v.abs() <= 1.0));
    }
}
