//! Which view of a camera image each network sees: the student's augmented view (drawn by
//! [`AugmentSettings::view`]), the teacher's view of a target frame ([`TeacherView`]) and the
//! evaluation view ([`EvalView`], also the student's view of a run without augmentation).
//! Each is an [`Affine2`] from real-image pixels to input pixels (`crate::data::augment`), so
//! the intrinsics follow as `K' = A K` and the LiDAR depth targets as `A (u, v)`.
//!
//! For a `W x H` real image and an `fW x fH` input:
//!
//! ```text
//! EvalView::Centred   s = max(fH / H, fW / W), crop_h = floor((1 - b) floor(s H)) - fH,
//!                     b = the middle of the bottom-crop range (0.11), crop_w centred
//! EvalView::Released  the same with b = 0: the bottom of the resized image, as the release's
//!                     `sample_augmentation` does when not training (`crop_h = newH - fH`)
//! TeacherView::Crop     the evaluation view
//! TeacherView::Squashed the whole frame resized to fW x fH, no crop: A = diag(fW / W, fH / H)
//!                       (the release's `img_transform_simple`, `resize = (fW / W, fH / H)`)
//! ```
//!
//! At 1600 x 900 -> 352 x 128 both evaluation views resize by 0.22 to 352 x 198: the centred
//! view keeps rows 48..176 of it, the released one rows 70..198.
//!
//! ```
//! use nrseg::data::augment::AugmentSettings;
//! use nrseg::data::views::{EvalView, TeacherView};
//! let aug = AugmentSettings::default();
//! let released = EvalView::Released.view(&aug, (1600, 900), (352, 128));
//! assert_eq!(released.affine.rows, [[0.22, 0.0, 0.0], [0.0, 0.22, -70.0]]);
//! let centred = EvalView::Centred.view(&aug, (1600, 900), (352, 128));
//! assert_eq!(centred.affine.rows[1][2], -48.0);
//! let squashed = TeacherView::Squashed.view(EvalView::Released, &aug, (1600, 900), (352, 128));
//! assert_eq!(squashed.affine.rows, [[0.22, 0.0, 0.0], [0.0, 128.0 / 900.0, 0.0]]);
//! ```

use serde::{Deserialize, Serialize};

use super::augment::{Affine2, AugmentSettings, View};

/// The evaluation view (`--eval-view`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EvalView {
    /// LSS's: the crop at the middle of the training bottom-crop range (the default).
    #[default]
    Centred,
    /// The release's: the bottom of the resized frame (`data/Stream_nus_seg.py`,
    /// `sample_augmentation`, `crop_h = int((1 - 0) * newH) - fH`).
    Released,
}

impl EvalView {
    /// The view of a `real = (W, H)` image in an `input = (fW, fH)` input.
    pub fn view(self, augment: &AugmentSettings, real: (u32, u32), input: (u32, u32)) -> View {
        let bottom = match self {
            EvalView::Centred => 0.5 * (augment.bottom_crop.0 + augment.bottom_crop.1),
            EvalView::Released => 0.0,
        };
        augment.fixed_view(real, input, bottom)
    }
}

/// What the teacher sees of a target frame (`--teacher-view`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum TeacherView {
    /// The evaluation view (the default).
    #[default]
    Crop,
    /// The whole frame squashed to the input size, no crop (the release's
    /// `img_transform_simple` in `FlipSemanticNuscData.get_image_data`).
    Squashed,
}

impl TeacherView {
    /// The teacher's view of a `real = (W, H)` image in an `input = (fW, fH)` input, `eval` the
    /// run's evaluation view.
    pub fn view(self, eval: EvalView, augment: &AugmentSettings, real: (u32, u32), input: (u32, u32)) -> View {
        match self {
            TeacherView::Crop => eval.view(augment, real, input),
            TeacherView::Squashed => View {
                affine: Affine2::scale(f64::from(input.0) / f64::from(real.0), f64::from(input.1) / f64::from(real.1)),
                color: None,
            },
        }
    }
}

/// The views of a run: the training augmentation (`None`: the evaluation view for the student
/// too), the teacher's and the evaluation view.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Views {
    /// The student's random augmentation, and the ranges the fixed views read.
    pub augment: AugmentSettings,
    /// The teacher's view of target frames.
    pub teacher: TeacherView,
    /// The evaluation view.
    pub eval: EvalView,
}

impl Views {
    /// The evaluation view of one camera.
    pub fn eval(&self, real: (u32, u32), input: (u32, u32)) -> View {
        self.eval.view(&self.augment, real, input)
    }

    /// The teacher's view of one camera.
    pub fn teacher(&self, real: (u32, u32), input: (u32, u32)) -> View {
        self.teacher.view(self.eval, &self.augment, real, input)
    }
}
