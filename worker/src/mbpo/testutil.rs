//! Helpers shared by the core's unit tests.

use tch::Tensor;

/// Asserts `|a − b| ≤ 1e-5·(|b| + max|b|·1e-2)` elementwise (1e-5 relative, with a floor at
/// 1% of the tensor's scale for entries near zero).
pub(crate) fn assert_close(name: &str, a: &Tensor, b: &Tensor) {
    let a = a.to_kind(tch::Kind::Double).reshape([-1]);
    let b = b.to_kind(tch::Kind::Double).reshape([-1]);
    assert_eq!(a.size(), b.size(), "{name}: shapes");
    let scale = f64::try_from(b.abs().max()).unwrap();
    let tol = (b.abs() + scale * 1e-2) * 1e-5;
    let excess = f64::try_from(((&a - &b).abs() - tol).max()).unwrap();
    let worst = f64::try_from((&a - &b).abs().max()).unwrap();
    assert!(excess <= 0.0, "{name}: max abs diff {worst} (scale {scale})");
}
