//! AutoMBPO worker library: the MBPO core ([`mbpo`]) and the distributed worker around it.

pub mod checkpoint;
pub mod env_client;
pub mod hyper;
pub mod mbpo;
pub mod net;
pub mod process;
pub mod schedulers;

pub use process::{run, WorkerSettings};

#[cfg(test)]
mod tests {
    #[test]
    fn libtorch_matmul_runs() {
        let a = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
        let b = a.matmul(&a);
        let values: Vec<f32> = Vec::try_from(b.flatten(0, -1)).unwrap();
        assert_eq!(values, vec![7.0, 10.0, 15.0, 22.0]);
    }
}
