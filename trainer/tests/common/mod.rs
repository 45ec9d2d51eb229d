//! Helpers shared by the integration tests.

// Each test binary uses its own subset of the helpers.
#![allow(dead_code)]

use tch::{Kind, Tensor};

/// An f64 tensor of `shape` from `values`.
pub fn t(values: &[f64], shape: &[i64]) -> Tensor {
    Tensor::from_slice(values).view(shape)
}

/// The values of a tensor, flattened, as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(&t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

/// Asserts `|actual - expected| <= tol` elementwise.
pub fn assert_close(actual: &[f64], expected: &[f64], tol: f64) {
    assert_eq!(actual.len(), expected.len(), "{actual:?} vs {expected:?}");
    for (i, (a, e)) in actual.iter().zip(expected).enumerate() {
        assert!((a - e).abs() <= tol, "element {i}: {a} vs {e} (all: {actual:?} vs {expected:?})");
    }
}

/// Checks the autograd gradient of the scalar `f` at the f64 tensor `x` against central
/// finite differences with step 1e-6.
pub fn check_gradient(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) {
    let shape = x.size();
    let leaf = x.detach().copy().set_requires_grad(true);
    f(&leaf).backward();
    let analytic = values(&leaf.grad());
    let base = values(x);
    let h = 1e-6;
    let at = |v: &[f64]| f(&Tensor::from_slice(v).view(shape.as_slice())).double_value(&[]);
    for i in 0..base.len() {
        let (mut plus, mut minus) = (base.clone(), base.clone());
        plus[i] += h;
        minus[i] -= h;
        let numeric = (at(&plus) - at(&minus)) / (2.0 * h);
        assert!(
            (analytic[i] - numeric).abs() <= 1e-6 * (1.0 + numeric.abs()),
            "d/dx[{i}]: autograd {} vs finite difference {numeric}",
            analytic[i]
        );
    }
}
