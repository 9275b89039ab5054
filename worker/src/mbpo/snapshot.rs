//! The full state of one MBPO instance as plain data, for PBT's exploit step (the paper's
//! Appendix E: a member takes another's networks and buffers) and for resuming a long run on
//! another worker after a crash.
//!
//! Everything a later step reads is kept: SAC's networks, targets, temperature and the moments
//! of its three Adams; the ensemble's weights, log-variance bounds and Adam; the input
//! normaliser and elites; both buffers (rows, ring position); the counters; and the random
//! generator's position. Restoring a snapshot into an agent of the same shapes therefore gives
//! the same next update as the agent it was taken from. Tensors travel by name with their shape,
//! and a restore checks both, so a snapshot of another env or network size is an error, not a
//! silent reinterpretation.

use std::collections::BTreeMap;

use autombpo_proto::codec::{decode_blob, encode_blob};
use autombpo_proto::F32s;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use super::error::{Error, Result};
use super::tensor::{to_host, KIND};

/// Layout version of [`AgentState`]; a snapshot of another version is refused.
pub const STATE_FORMAT: u32 = 1;

/// One tensor's shape and values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredTensor {
    pub shape: Vec<i64>,
    pub values: F32s,
}

/// An MBPO instance's state: named tensors and named numbers.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct AgentState {
    pub format: u32,
    pub tensors: BTreeMap<String, StoredTensor>,
    pub integers: BTreeMap<String, i64>,
    pub floats: BTreeMap<String, f64>,
    pub words: BTreeMap<String, Vec<u64>>,
}

impl AgentState {
    pub fn new() -> Self {
        AgentState { format: STATE_FORMAT, ..Default::default() }
    }

    /// The state as bytes (the proto codec's body encoding).
    pub fn to_bytes(&self) -> Vec<u8> {
        encode_blob(self)
    }

    /// A state from [`AgentState::to_bytes`]; malformed bytes or another format are errors.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let state: AgentState =
            decode_blob(bytes, "agent_state").map_err(|e| Error::invalid("snapshot", e.to_string()))?;
        if state.format != STATE_FORMAT {
            return Err(Error::invalid(
                "snapshot",
                format!("format {} (this worker reads {STATE_FORMAT})", state.format),
            ));
        }
        Ok(state)
    }

    pub fn put_tensor(&mut self, name: String, t: &Tensor) -> Result<()> {
        let values = to_host(t)?;
        self.tensors.insert(name, StoredTensor { shape: t.size(), values: F32s(values) });
        Ok(())
    }

    pub fn put_int(&mut self, name: String, value: i64) {
        self.integers.insert(name, value);
    }

    pub fn put_float(&mut self, name: String, value: f64) {
        self.floats.insert(name, value);
    }

    pub fn put_words(&mut self, name: String, words: Vec<u64>) {
        self.words.insert(name, words);
    }

    fn stored(&self, name: &str) -> Result<&StoredTensor> {
        self.tensors.get(name).ok_or_else(|| missing(name))
    }

    /// The stored tensor `name` as a new tensor on `device`.
    pub fn tensor(&self, name: &str, device: Device) -> Result<Tensor> {
        let stored = self.stored(name)?;
        let n: i64 = stored.shape.iter().product();
        if stored.shape.iter().any(|&d| d < 0) || n as usize != stored.values.len() {
            return Err(Error::invalid(
                "snapshot",
                format!("tensor {name}: shape {:?} and {} values", stored.shape, stored.values.len()),
            ));
        }
        Ok(Tensor::from_slice(stored.values.as_slice())
            .f_view(stored.shape.as_slice())?
            .f_to_kind(KIND)?
            .f_to_device(device)?)
    }

    /// Copies the stored tensor `name` into `into`, which must have the stored shape.
    pub fn copy_into(&self, name: &str, into: &Tensor) -> Result<()> {
        let stored = self.stored(name)?;
        if stored.shape != into.size() {
            return Err(Error::invalid(
                "snapshot",
                format!("tensor {name} has shape {:?}, this agent's is {:?}", stored.shape, into.size()),
            ));
        }
        let source = self.tensor(name, into.device())?;
        // A shallow clone shares `into`'s storage, so the copy lands in the caller's tensor.
        tch::no_grad(|| into.shallow_clone().copy_(&source));
        Ok(())
    }

    pub fn int(&self, name: &str) -> Result<i64> {
        self.integers.get(name).copied().ok_or_else(|| missing(name))
    }

    pub fn float(&self, name: &str) -> Result<f64> {
        self.floats.get(name).copied().ok_or_else(|| missing(name))
    }

    pub fn words(&self, name: &str) -> Result<&[u64]> {
        self.words.get(name).map(Vec::as_slice).ok_or_else(|| missing(name))
    }

    /// Bytes of tensor data held (for logs and limits).
    pub fn tensor_bytes(&self) -> usize {
        self.tensors.values().map(|t| t.values.len() * 4).sum()
    }
}

fn missing(name: &str) -> Error {
    Error::invalid("snapshot", format!("has no `{name}`"))
}

/// A non-negative stored integer as a `usize`.
pub(crate) fn to_usize(name: &str, value: i64) -> Result<usize> {
    usize::try_from(value).map_err(|_| Error::invalid("snapshot", format!("`{name}` is {value}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_bytes_and_checks_shapes() {
        let mut s = AgentState::new();
        let t = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).view([2, 3]);
        s.put_tensor("w".into(), &t).unwrap();
        s.put_int("n".into(), -3);
        s.put_float("x".into(), 0.25);
        s.put_words("rng".into(), vec![1, u64::MAX]);
        let back = AgentState::from_bytes(&s.to_bytes()).unwrap();
        assert_eq!(back, s);
        let same = Tensor::zeros([2, 3], (KIND, Device::Cpu));
        back.copy_into("w", &same).unwrap();
        assert_eq!(Vec::<f32>::try_from(same.view([-1])).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let other = Tensor::zeros([3, 2], (KIND, Device::Cpu));
        assert!(back.copy_into("w", &other).unwrap_err().to_string().contains("shape"));
        assert!(back.int("missing").is_err());
        assert!(AgentState::from_bytes(&[1, 2, 3]).is_err());
        let mut forged = s.clone();
        forged.tensors.get_mut("w").unwrap().shape = vec![-2, -3];
        assert!(forged.tensor("w", Device::Cpu).is_err(), "negative dims are an error, not a panic");
        forged.tensors.get_mut("w").unwrap().shape = vec![4, 2];
        assert!(forged.tensor("w", Device::Cpu).is_err());
        let mut future = s.clone();
        future.format = STATE_FORMAT + 1;
        assert!(AgentState::from_bytes(&future.to_bytes()).unwrap_err().to_string().contains("format"));
    }
}
