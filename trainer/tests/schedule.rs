//! Every schedule of a run at iterations 0, 1, T/2 and T of a T = 100 iteration run, against
//! values computed by hand (Python's `math`, the formulas in the comments), so a change of
//! form, unit or off-by-one shows up.
//!
//! ```text
//! r(t, L)  = exp(-5 (1 - min(t, L) / L)^2)
//! paper β  = 0.1 r(t, T / 2)                        r(0) = e^-5, r(1) = exp(-5 * 0.98^2)
//! rel. β   = min(0.002 + 0.1 r(t, floor(0.7 N)), 0.1), N = 1000 labelled samples: L = 700
//! rel. EMA = min(1 - 1 / (t + 1), 0.999)            0, 1/2, 50/51, 100/101
//! PolyLR   = (lr0 - lr_min) (1 - t / T)^0.9 + lr_min
//! KL       = min(1, t / T)
//! ```

use nrseg::loss::KlAnnealing;
use nrseg::schedule::{ConsistencySchedule, EmaSchedule, PolyLr};

const T: u64 = 100;
const AT: [u64; 4] = [0, 1, T / 2, T];

fn assert_values(what: &str, got: [f64; 4], expected: [f64; 4]) {
    for (k, (g, e)) in got.iter().zip(expected).enumerate() {
        assert!((g - e).abs() <= 1e-15 + 1e-12 * e.abs(), "{what} at iteration {}: {g} vs {e}", AT[k]);
    }
}

#[test]
fn the_paper_beta_reaches_its_maximum_half_way() {
    let beta = AT.map(|it| ConsistencySchedule::Paper.beta(it, T, 1000, 0.1));
    assert_values("paper beta", beta, [0.000_673_794_699_908_546_7, 0.000_821_330_400_344_857_8, 0.1, 0.1]);
}

#[test]
fn the_released_beta_ramps_over_seven_tenths_of_the_labelled_samples() {
    let beta = AT.map(|it| ConsistencySchedule::Released.beta(it, T, 1000, 0.1));
    assert_values(
        "released beta",
        beta,
        [0.002_673_794_699_908_547, 0.002_683_482_447_268_931, 0.003_341_711_041_670_081, 0.004_538_823_534_233_679],
    );
    // The ramp ends at floor(0.7 * 1000) = 700, past this run's end, where 0.002 + 0.1 = 0.102;
    // the cap 0.1 binds from 0.1 r >= 0.098: r(656, 700) = exp(-5 (44/700)^2) = 0.98044.
    assert_eq!(ConsistencySchedule::Released.beta(700, T, 1000, 0.1), 0.1);
    assert_eq!(ConsistencySchedule::Released.beta(656, T, 1000, 0.1), 0.1);
    assert!(ConsistencySchedule::Released.beta(655, T, 1000, 0.1) < 0.1);
}

#[test]
fn the_released_ema_copies_the_student_at_the_first_update() {
    let m = AT.map(|it| EmaSchedule::Released.momentum(it, 0.99));
    assert_values("released EMA", m, [0.0, 0.5, 50.0 / 51.0, 100.0 / 101.0]);
    assert_eq!(EmaSchedule::Released.momentum(999, 0.99), 0.999);
    assert_eq!(EmaSchedule::Released.momentum(5000, 0.99), 0.999);
    assert_values("fixed EMA", AT.map(|it| EmaSchedule::Fixed.momentum(it, 0.99)), [0.99; 4]);
}

#[test]
fn poly_lr_ends_at_its_minimum() {
    let released = PolyLr { lr: 3e-3, min_lr: 0.0, power: 0.9 };
    let lr = AT.map(|it| released.at(it, T));
    assert_values("PolyLR to 0", lr, [0.003, 0.002_972_986_450_238_503, 0.001_607_660_193_804_44, 0.0]);
    let paper = PolyLr { lr: 3e-3, min_lr: 1e-5, power: 0.9 };
    let lr = AT.map(|it| paper.at(it, T));
    assert_values("PolyLR to 1e-5", lr, [0.003, 0.002_973_076_495_404_374, 0.001_612_301_326_491_758, 1e-5]);
}

#[test]
fn kl_annealing_is_iteration_over_total() {
    let anneal = KlAnnealing::new(T);
    assert_values("KL", AT.map(|it| anneal.weight(it)), [0.0, 0.01, 0.5, 1.0]);
}

#[test]
fn the_recipes_pick_their_sources_constants() {
    use nrseg::data::splits::Task;
    use nrseg::train::{Recipe, TrainSettings};
    let task = Task::Supervised { train_split: "train".into(), eval_split: "val".into() };
    let paper = TrainSettings::for_recipe(Recipe::Paper, "d".into(), "v".into(), task.clone());
    let released = TrainSettings::for_recipe(Recipe::Released, "d".into(), "v".into(), task);
    assert_eq!((paper.lr.min_lr, paper.lambda_evidential), (1e-5, 1.0));
    assert_eq!((paper.ema, paper.consistency), (EmaSchedule::Fixed, ConsistencySchedule::Paper));
    assert_eq!((released.lr.min_lr, released.lambda_evidential), (0.0, 0.5));
    assert_eq!((released.ema, released.consistency), (EmaSchedule::Released, ConsistencySchedule::Released));
    // Both use the released Dice weighting, per class.
    assert_eq!(paper.dice, nrseg::train::DiceMode::Released);
    assert_eq!(released.dice_reduction, nrseg::loss::DiceReduction::ClassMean);
}
