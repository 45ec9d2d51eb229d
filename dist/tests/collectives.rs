//! Real multi-process runs over Gloo on loopback: each test starts this test binary again as
//! every rank (the ignored test `rank_process`, told its scenario by `NRSEG_DIST_SCENARIO`),
//! with torchrun's variables, and checks what the ranks print against answers worked out by
//! hand here. Every rank prints `RESULT <json>` or `ERROR <message>` (then exits with 3).

use std::io::Read;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nrseg_dist::launch::free_port;
use nrseg_dist::{
    Backend, BufferAverager, DEFAULT_BUCKET_BYTES, DistEnv, DistError, GradAverager, ProcessGroup, ReduceOp,
    broadcast_variables,
};
use serde_json::{Value, json};
use tch::nn::{Init, VarStore};
use tch::{Device, Kind, Tensor};

const SCENARIO: &str = "NRSEG_DIST_SCENARIO";
const TIMEOUT_SECS: &str = "NRSEG_DIST_TEST_TIMEOUT";

// ---- the parent side ----

struct Rank {
    rank: usize,
    child: Child,
}

struct Outcome {
    rank: usize,
    success: bool,
    stdout: String,
    stderr: String,
}

impl Outcome {
    fn result(&self) -> Value {
        let line = self.stdout.lines().find_map(|l| l.strip_prefix("RESULT ")).unwrap_or_else(|| {
            panic!("rank {} printed no result\nstdout:\n{}\nstderr:\n{}", self.rank, self.stdout, self.stderr)
        });
        serde_json::from_str(line).expect("RESULT is JSON")
    }

    fn error(&self) -> String {
        assert!(!self.success, "rank {} succeeded\nstdout:\n{}", self.rank, self.stdout);
        self.stdout.lines().find_map(|l| l.strip_prefix("ERROR ")).map_or_else(
            || panic!("rank {} printed no error\nstdout:\n{}\nstderr:\n{}", self.rank, self.stdout, self.stderr),
            str::to_owned,
        )
    }
}

/// Starts `ranks` of a world of `world` running `scenario`, with `vars` overriding torchrun's.
fn start(
    scenario: &str,
    world: usize,
    ranks: &[usize],
    port: u16,
    timeout_s: u64,
    vars: &[(&str, Option<&str>)],
) -> Vec<Rank> {
    ranks
        .iter()
        .map(|&rank| {
            let mut command = Command::new(std::env::current_exe().unwrap());
            command
                .args(["--ignored", "--exact", "rank_process", "--nocapture", "--test-threads", "1"])
                .env(SCENARIO, scenario)
                .env(TIMEOUT_SECS, timeout_s.to_string())
                .env("RANK", rank.to_string())
                .env("LOCAL_RANK", rank.to_string())
                .env("WORLD_SIZE", world.to_string())
                .env("MASTER_ADDR", "127.0.0.1")
                .env("MASTER_PORT", port.to_string())
                // One libtorch thread per rank: the machine is small and shared.
                .env("OMP_NUM_THREADS", "1")
                .env("RUST_LOG", "warn")
                .stdout(Stdio::piped())
                .stderr(Stdio::piped());
            for (k, v) in vars {
                match v {
                    Some(v) => command.env(k, v),
                    None => command.env_remove(k),
                };
            }
            Rank { rank, child: command.spawn().expect("re-running the test binary") }
        })
        .collect()
}

/// Waits for every rank, killing all after `limit` (a hang fails the test rather than CI).
fn finish(ranks: Vec<Rank>, limit: Duration) -> (Vec<Outcome>, Duration) {
    let started = Instant::now();
    let mut ranks = ranks;
    let mut outcomes = Vec::new();
    while !ranks.is_empty() {
        if started.elapsed() > limit {
            for r in &mut ranks {
                let _ = r.child.kill();
            }
            panic!("ranks {:?} still running after {limit:?}", ranks.iter().map(|r| r.rank).collect::<Vec<_>>());
        }
        let mut i = 0;
        while i < ranks.len() {
            if let Some(status) = ranks[i].child.try_wait().unwrap() {
                let mut r = ranks.remove(i);
                let (mut stdout, mut stderr) = (String::new(), String::new());
                r.child.stdout.take().unwrap().read_to_string(&mut stdout).unwrap();
                r.child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
                outcomes.push(Outcome { rank: r.rank, success: status.success(), stdout, stderr });
            } else {
                i += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    outcomes.sort_by_key(|o| o.rank);
    (outcomes, started.elapsed())
}

fn run_world(scenario: &str, world: usize, timeout_s: u64) -> Vec<Outcome> {
    let port = free_port().unwrap();
    let ranks: Vec<usize> = (0..world).collect();
    finish(start(scenario, world, &ranks, port, timeout_s, &[]), Duration::from_mins(2)).0
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap_or_else(|| panic!("not an array: {v}")).iter().map(|x| x.as_f64().unwrap()).collect()
}

/// The results of the `collectives` scenario on a world of two, worked out by hand.
fn check_collectives(r: &Value) {
    // Rank r contributes [r + 1, 10 (r + 1)]: 1 + 2 = 3 and 10 + 20 = 30.
    assert_eq!(floats(&r["sum"]), [3.0, 30.0]);
    // [r, 2 r] averaged over ranks 0 and 1.
    assert_eq!(floats(&r["average"]), [0.5, 1.0]);
    // Max and min of 5 r - 1 as integers: 4 and -1.
    assert_eq!(r["max"], json!([4]));
    assert_eq!(r["min"], json!([-1]));
    // Rank 1 broadcasts [7 r + 1] = [8, 8, 8].
    assert_eq!(floats(&r["broadcast"]), [8.0, 8.0, 8.0]);
    // Four reductions in flight at once, tensor i = [i + r]: sums 2 i + 1.
    assert_eq!(floats(&r["in_flight"]), [1.0, 3.0, 5.0, 7.0]);
    assert_eq!(r["barriers"], json!(3));
    assert_eq!(r["layout_checked"], json!(true));
}

#[test]
fn two_ranks_reduce_broadcast_and_meet_at_a_barrier() {
    let outcomes = run_world("collectives", 2, 60);
    for o in &outcomes {
        assert!(o.success, "rank {}:\n{}\n{}", o.rank, o.stdout, o.stderr);
        check_collectives(&o.result());
    }
}

#[test]
fn torchrun_starts_the_ranks_on_its_agents_store() {
    // torchrun's agent hosts the store (TORCHELASTIC_USE_AGENT_STORE=True): every rank is a
    // client of it, rank 0 included.
    let torchrun = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/torchrun");
    assert!(torchrun.is_file(), "{} is missing: run `just setup`", torchrun.display());
    let out = Command::new(&torchrun)
        .args(["--standalone", "--nproc-per-node", "2", "--no-python"])
        .arg(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "rank_process", "--nocapture", "--test-threads", "1"])
        .env(SCENARIO, "collectives")
        .env(TIMEOUT_SECS, "60")
        .env("RUST_LOG", "warn")
        .env("NRSEG_DIST_EXPECT_AGENT_STORE", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let results: Vec<Value> =
        stdout.lines().filter_map(|l| l.split_once("RESULT ")).map(|(_, j)| serde_json::from_str(j).unwrap()).collect();
    assert_eq!(results.len(), 2, "{stdout}");
    results.iter().for_each(check_collectives);
}

#[test]
fn gradients_of_two_ranks_average_to_the_hand_computed_mean() {
    let outcomes = run_world("gradients", 2, 60);
    for o in &outcomes {
        assert!(o.success, "rank {}:\n{}\n{}", o.rank, o.stdout, o.stderr);
        let r = o.result();
        // Rank 0's loss gives d/dw = [1, 2, 3], d/db = [4, 5]; rank 1's [5, 6, 7], [-4, 1]
        // (see `gradients`). Means: [3, 4, 5] and [0, 3].
        assert_eq!(floats(&r["w_grad"]), [3.0, 4.0, 5.0]);
        assert_eq!(floats(&r["b_grad"]), [0.0, 3.0]);
        // A variable no rank used keeps no gradient.
        assert_eq!(r["unused_grad_defined"], json!(false));
        // Buckets of at most 8 bytes: one per variable (b 8 bytes, unused 4, w 12).
        assert_eq!(r["buckets"], json!(3));
        // Broadcast from rank 0: rank 0's parameters and its (non-trainable) buffer everywhere.
        assert_eq!(floats(&r["w_after_broadcast"]), [0.5, 1.5, 2.5]);
        assert_eq!(floats(&r["stat_after_broadcast"]), [10.0, 20.0]);
        // Buffers averaged: [10, 20] + 100 r over ranks 0 and 1; the trainable w is left alone.
        assert_eq!(floats(&r["stat_averaged"]), [60.0, 70.0]);
        assert_eq!(r["buffers_averaged"], json!(1));
        assert_eq!(
            floats(&r["w_beside_averaged_buffers"]),
            [0.5 + 100.0 * o.rank as f64, 1.5 + 100.0 * o.rank as f64, 2.5 + 100.0 * o.rank as f64]
        );
    }
}

#[test]
fn a_differentiable_sum_sums_the_gradients_of_every_ranks_loss() {
    for o in &run_world("differentiable-sum", 2, 60) {
        assert!(o.success, "rank {}:\n{}\n{}", o.rank, o.stdout, o.stderr);
        let r = o.result();
        // x = [1, 2] + r: the sum is [3, 5] on both ranks. Rank r's loss is (c_r * sum).sum()
        // with c_0 = [1, 2], c_1 = [3, 4]; every rank's x reaches both losses through the sum,
        // so each gets c_0 + c_1 = [4, 6] (a forward-only all-reduce would give its own c_r).
        assert_eq!(floats(&r["sum"]), [3.0, 5.0]);
        assert_eq!(floats(&r["x_grad"]), [4.0, 6.0]);
        assert_eq!(r["int_refused"], json!(true));
    }
}

#[test]
fn a_gradient_on_one_rank_only_is_an_error_on_every_rank() {
    for o in run_world("partial-gradient", 2, 60) {
        let e = o.error();
        assert!(e.contains("variable extra has a gradient on 1 of 2 ranks only"), "rank {}: {e}", o.rank);
    }
}

#[test]
fn ranks_with_different_models_fail_together() {
    for o in run_world("model-mismatch", 2, 60) {
        let e = o.error();
        assert!(e.contains(&format!("rank {}: the model's variables differ from rank 0's", o.rank)), "{e}");
    }
}

#[test]
fn a_peer_that_never_arrives_ends_the_rendezvous_within_the_timeout() {
    // Rank 0 alone (it hosts the store and waits for rank 1), then rank 1 alone (nobody to
    // connect to): both give up after the 3 s timeout.
    for (alone, role) in [(0, "host"), (1, "client")] {
        let port = free_port().unwrap();
        let (outcomes, elapsed) = finish(start("collectives", 2, &[alone], port, 3, &[]), Duration::from_mins(1));
        let e = outcomes[0].error();
        assert!(
            e.contains(&format!(
                "rank {alone} of 2: not every rank arrived at the rendezvous on 127.0.0.1:{port} within 3s"
            )),
            "{role}: {e}"
        );
        // Process start, libtorch loading and the 3 s; far below what a hang would take.
        assert!(elapsed < Duration::from_secs(25), "{role}: {elapsed:?}");
    }
}

#[test]
fn a_killed_rank_is_named_by_the_survivors_within_the_timeout() {
    // (world, rank that dies, what the survivors say)
    let cases = [
        (2, 1, "rank 1 is gone"),
        (2, 0, "rank 0, which hosts the rendezvous store, is gone"),
        (3, 2, "rank 2 is gone"),
    ];
    for (world, victim, culprit) in cases {
        let port = free_port().unwrap();
        let ranks: Vec<usize> = (0..world).collect();
        let victim_var = victim.to_string();
        let vars = [("NRSEG_DIST_TEST_VICTIM", Some(victim_var.as_str()))];
        let (outcomes, elapsed) = finish(start("killed", world, &ranks, port, 20, &vars), Duration::from_secs(90));
        for o in &outcomes {
            if o.rank == victim {
                assert!(!o.success);
                continue;
            }
            let e = o.error();
            assert!(e.contains(&format!("rank {} of {world}: all_reduce failed: {culprit}", o.rank)), "{e}");
        }
        // The survivors end in the roll call's 3 s, long before the 20 s timeout.
        assert!(elapsed < Duration::from_secs(20), "world {world}, victim {victim}: {elapsed:?}");
    }
}

#[test]
fn an_incomplete_environment_names_the_variable() {
    let port = free_port().unwrap();
    let (outcomes, _) =
        finish(start("collectives", 2, &[1], port, 3, &[("MASTER_PORT", None)]), Duration::from_mins(1));
    assert_eq!(outcomes[0].error(), "MASTER_PORT is not set (torchrun sets it; the rendezvous port on MASTER_ADDR)");
    let (outcomes, _) = finish(start("collectives", 2, &[1], port, 3, &[("RANK", Some("2"))]), Duration::from_mins(1));
    assert_eq!(outcomes[0].error(), "RANK=\"2\" is not valid: must be below the world size 2");
}

// ---- the rank side ----

#[test]
#[ignore = "one rank of the multi-process tests above, which start it themselves"]
fn rank_process() {
    let scenario = std::env::var(SCENARIO).expect("started by the multi-process tests, with NRSEG_DIST_SCENARIO");
    let timeout = Duration::from_secs(std::env::var(TIMEOUT_SECS).unwrap().parse().unwrap());
    tch::set_num_threads(1);
    let outcome = (|| -> Result<Value, DistError> {
        let env = DistEnv::from_env()?.expect("torchrun variables");
        assert_eq!(env.agent_store, std::env::var_os("NRSEG_DIST_EXPECT_AGENT_STORE").is_some());
        let group = ProcessGroup::init(&env, Backend::Gloo, timeout)?;
        match scenario.as_str() {
            "collectives" => collectives(&group),
            "gradients" => gradients(&group),
            "differentiable-sum" => differentiable_sum(&group),
            "partial-gradient" => partial_gradient(&group),
            "model-mismatch" => model_mismatch(&group),
            "killed" => killed(&group),
            other => panic!("unknown scenario {other}"),
        }
    })();
    match outcome {
        // After a newline: libtest has printed "test rank_process ... " without one.
        Ok(result) => println!("\nRESULT {result}"),
        Err(e) => {
            println!("\nERROR {e}");
            std::process::exit(3);
        }
    }
}

fn values(t: &Tensor) -> Value {
    match t.kind() {
        Kind::Int64 => json!(Vec::<i64>::try_from(t).unwrap()),
        _ => json!(Vec::<f64>::try_from(&t.to_kind(Kind::Double)).unwrap()),
    }
}

fn differentiable_sum(group: &ProcessGroup) -> Result<Value, DistError> {
    let r = group.rank() as f64;
    let x = Tensor::from_slice(&[1.0 + r, 2.0 + r]).set_requires_grad(true);
    let sum = group.sum_differentiable(&x)?;
    let c = if group.rank() == 0 { [1.0, 2.0] } else { [3.0, 4.0] };
    (Tensor::from_slice(&c) * &sum).sum(Kind::Double).backward();
    let int_refused = matches!(group.sum_differentiable(&Tensor::from_slice(&[1i64])), Err(DistError::Refused { .. }));
    Ok(json!({"sum": values(&sum.detach()), "x_grad": values(&x.grad()), "int_refused": int_refused}))
}

fn collectives(group: &ProcessGroup) -> Result<Value, DistError> {
    let r = group.rank() as f32;
    let mut sum = Tensor::from_slice(&[r + 1.0, 10.0 * (r + 1.0)]);
    group.all_reduce(&mut sum, ReduceOp::Sum)?;
    let mut average = Tensor::from_slice(&[r, 2.0 * r]);
    group.all_reduce(&mut average, ReduceOp::Average)?;
    let mut max = Tensor::from_slice(&[5 * group.rank() as i64 - 1]);
    group.all_reduce(&mut max, ReduceOp::Max)?;
    let mut min = Tensor::from_slice(&[5 * group.rank() as i64 - 1]);
    group.all_reduce(&mut min, ReduceOp::Min)?;
    group.barrier()?;
    let mut broadcast = Tensor::full([3], f64::from(7.0 * r + 1.0), (Kind::Float, Device::Cpu));
    group.broadcast(&mut broadcast, 1)?;
    group.barrier()?;
    let mut tensors: Vec<Tensor> = (0..4).map(|i| Tensor::from_slice(&[i as f32 + r])).collect();
    let works = tensors.iter_mut().map(|t| group.all_reduce_async(t, ReduceOp::Sum)).collect::<Result<Vec<_>, _>>()?;
    for w in works {
        w.wait()?;
    }
    group.barrier()?;
    group.check_shim()?;
    Ok(json!({
        "sum": values(&sum),
        "average": values(&average),
        "max": values(&max),
        "min": values(&min),
        "broadcast": values(&broadcast),
        "in_flight": values(&Tensor::cat(&tensors, 0)),
        "barriers": 3,
        "layout_checked": true,
    }))
}

/// Variables w [3] and b [2] trained, `unused` [1] trained but never used, `stat` [2] a buffer.
fn model(vs: &VarStore, rank: usize) -> (Tensor, Tensor, Tensor) {
    let root = vs.root();
    let offset = rank as f64 * 100.0;
    let w = root.var("w", &[3], Init::Const(0.0));
    let b = root.var("b", &[2], Init::Const(0.0));
    let _unused = root.var("unused", &[1], Init::Const(0.0));
    let stat = root.zeros_no_train("stat", &[2]);
    tch::no_grad(|| {
        w.shallow_clone().copy_(&(Tensor::from_slice(&[0.5f32, 1.5, 2.5]) + offset));
        stat.shallow_clone().copy_(&(Tensor::from_slice(&[10.0f32, 20.0]) + offset));
    });
    (w, b, stat)
}

fn gradients(group: &ProcessGroup) -> Result<Value, DistError> {
    let vs = VarStore::new(Device::Cpu);
    let (w, b, stat) = model(&vs, group.rank());
    // loss = c . w + d . b, so dloss/dw = c and dloss/db = d.
    let (c, d): (&[f32], &[f32]) =
        if group.rank() == 0 { (&[1.0, 2.0, 3.0], &[4.0, 5.0]) } else { (&[5.0, 6.0, 7.0], &[-4.0, 1.0]) };
    let loss = (&w * Tensor::from_slice(c)).sum(Kind::Float) + (&b * Tensor::from_slice(d)).sum(Kind::Float);
    loss.backward();
    let mut averager = GradAverager::new(&vs, group, 8)?;
    averager.average(group)?;
    let unused = vs.variables()["unused"].grad();
    broadcast_variables(&vs, group, 0, DEFAULT_BUCKET_BYTES)?;
    let other = VarStore::new(Device::Cpu);
    let (other_w, _, other_stat) = model(&other, group.rank());
    let mut buffers = BufferAverager::new(&other, group, DEFAULT_BUCKET_BYTES)?;
    buffers.average(group)?;
    Ok(json!({
        "stat_averaged": values(&other_stat),
        "buffers_averaged": buffers.len(),
        "w_beside_averaged_buffers": values(&other_w),
        "w_grad": values(&w.grad()),
        "b_grad": values(&b.grad()),
        "unused_grad_defined": unused.defined(),
        "buckets": averager.buckets(),
        "w_after_broadcast": values(&w),
        "stat_after_broadcast": values(&stat),
    }))
}

fn partial_gradient(group: &ProcessGroup) -> Result<Value, DistError> {
    let vs = VarStore::new(Device::Cpu);
    let (w, _, _) = model(&vs, group.rank());
    let extra = vs.root().var("extra", &[1], Init::Const(1.0));
    let mut loss = w.sum(Kind::Float);
    if group.rank() == 1 {
        loss += extra.sum(Kind::Float);
    }
    loss.backward();
    GradAverager::new(&vs, group, DEFAULT_BUCKET_BYTES)?.average(group)?;
    Ok(json!({}))
}

fn model_mismatch(group: &ProcessGroup) -> Result<Value, DistError> {
    let vs = VarStore::new(Device::Cpu);
    let _ = model(&vs, group.rank());
    if group.rank() == 1 {
        let _ = vs.root().var("head", &[4], Init::Const(0.0));
    }
    broadcast_variables(&vs, group, 0, DEFAULT_BUCKET_BYTES)?;
    Ok(json!({}))
}

/// Far more rounds than the test waits for: only an error ends the survivors.
const ROUNDS: usize = 1_000_000;

/// All-reduces until the victim kills itself with SIGKILL after 20 rounds.
fn killed(group: &ProcessGroup) -> Result<Value, DistError> {
    let victim: usize = std::env::var("NRSEG_DIST_TEST_VICTIM").unwrap().parse().unwrap();
    let mut t = Tensor::ones([1000], (Kind::Float, Device::Cpu));
    for i in 0..ROUNDS {
        if i == 20 && group.rank() == victim {
            nix::sys::signal::kill(nix::unistd::Pid::this(), nix::sys::signal::Signal::SIGKILL).unwrap();
        }
        group.all_reduce(&mut t, ReduceOp::Average)?;
    }
    Ok(json!({ "rounds": ROUNDS }))
}
