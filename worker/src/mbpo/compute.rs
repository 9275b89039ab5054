//! Where the MBPO core computes: the libtorch device, its CPU thread count and whose kernels
//! run the small networks' arithmetic.

use std::fmt;
use std::str::FromStr;

use tch::Device;

use super::error::{Error, Result};
use super::sac::SacKernel;

/// Whose kernels compute the SAC updates and the ensemble's training products (issue 46).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernels {
    /// SAC through libtorch's ops and autograd, the ensemble's products through libtorch (MKL):
    /// the bits the committed study results (protocols 1 and 2) hold.
    #[default]
    Libtorch,
    /// The fused SAC update and the ensemble's products on the worker's own GEMM (CPU only):
    /// the same updates to 1e-5, 3× faster at the study's shapes (BENCHMARKS.md).
    Own,
}

impl Kernels {
    /// The SAC update kernel these kernels use.
    pub fn sac(self) -> SacKernel {
        match self {
            Kernels::Libtorch => SacKernel::Autograd,
            Kernels::Own => SacKernel::Fused,
        }
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Kernels::Libtorch => "libtorch",
            Kernels::Own => "own",
        })
    }
}

impl FromStr for Kernels {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "libtorch" => Ok(Kernels::Libtorch),
            "own" => Ok(Kernels::Own),
            _ => Err(Error::invalid("kernels", format!("{s:?} is neither libtorch nor own"))),
        }
    }
}

/// The vector width the own kernels run at in this process, in libtorch's names (`avx512`,
/// `avx2`, `default`): the CPU's widest, capped by `ATEN_CPU_CAPABILITY`.
pub fn own_kernels_isa() -> &'static str {
    super::simd::Isa::get().name()
}

/// Compute settings of one MBPO instance (configuration, not part of the run config, since the
/// same run can go to a CPU worker or a GPU worker).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Compute {
    /// Device every tensor of the instance lives on.
    pub device: Device,
    /// libtorch intra-op threads; 0 leaves libtorch's default (one per physical core).
    /// libtorch's thread pool is process-wide, so this is applied to the whole process.
    pub threads: usize,
    /// Whether the CPU Adam pass treats subnormal numbers as zero (the default; see
    /// `params::Adam`) or keeps IEEE subnormals as `torch.optim.Adam` does.
    pub flush_subnormals: bool,
    /// Whose kernels run SAC and the ensemble's products (libtorch's by default: the committed
    /// results' bits).
    pub kernels: Kernels,
}

impl Compute {
    /// CPU with `threads` intra-op threads.
    pub fn cpu(threads: usize) -> Self {
        Compute { device: Device::Cpu, threads, flush_subnormals: true, kernels: Kernels::Libtorch }
    }

    /// `device` is `cpu`, `cuda` (GPU 0) or `cuda:N`; a CUDA device must exist.
    pub fn new(device: &str, threads: usize) -> Result<Self> {
        Ok(Compute { device: parse_device(device)?, threads, flush_subnormals: true, kernels: Kernels::Libtorch })
    }

    /// The same, keeping IEEE subnormals in Adam's CPU pass when `exact` is set.
    pub fn exact_subnormals(self, exact: bool) -> Self {
        Compute { flush_subnormals: !exact, ..self }
    }

    /// The same with `kernels` running SAC and the ensemble's products.
    pub fn kernels(self, kernels: Kernels) -> Self {
        Compute { kernels, ..self }
    }

    /// Sets libtorch's intra-op thread count (process-wide), if one was given.
    pub fn apply(&self) {
        if self.threads > 0 {
            tch::set_num_threads(i32::try_from(self.threads).unwrap_or(i32::MAX));
        }
    }
}

impl Default for Compute {
    fn default() -> Self {
        Compute::cpu(0)
    }
}

impl fmt::Display for Compute {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.device {
            Device::Cuda(i) => write!(f, "cuda:{i}")?,
            _ => write!(f, "cpu")?,
        }
        write!(f, " ({} threads", self.threads)?;
        if !self.flush_subnormals {
            write!(f, ", IEEE subnormals")?;
        }
        if self.kernels != Kernels::Libtorch {
            write!(f, ", {} kernels", self.kernels)?;
        }
        write!(f, ")")
    }
}

impl FromStr for Compute {
    type Err = Error;

    /// `cpu`, `cuda`, `cuda:N`, optionally followed by `@threads` (`cpu@2`).
    fn from_str(s: &str) -> Result<Self> {
        let (device, threads) = match s.split_once('@') {
            Some((d, t)) => (d, t.parse().map_err(|_| Error::Device(s.to_string()))?),
            None => (s, 0),
        };
        Compute::new(device, threads)
    }
}

fn parse_device(s: &str) -> Result<Device> {
    let s = s.trim();
    let index = match s {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        _ => s.strip_prefix("cuda:").and_then(|i| i.parse::<usize>().ok()).ok_or_else(|| Error::Device(s.into()))?,
    };
    if index < tch::Cuda::device_count() as usize {
        Ok(Device::Cuda(index))
    } else {
        Err(Error::Device(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_devices() {
        assert_eq!(Compute::new("cpu", 2).unwrap(), Compute::cpu(2));
        assert_eq!("cpu@3".parse::<Compute>().unwrap(), Compute::cpu(3));
        assert!(matches!(Compute::new("tpu", 1), Err(Error::Device(_))));
        assert!(matches!("cpu@x".parse::<Compute>(), Err(Error::Device(_))));
        if !tch::Cuda::is_available() {
            assert!(matches!(Compute::new("cuda:0", 1), Err(Error::Device(_))));
        }
    }

    #[test]
    fn parses_kernels() {
        assert_eq!("own".parse::<Kernels>().unwrap(), Kernels::Own);
        assert_eq!(Kernels::default().to_string(), "libtorch");
        assert!(matches!("fused".parse::<Kernels>(), Err(Error::Invalid { .. })));
        assert_eq!(Compute::cpu(1).kernels(Kernels::Own).to_string(), "cpu (1 threads, own kernels)");
    }
}
