//! The ensemble against PyTorch's fixtures, and its hand-written training step against autograd.

use super::*;
use crate::mbpo::testutil::assert_close;
use std::collections::HashMap;

fn fixture() -> HashMap<String, Tensor> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/torch/ensemble.npz");
    Tensor::read_npz(path).expect("run tests/fixtures/torch/make_fixtures.py").into_iter().collect()
}

fn ensemble(f: &HashMap<String, Tensor>) -> Ensemble {
    let dims: Vec<i64> = Vec::try_from(&f["dims"]).unwrap();
    let hyper: Vec<f64> = Vec::try_from(&f["hyper"]).unwrap();
    let spec = EnsembleSpec {
        members: dims[0] as usize,
        in_dim: dims[1] as usize,
        out_dim: dims[2] as usize,
        hidden: dims[3] as usize,
        hidden_layers: dims[4] as usize,
        weight_decay: hyper[1..].to_vec(),
        lr: hyper[0],
    };
    let mut e = Ensemble::new(spec, &mut Rng::new(0), Device::Cpu).unwrap();
    e.set_parameters(&f["params"], &f["bounds"]).unwrap();
    e
}

#[test]
fn nll_gradients_and_adam_match_pytorch() {
    let f = fixture();
    let mut e = ensemble(&f);
    let (mean, logvar) = e.forward(&f["x"]);
    assert_close("mean", &mean, &f["mean"]);
    assert_close("logvar", &logvar, &f["logvar"]);
    let loss = e.nll_loss(&f["x"], &f["y"]);
    assert_close("nll", &loss, &f["loss"]);
    let mut grads = Tensor::run_backward(&[&loss], &e.parameters(), false, false);
    let bounds_grad = grads.pop().unwrap();
    assert_close("params grad", &flatten_members(&grads), &f["params_grad"]);
    assert_close("bounds grad", &bounds_grad, &f["bounds_grad"]);
    // In chunks smaller and larger than the holdout set, every way of running the layers.
    for (fused, own, chunk) in [(true, false, 7), (true, true, 7), (true, true, 100_000), (false, false, 7)] {
        (e.fused_swish, e.own_products) = (fused, own);
        let mse = e.mse(&f["holdout_x"], &f["holdout_y"], chunk).unwrap();
        assert_close("holdout mse", &Tensor::from_slice(&mse), &f["holdout_mse"]);
    }
    // Adam's steps with libtorch's products and with the worker's own.
    for own in [false, true] {
        let mut e = ensemble(&f);
        e.set_own_products(own);
        for _ in 0..3 {
            e.train_step(&f["x"], &f["y"]).unwrap();
        }
        assert_close("params after 3 adam steps", &e.flat_parameters(), &f["params_after3"]);
        assert_close("bounds after 3 adam steps", e.logvar_bounds(), &f["bounds_after3"]);
    }
}

#[test]
fn hand_written_gradients_equal_autograd() {
    let f = fixture();
    let mut e = ensemble(&f);
    let loss = e.nll_loss(&f["x"], &f["y"]);
    let mut expected = Tensor::run_backward(&[&loss], &e.parameters(), false, false);
    let expected_bounds = expected.pop().unwrap();
    // A larger batch first, so the smaller one runs in a part of the grown buffers.
    let wide = Tensor::cat(&[&f["x"], &f["x"]], 1);
    let _ = e.loss_and_gradients(&wide, &Tensor::cat(&[&f["y"], &f["y"]], 1)).unwrap();
    // Every way of running the layers: the fused passes on either products, libtorch's ops.
    for (fused, own) in [(true, false), (true, true), (false, false)] {
        (e.fused_swish, e.own_products) = (fused, own);
        let (manual_loss, bounds) = e.loss_and_gradients(&f["x"], &f["y"]).unwrap();
        assert_close("loss", &manual_loss, &loss);
        assert_close("params grad", &flatten_members(&e.grads), &flatten_members(&expected));
        assert_close("bounds grad", &bounds, &expected_bounds);
    }
    assert!(e.loss_and_gradients(&f["x"].get(0), &f["y"].get(0)).is_err());
}

#[test]
fn member_forward_equals_batched_row() {
    let f = fixture();
    let e = ensemble(&f);
    let (mean, logvar) = e.forward(&f["x"]);
    let (m1, lv1) = e.forward_member(1, &f["x"].get(1));
    assert_close("member mean", &m1, &mean.get(1));
    assert_close("member logvar", &lv1, &logvar.get(1));
}
