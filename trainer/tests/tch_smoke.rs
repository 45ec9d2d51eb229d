//! libtorch is linked, found at run time through the rpath, and differentiates.

use tch::{Kind, Tensor};

#[test]
fn forward_backward_matches_the_hand_derivative() {
    // f(w) = sum((w * x - y)^2) with x = [1, 2], y = [0, 1], w = 3:
    // residuals [3, 5], f = 34, df/dw = sum(2 * r * x) = 2*3*1 + 2*5*2 = 26.
    let x = Tensor::from_slice(&[1.0_f64, 2.0]);
    let y = Tensor::from_slice(&[0.0_f64, 1.0]);
    let w = Tensor::from_slice(&[3.0_f64]).set_requires_grad(true);
    let f = (&w * &x - &y).pow_tensor_scalar(2).sum(Kind::Double);
    f.backward();
    assert_eq!(f.double_value(&[]), 34.0);
    assert_eq!(w.grad().double_value(&[0]), 26.0);
}

#[test]
fn the_binary_runs_without_ld_library_path() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_nrseg-train"))
        .arg("device")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("Cpu"));
}

#[test]
fn an_unavailable_gpu_is_an_error_not_a_cpu_fallback() {
    if tch::Cuda::is_available() {
        return;
    }
    let err = nrseg::device::parse_device("cuda:0").unwrap_err();
    assert!(err.to_string().contains("0 CUDA device"), "{err}");
}
