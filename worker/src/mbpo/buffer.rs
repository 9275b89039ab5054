//! Replay buffers (MBPO, Janner et al. 2019, algorithm 2: the real buffer D_env and the model
//! pool D_model), preallocated to capacity, ring-ordered, one row per transition:
//! `obs ‖ act ‖ reward ‖ next_obs ‖ terminated [‖ logp]` in one `[capacity, width]` tensor, so a
//! sample is a single gather and `obs ‖ act` a zero-copy column view. The real buffer also keeps
//! the log-probability of each action under the policy that collected it (for the policy-shift
//! feature of AutoMBPO's hyper-state).

use tch::{Device, Tensor};

use super::error::{Error, Result};
use super::rng::Rng;
use super::snapshot::{to_usize, AgentState};
use super::tensor::KIND;

/// Column layout of a transition row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Layout {
    /// Width of a row without the log-probability column.
    pub fn width(&self) -> i64 {
        (2 * self.obs_dim + self.act_dim + 2) as i64
    }
    fn act(&self) -> i64 {
        self.obs_dim as i64
    }
    fn reward(&self) -> i64 {
        (self.obs_dim + self.act_dim) as i64
    }
    fn next_obs(&self) -> i64 {
        self.reward() + 1
    }
    fn done(&self) -> i64 {
        self.next_obs() + self.obs_dim as i64
    }
}

/// A batch of transitions: `[B, width]` rows with column views.
#[derive(Debug)]
pub struct Batch {
    rows: Tensor,
    layout: Layout,
}

impl Batch {
    /// A batch from its columns (`reward` and `done` `[B]` or `[B, 1]`, `done` 1.0 = terminated).
    pub fn from_parts(obs: &Tensor, act: &Tensor, reward: &Tensor, next_obs: &Tensor, done: &Tensor) -> Result<Batch> {
        let size = obs.size();
        let (b, obs_dim) = (size[0], *size.get(1).unwrap_or(&0) as usize);
        let act_dim = *act.size().get(1).unwrap_or(&0) as usize;
        for (what, t, cols) in [("act", act, act_dim), ("next_obs", next_obs, obs_dim)] {
            Error::check_dim(what, b as usize * cols, t.numel())?;
        }
        Error::check_dim("reward", b as usize, reward.numel())?;
        Error::check_dim("done", b as usize, done.numel())?;
        let rows = Tensor::cat(
            &[
                obs.to_kind(KIND),
                act.to_kind(KIND),
                reward.view([b, 1]).to_kind(KIND),
                next_obs.to_kind(KIND),
                done.view([b, 1]).to_kind(KIND),
            ],
            1,
        );
        Ok(Batch { rows, layout: Layout { obs_dim, act_dim } })
    }

    pub fn len(&self) -> usize {
        self.rows.size()[0] as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The rows `[B, width]` (obs, act, reward, next obs, done).
    pub(crate) fn rows(&self) -> &Tensor {
        &self.rows
    }

    pub fn obs(&self) -> Tensor {
        self.rows.narrow(1, 0, self.layout.obs_dim as i64)
    }
    pub fn act(&self) -> Tensor {
        self.rows.narrow(1, self.layout.act(), self.layout.act_dim as i64)
    }
    /// `obs ‖ act` (the critic's and the model's input).
    pub fn obs_act(&self) -> Tensor {
        self.rows.narrow(1, 0, self.layout.reward())
    }
    /// `[B, 1]`
    pub fn reward(&self) -> Tensor {
        self.rows.narrow(1, self.layout.reward(), 1)
    }
    pub fn next_obs(&self) -> Tensor {
        self.rows.narrow(1, self.layout.next_obs(), self.layout.obs_dim as i64)
    }
    /// `[B, 1]`, 1.0 where the transition terminated the episode.
    pub fn done(&self) -> Tensor {
        self.rows.narrow(1, self.layout.done(), 1)
    }

    /// Rows `start..start+len` as a batch (views).
    pub fn slice(&self, start: usize, len: usize) -> Batch {
        Batch { rows: self.rows.narrow(0, start as i64, len as i64), layout: self.layout }
    }
}

/// A preallocated ring buffer of transitions.
#[derive(Debug)]
pub struct ReplayBuffer {
    storage: Tensor,
    layout: Layout,
    with_logp: bool,
    capacity: usize,
    len: usize,
    pos: usize,
}

impl ReplayBuffer {
    /// An empty buffer for `capacity` transitions; `with_logp` adds the log-probability column.
    /// The storage is allocated uninitialised, so memory is touched only as rows are written.
    pub fn new(capacity: usize, layout: Layout, with_logp: bool, device: Device) -> Result<Self> {
        if capacity == 0 {
            return Err(Error::invalid("buffer capacity", "must be at least 1"));
        }
        let width = layout.width() + i64::from(with_logp);
        let storage = Tensor::f_empty([capacity as i64, width], (KIND, device))?;
        Ok(ReplayBuffer { storage, layout, with_logp, capacity, len: 0, pos: 0 })
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// Appends one transition, overwriting the oldest when full. `logp` is required exactly
    /// when the buffer has the log-probability column.
    pub fn push(
        &mut self,
        obs: &[f32],
        act: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
        logp: Option<f32>,
    ) -> Result<()> {
        Error::check_dim("obs", self.layout.obs_dim, obs.len())?;
        Error::check_dim("act", self.layout.act_dim, act.len())?;
        Error::check_dim("next_obs", self.layout.obs_dim, next_obs.len())?;
        let mut row = Vec::with_capacity(self.storage.size()[1] as usize);
        row.extend_from_slice(obs);
        row.extend_from_slice(act);
        row.push(reward);
        row.extend_from_slice(next_obs);
        row.push(if terminated { 1.0 } else { 0.0 });
        match (self.with_logp, logp) {
            (true, Some(l)) => row.push(l),
            (false, None) => {}
            _ => return Err(Error::invalid("buffer push", "logp must be given exactly for the real buffer")),
        }
        Error::check_finite("transition", &row)?;
        let src = Tensor::from_slice(&row).to_device(self.storage.device());
        self.storage.get(self.pos as i64).copy_(&src);
        self.advance(1);
        Ok(())
    }

    /// Appends `rows` (`[n, width]`, the width of this buffer), the newest last; when `n`
    /// exceeds the capacity only the newest `capacity` rows are kept.
    pub fn push_rows(&mut self, rows: &Tensor) -> Result<()> {
        let width = self.storage.size()[1];
        let size = rows.size();
        if size.len() != 2 || size[1] != width {
            return Err(Error::Dim {
                what: "rows width",
                expected: width as usize,
                got: *size.last().unwrap_or(&0) as usize,
            });
        }
        let n = size[0] as usize;
        let (rows, n) = if n > self.capacity {
            (rows.narrow(0, (n - self.capacity) as i64, self.capacity as i64), self.capacity)
        } else {
            (rows.shallow_clone(), n)
        };
        let first = n.min(self.capacity - self.pos);
        tch::no_grad(|| {
            self.storage.narrow(0, self.pos as i64, first as i64).copy_(&rows.narrow(0, 0, first as i64));
            if first < n {
                self.storage.narrow(0, 0, (n - first) as i64).copy_(&rows.narrow(0, first as i64, (n - first) as i64));
            }
        });
        self.advance(n);
        Ok(())
    }

    fn advance(&mut self, n: usize) {
        self.pos = (self.pos + n) % self.capacity;
        self.len = (self.len + n).min(self.capacity);
    }

    /// `n` transitions drawn uniformly with replacement.
    pub fn sample(&self, n: usize, rng: &mut Rng) -> Result<Batch> {
        if self.len == 0 {
            return Err(Error::NotEnoughData { what: "buffer sample", needed: 1, have: 0 });
        }
        Ok(self.gather(&rng.index_tensor(n, self.len, self.storage.device())))
    }

    /// The rows at storage positions `idx` (without the log-probability column).
    pub fn gather(&self, idx: &Tensor) -> Batch {
        let rows = self.storage.index_select(0, idx);
        let rows = if self.with_logp { rows.narrow(1, 0, self.layout.width()) } else { rows };
        Batch { rows, layout: self.layout }
    }

    /// Collection-time log-probabilities `[n, 1]` at storage positions `idx` (real buffer only).
    pub fn logp(&self, idx: &Tensor) -> Option<Tensor> {
        self.with_logp.then(|| self.storage.index_select(0, idx).narrow(1, self.layout.width(), 1))
    }

    /// Storage positions of the newest `n` transitions (at most `len`), oldest first.
    pub fn recent_indices(&self, n: usize) -> Tensor {
        let n = n.min(self.len);
        let start = self.pos + self.capacity - n;
        let idx: Vec<i64> = (0..n).map(|i| ((start + i) % self.capacity) as i64).collect();
        Tensor::from_slice(&idx).to_device(self.storage.device())
    }

    /// All stored transitions, in storage order (views).
    pub fn stored(&self) -> Batch {
        let rows = self.storage.narrow(0, 0, self.len as i64).narrow(1, 0, self.layout.width());
        Batch { rows, layout: self.layout }
    }

    /// Capacity, ring position and the stored rows into `state` under `name`.
    pub fn save_state(&self, name: &str, state: &mut AgentState) -> Result<()> {
        state.put_int(format!("{name}.capacity"), self.capacity as i64);
        state.put_int(format!("{name}.len"), self.len as i64);
        state.put_int(format!("{name}.pos"), self.pos as i64);
        state.put_tensor(format!("{name}.rows"), &self.storage.narrow(0, 0, self.len as i64))
    }

    /// A buffer of this one's layout rebuilt from [`ReplayBuffer::save_state`]'s entries.
    pub fn from_state(&self, name: &str, state: &AgentState) -> Result<ReplayBuffer> {
        let capacity = to_usize(name, state.int(&format!("{name}.capacity"))?)?;
        let len = to_usize(name, state.int(&format!("{name}.len"))?)?;
        let pos = to_usize(name, state.int(&format!("{name}.pos"))?)?;
        if len > capacity || pos >= capacity.max(1) || (len < capacity && pos != len) {
            return Err(Error::invalid("snapshot", format!("{name}: len {len}, pos {pos}, capacity {capacity}")));
        }
        let mut out = ReplayBuffer::new(capacity, self.layout, self.with_logp, self.storage.device())?;
        let rows = state.tensor(&format!("{name}.rows"), self.storage.device())?;
        if rows.size() != [len as i64, out.storage.size()[1]] {
            return Err(Error::invalid("snapshot", format!("{name}.rows has shape {:?}", rows.size())));
        }
        if len > 0 {
            out.storage.narrow(0, 0, len as i64).copy_(&rows);
        }
        out.len = len;
        out.pos = pos;
        Ok(out)
    }

    /// A buffer of `capacity` holding the newest `min(len, capacity)` transitions of this one
    /// (MBPO reallocates its model pool this way when the rollout length changes).
    pub fn resized(&self, capacity: usize) -> Result<ReplayBuffer> {
        let mut out = ReplayBuffer::new(capacity, self.layout, self.with_logp, self.storage.device())?;
        if self.len > 0 {
            out.push_rows(&self.storage.index_select(0, &self.recent_indices(capacity)))?;
        }
        Ok(out)
    }
}

/// A batch of `n` with `floor(n·real_ratio)` rows from `real` and the rest from `pool`
/// (MBPO's SAC batch); all real while the pool is empty.
pub fn sample_mixed(
    real: &ReplayBuffer,
    pool: &ReplayBuffer,
    n: usize,
    real_ratio: f32,
    rng: &mut Rng,
) -> Result<Batch> {
    if pool.is_empty() {
        return real.sample(n, rng);
    }
    let n_real = ((n as f64) * real_ratio as f64) as usize;
    if n_real == 0 {
        return pool.sample(n, rng);
    }
    if n_real >= n {
        return real.sample(n, rng);
    }
    let a = real.sample(n_real, rng)?;
    let b = pool.sample(n - n_real, rng)?;
    Error::check_dim("pool layout", a.layout.width() as usize, b.layout.width() as usize)?;
    Ok(Batch { rows: Tensor::cat(&[&a.rows, &b.rows], 0), layout: a.layout })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> Layout {
        Layout { obs_dim: 2, act_dim: 1 }
    }

    fn row(v: f32) -> Tensor {
        Tensor::from_slice(&[v, v, v, v, v, v, 0.0]).view([1, 7])
    }

    fn values(b: &Batch) -> Vec<f32> {
        Vec::try_from(b.reward().reshape([-1])).unwrap()
    }

    #[test]
    fn capacity_and_wraparound() {
        let mut buf = ReplayBuffer::new(3, layout(), true, Device::Cpu).unwrap();
        for i in 0..5 {
            let v = i as f32;
            buf.push(&[v, v], &[v], v, &[v, v], i == 4, Some(-v)).unwrap();
        }
        assert_eq!((buf.len(), buf.capacity()), (3, 3));
        let stored = values(&buf.stored());
        assert_eq!(stored, vec![3.0, 4.0, 2.0]);
        let recent = buf.recent_indices(3);
        assert_eq!(values(&buf.gather(&recent)), vec![2.0, 3.0, 4.0]);
        let logp: Vec<f32> = Vec::try_from(buf.logp(&recent).unwrap().reshape([-1])).unwrap();
        assert_eq!(logp, vec![-2.0, -3.0, -4.0]);
        assert!(matches!(buf.push(&[0.0], &[0.0], 0.0, &[0.0, 0.0], false, Some(0.0)), Err(Error::Dim { .. })));
        assert!(matches!(
            buf.push(&[f32::NAN, 0.0], &[0.0], 0.0, &[0.0, 0.0], false, Some(0.0)),
            Err(Error::NonFinite { .. })
        ));
        assert!(buf.push(&[0.0, 0.0], &[0.0], 0.0, &[0.0, 0.0], false, None).is_err());

        let mut pool = ReplayBuffer::new(4, layout(), false, Device::Cpu).unwrap();
        pool.push_rows(&Tensor::cat(&[row(1.0), row(2.0), row(3.0)], 0)).unwrap();
        pool.push_rows(&Tensor::cat(&[row(4.0), row(5.0)], 0)).unwrap();
        assert_eq!(values(&pool.stored()), vec![5.0, 2.0, 3.0, 4.0]);
        pool.push_rows(&Tensor::cat(&[row(6.0), row(7.0), row(8.0), row(9.0), row(10.0)], 0)).unwrap();
        assert_eq!(values(&pool.gather(&pool.recent_indices(4))), vec![7.0, 8.0, 9.0, 10.0]);
        let small = pool.resized(2).unwrap();
        assert_eq!(values(&small.gather(&small.recent_indices(2))), vec![9.0, 10.0]);
        let big = pool.resized(8).unwrap();
        assert_eq!((big.len(), big.capacity()), (4, 8));
        assert_eq!(values(&big.gather(&big.recent_indices(4))), vec![7.0, 8.0, 9.0, 10.0]);
    }

    #[test]
    fn mixes_real_and_model_rows_at_beta() {
        let mut rng = Rng::new(3);
        let mut real = ReplayBuffer::new(10, layout(), true, Device::Cpu).unwrap();
        let mut pool = ReplayBuffer::new(10, layout(), false, Device::Cpu).unwrap();
        real.push(&[0.0, 0.0], &[0.0], 1.0, &[0.0, 0.0], false, Some(0.0)).unwrap();
        let all_real = sample_mixed(&real, &pool, 100, 0.05, &mut rng).unwrap();
        assert!(values(&all_real).iter().all(|&v| v == 1.0));
        pool.push_rows(&row(-1.0)).unwrap();
        for (beta, expect) in [(0.05, 12), (0.5, 128), (1.0, 256), (0.001, 0)] {
            let b = sample_mixed(&real, &pool, 256, beta, &mut rng).unwrap();
            assert_eq!(b.len(), 256);
            let n_real = values(&b).iter().filter(|&&v| v == 1.0).count();
            assert_eq!(n_real, expect, "beta {beta}");
        }
    }
}
