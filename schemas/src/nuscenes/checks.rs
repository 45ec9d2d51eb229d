//! Checks of raw table records at load time: duplicate tokens and degenerate numbers.
//!
//! The index resolves tokens through hash maps, so a token that appears twice would silently
//! resolve to its last record: one duplicated calibrated_sensor token moved ten frames'
//! CAM_FRONT IoU from 0.99 to 0.30 without a word. A zero quaternion or an ego pose at 1e30 m
//! flows through the geometry and scores as a plausible-looking `ok` row with IoU 0. Both are
//! checked once here, on the raw `[f64; N]` values as they are on disk (independent of any
//! linear-algebra crate), and reported with the table, the record and the field.

use std::collections::HashMap;

use super::index::IndexError;
use crate::token::Token;

/// Largest sensor offset from the ego origin accepted in `calibrated_sensor`, metres: sensors are
/// mounted on the car, a few metres from its origin.
pub const MAX_SENSOR_OFFSET_M: f64 = 100.0;

/// Largest global coordinate accepted for ego poses and boxes, metres. The four nuScenes maps
/// are at most 3.7 km across (FACTS.md section 1); anything beyond 100 km is corruption.
pub const MAX_GLOBAL_M: f64 = 100_000.0;

/// Largest box edge accepted in `sample_annotation`, metres.
pub const MAX_BOX_SIZE_M: f64 = 1_000.0;

/// `records` with identical duplicates dropped (a warning names the table and a token); a
/// token held by two different records is an error naming the table and the token.
pub(super) fn unique<T: PartialEq>(
    records: Vec<T>,
    table: &'static str,
    token: impl Fn(&T) -> Token,
) -> Result<Vec<T>, IndexError> {
    let mut first: HashMap<Token, usize> = HashMap::with_capacity(records.len());
    let mut out: Vec<T> = Vec::with_capacity(records.len());
    let (mut repeated, mut example) = (0usize, None);
    for r in records {
        let t = token(&r);
        match first.get(&t) {
            Some(&i) if out[i] == r => {
                repeated += 1;
                example.get_or_insert(t);
            }
            Some(_) => return Err(IndexError::DuplicateToken { table, token: t.to_string() }),
            None => {
                first.insert(t, out.len());
                out.push(r);
            }
        }
    }
    if let Some(t) = example {
        tracing::warn!(
            "{table}.json repeats {repeated} record(s) identically (first: token {t}); the copies are ignored"
        );
    }
    Ok(out)
}

fn bad(table: &'static str, record: Token, field: &'static str, value: &[f64], problem: String) -> IndexError {
    IndexError::BadValue { table, record: record.to_string(), field, value: format!("{value:?}"), problem }
}

/// A `[w, x, y, z]` quaternion must be finite and not zero (it is normalised before use, so any
/// other length is a rotation).
pub(super) fn rotation(table: &'static str, record: Token, q: [f64; 4]) -> Result<(), IndexError> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err(bad(table, record, "rotation", &q, "is not finite".into()));
    }
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm < 1e-6 {
        return Err(bad(table, record, "rotation", &q, "has zero length, which is no rotation".into()));
    }
    Ok(())
}

/// Every component finite and within `bound` metres of the origin.
pub(super) fn translation(table: &'static str, record: Token, t: [f64; 3], bound: f64) -> Result<(), IndexError> {
    if t.iter().any(|v| !v.is_finite()) {
        return Err(bad(table, record, "translation", &t, "is not finite".into()));
    }
    if t.iter().any(|v| v.abs() > bound) {
        return Err(bad(table, record, "translation", &t, format!("lies more than {bound} m from the origin")));
    }
    Ok(())
}

/// Box sizes `[w, l, h]`: finite, non-negative, at most [`MAX_BOX_SIZE_M`].
pub(super) fn size(table: &'static str, record: Token, s: [f64; 3]) -> Result<(), IndexError> {
    if s.iter().any(|v| !v.is_finite() || *v < 0.0 || *v > MAX_BOX_SIZE_M) {
        return Err(bad(table, record, "size", &s, format!("is not a box size (finite, 0 to {MAX_BOX_SIZE_M} m)")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_duplicates_are_dropped_and_differing_ones_refused() {
        let rec = |t: u128, v: u32| (Token(t), v);
        let kept = unique(vec![rec(1, 5), rec(2, 6), rec(1, 5)], "sensor", |r| r.0).unwrap();
        assert_eq!(kept, vec![rec(1, 5), rec(2, 6)]);
        let e = unique(vec![rec(1, 5), rec(1, 7)], "calibrated_sensor", |r| r.0).unwrap_err().to_string();
        assert!(e.contains("calibrated_sensor") && e.contains(&Token(1).to_string()), "{e}");
    }

    #[test]
    fn degenerate_numbers_name_the_field_and_the_problem() {
        let t = Token(9);
        assert!(rotation("ego_pose", t, [1.0, 0.0, 0.0, 0.0]).is_ok());
        assert!(rotation("ego_pose", t, [0.0; 4]).unwrap_err().to_string().contains("zero length"));
        assert!(rotation("ego_pose", t, [f64::NAN, 0.0, 0.0, 1.0]).unwrap_err().to_string().contains("not finite"));
        let e = translation("ego_pose", t, [1e30, 0.0, 0.0], MAX_GLOBAL_M).unwrap_err().to_string();
        assert!(e.contains("ego_pose") && e.contains("translation") && e.contains(&t.to_string()), "{e}");
        assert!(size("sample_annotation", t, [1.0, -2.0, 1.0]).is_err());
    }
}
