//! The errors the losses, heads and evaluation maps report instead of broadcasting silently.

/// A tensor or setting the losses cannot use.
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    /// A tensor's shape does not match what the computation needs.
    #[error("{what}: expected shape {expected}, got {actual:?}")]
    Shape {
        /// Which input (`"probabilities"`, `"labels"`, ...).
        what: &'static str,
        /// The expected shape in words, e.g. `[B, C, H, W]` or `[2, 6, 200, 200]`.
        expected: String,
        /// The shape that was passed.
        actual: Vec<i64>,
    },
    /// A numeric setting outside its documented range.
    #[error("{name} = {value} is outside {range}")]
    Setting {
        /// The setting's name.
        name: &'static str,
        /// The value that was passed.
        value: f64,
        /// The allowed range in words.
        range: &'static str,
    },
}

/// Checks that `t` has rank 4 (`[B, C, H, W]`) and returns its shape.
pub(crate) fn expect_bchw(what: &'static str, t: &tch::Tensor) -> Result<[i64; 4], LossError> {
    let size = t.size();
    <[i64; 4]>::try_from(size.as_slice()).map_err(|_| LossError::Shape {
        what,
        expected: "[B, C, H, W]".to_owned(),
        actual: size,
    })
}

/// Checks that `t` has exactly the shape `expected`.
pub(crate) fn expect_shape(what: &'static str, t: &tch::Tensor, expected: &[i64]) -> Result<(), LossError> {
    let size = t.size();
    if size == expected {
        Ok(())
    } else {
        Err(LossError::Shape { what, expected: format!("{expected:?}"), actual: size })
    }
}
