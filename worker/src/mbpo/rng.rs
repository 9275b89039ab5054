//! The seeded random source of one MBPO instance.
//!
//! Every random draw of the core (initial weights, exploration actions, policy noise, model
//! noise, batch indices, bootstrap) comes from one of these, never from libtorch's global
//! generator, which all instances in a process share: a CPU run is reproducible from its seed
//! even while other instances run in other threads.

use rand::{Rng as _, SeedableRng};
// ChaCha12, the generator behind rand's `StdRng`, named directly for its seekable state.
use rand_chacha::ChaCha12Rng;
use tch::{Device, Tensor};

/// Seeded generator with the draws the core needs.
#[derive(Debug, Clone)]
pub struct Rng {
    inner: ChaCha12Rng,
}

impl Rng {
    /// A generator seeded from `seed`.
    pub fn new(seed: u64) -> Self {
        Rng { inner: ChaCha12Rng::seed_from_u64(seed) }
    }

    /// The generator's position: seed (4 words), stream, word position (2 words, low first).
    pub fn state(&self) -> Vec<u64> {
        let seed = self.inner.get_seed();
        let mut words: Vec<u64> =
            seed.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8-byte chunks"))).collect();
        words.push(self.inner.get_stream());
        let pos = self.inner.get_word_pos();
        words.extend([pos as u64, (pos >> 64) as u64]);
        words
    }

    /// A generator at the position [`Rng::state`] returned; `None` for a malformed state.
    pub fn from_state(words: &[u64]) -> Option<Self> {
        let [s0, s1, s2, s3, stream, lo, hi] = *words else { return None };
        let mut seed = [0u8; 32];
        for (chunk, word) in seed.chunks_exact_mut(8).zip([s0, s1, s2, s3]) {
            chunk.copy_from_slice(&word.to_le_bytes());
        }
        let mut inner = ChaCha12Rng::from_seed(seed);
        inner.set_stream(stream);
        inner.set_word_pos(u128::from(lo) | (u128::from(hi) << 64));
        Some(Rng { inner })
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
    fn is_rands_std_rng_and_resumes_from_its_state() {
        use rand::rngs::StdRng;
        let mut std = StdRng::seed_from_u64(11);
        let mut ours = Rng::new(11);
        let expected: Vec<u64> = (0..5).map(|_| std.random()).collect();
        assert_eq!((0..5).map(|_| ours.next_u64()).collect::<Vec<_>>(), expected);
        let _ = ours.normal(3);
        let mut resumed = Rng::from_state(&ours.state()).unwrap();
        assert_eq!(resumed.normal(7), ours.normal(7));
        assert!(Rng::from_state(&[1, 2]).is_none());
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
