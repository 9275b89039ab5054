//! What every tensor of the core shares: its element kind, and the copy of one to the host.

use tch::{Kind, Tensor};

/// Element kind of every tensor of the core.
pub(crate) const KIND: Kind = Kind::Float;

/// The values of `t` (any shape, any device) as a flat `f32` vector on the host.
pub(crate) fn to_host(t: &Tensor) -> Result<Vec<f32>, tch::TchError> {
    Vec::<f32>::try_from(t.f_reshape([-1])?.f_to_kind(KIND)?)
}
