//! The mean teacher (Tarvainen and Valpola 2017): a second network of the same structure whose
//! variables are an exponential moving average of the student's after every optimiser step,
//!
//! ```text
//! θ_teacher <- m θ_teacher + (1 - m) θ_student
//! ```
//!
//! over **every** variable of the store, trainable or not: BatchNorm running means and
//! variances are averaged like the weights (`VarStore::variables`, FACTS.md section 9), so
//! the teacher's normalisation matches its weights. The teacher only runs in evaluation mode
//! and never receives gradients. `m` comes from [`crate::schedule::EmaSchedule`].

use tch::nn::VarStore;

/// The teacher's store does not have the student's variables.
#[derive(Debug, thiserror::Error)]
#[error("the teacher and the student differ: {0}")]
pub struct TeacherMismatch(pub String);

/// Initialises the teacher as a copy of the student (every variable) and freezes it.
pub fn init_teacher(teacher: &mut VarStore, student: &VarStore) -> Result<(), TeacherMismatch> {
    teacher.copy(student).map_err(|e| TeacherMismatch(e.to_string()))?;
    teacher.freeze();
    Ok(())
}

/// One EMA step with momentum `m`: `θ_t <- m θ_t + (1 - m) θ_s` for every named variable.
pub fn ema_update(teacher: &VarStore, student: &VarStore, momentum: f64) -> Result<(), TeacherMismatch> {
    let source = student.variables();
    let targets = teacher.variables();
    if source.len() != targets.len() {
        return Err(TeacherMismatch(format!("{} variables vs {}", targets.len(), source.len())));
    }
    tch::no_grad(|| {
        for (name, mut t) in targets {
            let s = source.get(&name).ok_or_else(|| TeacherMismatch(format!("no student variable `{name}`")))?;
            // t + (1 - m) (s - t) = m t + (1 - m) s.
            let _ = t.lerp_(s, 1.0 - momentum);
        }
        Ok(())
    })
}
