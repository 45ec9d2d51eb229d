//! Forward + backward of Dice + HLSE on a 12 x 6 x 200 x 200 batch (the paper's batch and BEV
//! grid) on the CPU: the library's batched tensors against the same loss written naively, as a
//! line-by-line port of Algorithm 1 with loops over samples, clusters and classes on separate
//! `[H, W]` tensors.

// For tch tensors `x += y` is an in-place kernel, `x = x + y` a new tensor; the naive port keeps
// the out-of-place arithmetic of the Python it mirrors.
#![allow(clippy::assign_op_pattern)]

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use nrseg::hlse::{ClusterConfig, NoneRule};
use nrseg::loss::{DEFAULT_R_MIN, DEFAULT_SIGMA, DiceLoss, DiceWeighting, HlseLoss};
use tch::{Device, Kind, Tensor};

const B: i64 = 12;
const C: i64 = 6;
const H: i64 = 200;
const W: i64 = 200;
const KL_WEIGHT: f64 = 0.5;

struct Inputs {
    multinomial: Tensor,
    dirichlet: Tensor,
    labels: Tensor,
    scores: Tensor,
}

fn inputs() -> Inputs {
    tch::manual_seed(0);
    let options = (Kind::Float, Device::Cpu);
    Inputs {
        multinomial: Tensor::randn([B, C, H, W], options).set_requires_grad(true),
        dirichlet: (Tensor::randn([B, C, H, W], options) * 2.0).set_requires_grad(true),
        labels: Tensor::randint(2, [B, C, H, W], options),
        scores: Tensor::rand([B], options),
    }
}

fn library(x: &Inputs, dice: &DiceLoss, hlse: &HlseLoss) -> Tensor {
    let dice = dice.forward(&x.multinomial.sigmoid(), &x.labels, Some(&x.scores)).unwrap();
    dice + hlse.forward(&x.dirichlet, &x.labels, KL_WEIGHT, None).unwrap().total
}

fn zero() -> Tensor {
    Tensor::zeros([], (Kind::Float, Device::Cpu))
}

fn naive_dice(x: &Inputs) -> Tensor {
    let mut total = zero();
    for b in 0..B {
        let (mut inter, mut mass, mut labelled) = (zero(), zero(), zero());
        for c in 0..C {
            let p = x.multinomial.get(b).get(c).sigmoid();
            let l = x.labels.get(b).get(c);
            inter = inter + (&p * &l).sum(Kind::Float);
            mass = mass + p.sum(Kind::Float);
            labelled = labelled + l.sum(Kind::Float);
        }
        let r = x.scores.get(b).clamp(DEFAULT_R_MIN, 1.0);
        total = total + (1.0 - 2.0 * inter / (r * (mass + labelled + DEFAULT_SIGMA)));
    }
    total / B as f64
}

fn naive_hlse(x: &Inputs, clusters: &ClusterConfig) -> Tensor {
    let mut total = zero();
    for b in 0..B {
        for cluster in clusters.clusters() {
            let mut alphas: Vec<Tensor> = Vec::new();
            let mut ys: Vec<Tensor> = Vec::new();
            for &c in &cluster.classes {
                alphas.push(x.dirichlet.get(b).get(c as i64).relu() + 1.0);
                ys.push(x.labels.get(b).get(c as i64));
            }
            if cluster.none == NoneRule::ImplicitNone {
                let mut any = ys[0].copy();
                for y in &ys[1..] {
                    any = any.maximum(y);
                }
                alphas.push(alphas[0].ones_like());
                ys.push(1.0 - any);
            }
            let n = alphas.len() as f64;
            let mut s = alphas[0].zeros_like();
            for a in &alphas {
                s = s + a;
            }
            let mut ml = s.zeros_like();
            for (a, y) in alphas.iter().zip(&ys) {
                ml = ml + y * (s.log() - a.log());
            }
            let tilde: Vec<Tensor> = alphas.iter().zip(&ys).map(|(a, y)| y + (1.0 - y) * a).collect();
            let mut s_tilde = s.zeros_like();
            for a in &tilde {
                s_tilde = s_tilde + a;
            }
            let lgamma_n = Tensor::from(n).to_kind(Kind::Float).lgamma();
            let mut kl = s_tilde.lgamma() - lgamma_n;
            for a in &tilde {
                kl = kl - a.lgamma() + (a - 1.0) * (a.digamma() - s_tilde.digamma());
            }
            total = total + (ml + KL_WEIGHT * kl).mean(Kind::Float);
        }
    }
    total / B as f64
}

fn naive(x: &Inputs, clusters: &ClusterConfig) -> Tensor {
    naive_dice(x) + naive_hlse(x, clusters)
}

fn zero_grads(x: &Inputs) {
    for t in [&x.multinomial, &x.dirichlet] {
        let mut g = t.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

fn bench(c: &mut Criterion) {
    let x = inputs();
    let clusters = ClusterConfig::nuscenes_default();
    let dice = DiceLoss::new(DiceWeighting::Paper).unwrap();
    let hlse = HlseLoss::new(clusters.clone());
    let (fast, slow) = (library(&x, &dice, &hlse), naive(&x, &clusters));
    let (fast, slow) = (fast.double_value(&[]), slow.double_value(&[]));
    assert!((fast - slow).abs() < 1e-4 * fast.abs(), "library {fast} vs naive {slow}");

    let mut wall = c.benchmark_group("dice+hlse fwd+bwd 12x6x200x200 cpu wall");
    wall.sample_size(10);
    wall.bench_function("library", |bench| bench.iter(|| step(|| library(&x, &dice, &hlse), &x)));
    wall.bench_function("naive", |bench| bench.iter(|| step(|| naive(&x, &clusters), &x)));
    wall.finish();

    // The same, timed in CPU seconds of this process (all threads): unlike wall time, it does not
    // grow when other processes share the cores.
    let mut cpu = c.benchmark_group("dice+hlse fwd+bwd 12x6x200x200 cpu-seconds");
    cpu.sample_size(10);
    cpu.bench_function("library", |bench| {
        bench.iter_custom(|n| cpu_time(n, || step(|| library(&x, &dice, &hlse), &x)));
    });
    cpu.bench_function("naive", |bench| {
        bench.iter_custom(|n| cpu_time(n, || step(|| naive(&x, &clusters), &x)));
    });
    cpu.finish();
}

/// One optimiser-free training step of the loss: zero the gradients, forward, backward.
fn step(loss: impl Fn() -> Tensor, x: &Inputs) {
    zero_grads(x);
    loss().backward();
}

/// CPU time of `iters` runs of `f`.
fn cpu_time(iters: u64, f: impl Fn()) -> Duration {
    let start = cpu_seconds();
    for _ in 0..iters {
        f();
    }
    Duration::from_secs_f64(cpu_seconds() - start)
}

/// User + system CPU time of this process so far, from `/proc/self/stat` (Linux, 100 ticks/s).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").expect("Linux /proc");
    let after_name = &stat[stat.rfind(')').expect("stat has (comm)") + 2..];
    let fields: Vec<&str> = after_name.split_whitespace().collect();
    // Fields 14 (utime) and 15 (stime) of proc(5); `after_name` starts at field 3.
    let ticks = |i: usize| fields[i].parse::<f64>().expect("tick count");
    (ticks(11) + ticks(12)) / 100.0
}

criterion_group!(benches, bench);
criterion_main!(benches);
