//! The vector width of the worker's own kernels (the GEMM, the swish passes and the Adam pass):
//! the widest this CPU has, detected once, capped by libtorch's `ATEN_CPU_CAPABILITY` so that one
//! variable sets the width of the whole process. The kernels give the same bits at AVX-512 and
//! AVX2 (their tests), so that cap changes speed alone: it is how an AVX2-only CPU's speed is
//! measured on an AVX-512 one (BENCHMARKS.md, "An AVX2-only CPU, measured on Zen 5"). At
//! `default` the swish passes give way to libtorch's ops, as on a CPU without AVX2 (other bits).

use std::sync::OnceLock;

/// An instruction set the kernels are written for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Isa {
    /// Scalar code the compiler vectorises for the build's baseline (SSE2 on x86-64).
    Plain,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F with VL.
    Avx512,
}

/// libtorch's variable for its own kernels' width; these kernels follow it.
const CAP_VAR: &str = "ATEN_CPU_CAPABILITY";

impl Isa {
    /// The width the kernels run at in this process.
    pub(crate) fn get() -> Self {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            let value = std::env::var(CAP_VAR).ok();
            match Isa::cap(value.as_deref()) {
                Ok(cap) => cap.map_or(Isa::detected(), |cap| cap.min(Isa::detected())),
                Err(value) => {
                    tracing::warn!(
                        value,
                        "{CAP_VAR} is none of default, avx2, avx512: the kernels use the CPU's widest"
                    );
                    Isa::detected()
                }
            }
        })
    }

    /// `ATEN_CPU_CAPABILITY`'s cap, in libtorch's spelling; unset or empty: none; another value:
    /// the value back as the error.
    fn cap(value: Option<&str>) -> std::result::Result<Option<Isa>, String> {
        match value.map(str::trim) {
            None | Some("") => Ok(None),
            Some("default") => Ok(Some(Isa::Plain)),
            Some("avx2") => Ok(Some(Isa::Avx2)),
            Some("avx512") => Ok(Some(Isa::Avx512)),
            Some(other) => Err(other.to_owned()),
        }
    }

    fn detected() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Plain
    }

    /// libtorch's name of the width (`default` for the plain code).
    pub(crate) fn name(self) -> &'static str {
        match self {
            Isa::Plain => "default",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_reads_libtorchs_names_and_refuses_others() {
        assert_eq!(Isa::cap(None), Ok(None));
        assert_eq!(Isa::cap(Some(" ")), Ok(None));
        assert_eq!(Isa::cap(Some("default")), Ok(Some(Isa::Plain)));
        assert_eq!(Isa::cap(Some("avx2")), Ok(Some(Isa::Avx2)));
        assert_eq!(Isa::cap(Some("avx512")), Ok(Some(Isa::Avx512)));
        assert_eq!(Isa::cap(Some("AVX2")), Err("AVX2".to_owned()));
        assert!(Isa::Plain < Isa::Avx2 && Isa::Avx2 < Isa::Avx512);
    }

    #[test]
    fn the_width_in_use_is_never_wider_than_the_cpus() {
        assert!(Isa::get() <= Isa::detected());
    }
}
