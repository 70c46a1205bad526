//! `redm bench`: redm's kernels side by side with a reference doing the same work in the same
//! invocation (never timed tests). The references are eager-PyTorch scripts in `scripts/bench/`
//! (and a plain Python loop for the bridge) run with the same sizes, float32, the same intra-op
//! thread count and one inter-op thread. Every benchmark writes `bench_<name>.json` and
//! `bench_<name>.md` (medians over repeats) to its run directory; `redm bench all` runs them all
//! into one directory with a combined `bench_all.md`. `redm bench scaling` times ReDM's two epochs
//! as its sizes vary.

use crate::config::Config;
use crate::dynamics::{DynamicsConfig, GaussianEnsemble};
use crate::encoder::{EncoderConfig, EncoderKind};
use crate::gym::{Env, GymEnv};
use crate::rehearsal::{generate_candidate, new_candidate, new_policy, optimize_policy, Ablation, Objective, RedmConfig};
use crate::rl::buffer::ReplayBuffer;
use crate::rl::sac::{Sac, SacConfig};
use crate::run::{write_json, RunDir};
use crate::tasks::Task;
use anyhow::{anyhow, bail, Context, Result};
use rand::rngs::StdRng;
use rand::Rng;
use serde_json::{json, Map, Value};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One kernel's numbers per repeat in redm and in its reference.
pub struct Comparison {
    /// What ran, with its sizes.
    pub kernel: String,
    /// A rate such as "updates/s", or "s" for durations.
    pub unit: &'static str,
    pub redm: Vec<f64>,
    /// The reference's name and numbers; None where redm is timed alone.
    pub reference: Option<(String, Vec<f64>)>,
    /// The table's notes column.
    pub notes: String,
    /// Further JSON fields (FLOP counts and rates).
    pub extra: Map<String, Value>,
}

impl Comparison {
    /// redm's median over the reference's (a speed-up for rates).
    pub fn ratio(&self) -> Option<f64> {
        self.reference.as_ref().map(|(_, r)| median(&self.redm) / median(r))
    }

    pub fn json(&self) -> Value {
        let mut m = Map::new();
        m.insert("kernel".into(), json!(self.kernel));
        m.insert("unit".into(), json!(self.unit));
        m.insert("redm".into(), json!(self.redm));
        m.insert("redm_median".into(), json!(median(&self.redm)));
        m.insert("reference".into(), json!(self.reference.as_ref().map(|(n, _)| n)));
        m.insert("reference_values".into(), json!(self.reference.as_ref().map(|(_, r)| r)));
        m.insert("reference_median".into(), json!(self.reference.as_ref().map(|(_, r)| median(r))));
        m.insert("ratio".into(), json!(self.ratio()));
        m.insert("notes".into(), json!(self.notes));
        m.extend(self.extra.clone());
        Value::Object(m)
    }
}

pub const TABLE_HEADER: &str = "| kernel | threads | redm | reference | redm / reference | notes |";

/// The rows as a markdown table (medians).
pub fn markdown_table(rows: &[Comparison], threads: usize) -> String {
    let mut md = format!("{TABLE_HEADER}\n|---|---|---|---|---|---|\n");
    for r in rows {
        let reference = match &r.reference {
            Some((name, x)) => format!("{} ({name})", number(median(x), r.unit)),
            None => "none (redm only)".into(),
        };
        let ratio = r.ratio().map_or("–".into(), |x| format!("{x:.2}"));
        md += &format!("| {} | {threads} | {} | {reference} | {ratio} | {} |\n", r.kernel, number(median(&r.redm), r.unit), r.notes);
    }
    md
}

fn number(x: f64, unit: &str) -> String {
    let digits = if x >= 1000.0 { 0 } else if x >= 10.0 { 1 } else { 2 };
    format!("{x:.digits$} {unit}")
}

/// Writes `bench_<name>.json` and `bench_<name>.md` into the run dir and prints the table.
pub fn report(dir: &RunDir, name: &str, rows: &[Comparison]) -> Result<()> {
    let threads = tch::get_num_threads() as usize;
    let rows_json: Vec<Value> = rows.iter().map(Comparison::json).collect();
    write_json(&dir.path.join(format!("bench_{name}.json")), &json!({"benchmark": name, "threads": threads, "rows": rows_json}))?;
    let md = markdown_table(rows, threads);
    std::fs::write(dir.path.join(format!("bench_{name}.md")), &md)?;
    println!("{md}\nwritten to {}", dir.path.display());
    Ok(())
}

/// Runs a reference script with the venv's Python and returns its last stdout line as JSON;
/// `threads` is passed as `--threads` (the bridge's plain loop has no torch to configure).
fn run_reference(script: &str, args: &[String], threads: Option<usize>) -> Result<Value> {
    let python = crate::gym::venv_python()?;
    let path = format!("{}/scripts/bench/{script}", env!("CARGO_MANIFEST_DIR"));
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(&path).args(args);
    if let Some(t) = threads {
        cmd.args(["--threads".to_string(), t.to_string()]);
    }
    let out = cmd.output().with_context(|| format!("running {} {path}", python.display()))?;
    if !out.status.success() {
        bail!("{path} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().ok_or_else(|| anyhow!("{path} printed nothing"))?;
    serde_json::from_str(line).with_context(|| format!("{path} output {line:?}"))
}

fn field<T: serde::de::DeserializeOwned>(v: &Value, key: &str) -> Result<T> {
    serde_json::from_value(v[key].clone()).with_context(|| format!("reference output lacks `{key}`: {v}"))
}

/// The references run on the CPU, so a comparison is only fair there.
fn cpu_only(device: Device) -> Result<()> {
    if device != Device::Cpu {
        bail!("this benchmark compares against CPU references; run it with --device cpu");
    }
    Ok(())
}

fn threads() -> usize {
    tch::get_num_threads() as usize
}

/// `work` units per call of `step`: units/s over `iters` calls, once per repeat, after `warmup`
/// calls (the references warm up as many).
fn rates(mut step: impl FnMut(), work: f64, iters: usize, repeats: usize, warmup: usize) -> Vec<f64> {
    for _ in 0..warmup {
        step();
    }
    (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..iters {
                step();
            }
            work * iters as f64 / t0.elapsed().as_secs_f64()
        })
        .collect()
}

/// The machine's fp32 matmul rate (GFLOP/s) per repeat: products of two 256x256 matrices, the
/// shape of a batch of 256 through a 256x256 layer, which is what SAC's update is made of.
pub fn matmul_gflops(repeats: usize) -> Vec<f64> {
    let n = 256;
    let a = Tensor::randn([n, n], (Kind::Float, Device::Cpu));
    let b = Tensor::randn([n, n], (Kind::Float, Device::Cpu));
    rates(|| drop(a.mm(&b)), 2.0 * (n * n * n) as f64 / 1e9, 500, repeats, 20)
}

/// How a stack of linear layers runs, for [`linear_flops`].
#[derive(Clone, Copy)]
enum Pass {
    Forward,
    /// Forward and backward: the input gradient of every layer but the first (of the first too
    /// when its input needs one), the weight gradients when the weights are trained.
    Backward { first_input_grad: bool, weight_grad: bool },
}

/// Matmul FLOPs of linear layers `(in, out)` (the first reads the input) on `batch` rows: 2·in·out
/// per row for the forward product and for each gradient product, so a trained hidden layer costs
/// 6·in·out·batch. Element-wise ops, biases and optimizer steps are not counted.
fn linear_flops(batch: i64, layers: &[(i64, i64)], pass: Pass) -> f64 {
    let products = |first: bool| match pass {
        Pass::Forward => 1,
        Pass::Backward { first_input_grad, weight_grad } => 1 + i64::from(!first || first_input_grad) + i64::from(weight_grad),
    };
    layers.iter().enumerate().map(|(i, &(fan_in, fan_out))| (2 * batch * fan_in * fan_out * products(i == 0)) as f64).sum()
}

fn chain(dims: &[i64]) -> Vec<(i64, i64)> {
    dims.windows(2).map(|w| (w[0], w[1])).collect()
}

/// Matmul FLOPs of one SAC update as redm runs it, averaged over the policy delay (per update one
/// critic step, one actor step and one temperature step):
/// - target: actor forward on s', both target critics forward;
/// - critic step: both critics forward + backward with weight gradients (the input needs none);
/// - actor step: actor forward + backward; both critics forward + backward for dQ/da only (their
///   weights are frozen there); the actor forward again for the temperature loss.
pub fn sac_update_flops(obs: i64, act: i64, hidden: &[i64], batch: i64) -> f64 {
    let last = hidden.last().copied().unwrap_or(obs);
    let mut actor = chain(&[&[obs], hidden].concat());
    actor.extend([(last, act), (last, act)]);
    let q = chain(&[&[obs + act], hidden, &[1]].concat());
    let fwd = |l: &[(i64, i64)]| linear_flops(batch, l, Pass::Forward);
    let train = |l: &[(i64, i64)]| linear_flops(batch, l, Pass::Backward { first_input_grad: false, weight_grad: true });
    let through = |l: &[(i64, i64)]| linear_flops(batch, l, Pass::Backward { first_input_grad: true, weight_grad: false });
    let target = fwd(&actor) + 2.0 * fwd(&q);
    let critic_step = 2.0 * train(&q);
    let actor_step = train(&actor) + 2.0 * through(&q) + fwd(&actor);
    target + critic_step + actor_step
}

/// Matmul FLOPs of one NLL step of a dynamics ensemble: every member forward + backward with
/// weight gradients, no input gradient for the first layer.
pub fn ensemble_step_flops(members: i64, input: i64, hidden: &[i64], output: i64, batch: i64) -> f64 {
    let layers = chain(&[&[input], hidden, &[output]].concat());
    members as f64 * linear_flops(batch, &layers, Pass::Backward { first_input_grad: false, weight_grad: true })
}

/// Notes and JSON fields of a FLOP-rate comparison: GFLOP/s reached by redm and the reference
/// (`flops` per call of the kernel, `redm` and `reference` calls/s) against the 256³ matmul rate
/// measured in the same run.
fn flop_rate(flops: f64, redm: f64, reference: f64, peak: &[f64], reference_peak: &[f64], unit: &str) -> (String, Map<String, Value>) {
    let p = median(peak);
    let (g_redm, g_ref) = (redm * flops / 1e9, reference * flops / 1e9);
    let notes = format!(
        "{:.3} GFLOP/{unit}; {g_redm:.1} / {g_ref:.1} GFLOP/s = {:.0} % / {:.0} % of the 256³ matmul rate ({p:.0} GFLOP/s)",
        flops / 1e9,
        100.0 * g_redm / p,
        100.0 * g_ref / p
    );
    let mut m = Map::new();
    m.insert(format!("flops_per_{unit}"), json!(flops));
    m.insert("matmul_gflops".into(), json!(peak));
    m.insert("matmul_gflops_reference".into(), json!(reference_peak));
    m.insert("redm_gflops".into(), json!(g_redm));
    m.insert("reference_gflops".into(), json!(g_ref));
    m.insert("redm_matmul_fraction".into(), json!(g_redm / p));
    m.insert("reference_matmul_fraction".into(), json!(g_ref / p));
    (notes, m)
}

/// Notes and JSON fields of the bound that matrix products put on any speed-up: the reference's
/// `gemm_ms` per call (torch.profiler self time of mm / addmm / bmm / baddbmm) against its whole
/// time per call at `reference` calls/s. With the same GEMM kernels (redm and PyTorch share
/// LibTorch's), no implementation of the same computation beats the reference by more than the
/// ratio of the two, however little else it spends.
fn gemm_bound(reference: f64, gemm_ms: f64, unit: &str) -> (String, Map<String, Value>) {
    let total_ms = 1e3 / reference;
    let bound = total_ms / gemm_ms;
    let notes = format!("the reference spends {gemm_ms:.2} of its {total_ms:.2} ms per {unit} in matrix products (profiler), so on the same GEMM kernels no implementation can be more than {bound:.2}x the reference");
    let mut m = Map::new();
    m.insert("reference_gemm_ms".into(), json!(gemm_ms));
    m.insert("reference_ms".into(), json!(total_ms));
    m.insert("speedup_bound".into(), json!(bound));
    (notes, m)
}

/// SAC update (batch 256, 256x256 MLPs, HalfCheetah dims) against `scripts/bench/sac_update.py`.
pub fn measure_sac_update(updates: usize, repeats: usize, device: Device) -> Result<Comparison> {
    cpu_only(device)?;
    let (o, a, n) = (17i64, 6i64, 10_000i64);
    let cfg = SacConfig::default();
    let mut agent = Sac::new(o, a, 1.0, &cfg, None, device)?;
    let mut buf = ReplayBuffer::new(n, o, a, device);
    let opts = (Kind::Float, device);
    buf.push(&Tensor::randn([n, o], opts), &(Tensor::rand([n, a], opts) * 2.0 - 1.0), &Tensor::randn([n], opts), &Tensor::randn([n, o], opts), &Tensor::zeros([n], opts), true);
    let redm = rates(|| { agent.update(&buf); }, 1.0, updates, repeats, updates.min(50));
    let peak = matmul_gflops(repeats);
    let py = run_reference("sac_update.py", &["--updates".into(), updates.to_string(), "--repeats".into(), repeats.to_string()], Some(threads()))?;
    let pytorch: Vec<f64> = field(&py, "updates_per_s")?;
    let flops = sac_update_flops(o, a, &cfg.hidden, cfg.batch_size);
    let (notes, mut extra) = flop_rate(flops, median(&redm), median(&pytorch), &peak, &field::<Vec<f64>>(&py, "matmul_gflops")?, "update");
    let (bound, bound_extra) = gemm_bound(median(&pytorch), field(&py, "gemm_ms")?, "update");
    extra.extend(bound_extra);
    Ok(Comparison {
        kernel: "SAC update, batch 256, 256x256, obs 17 / act 6".into(),
        unit: "updates/s",
        redm,
        reference: Some(("eager PyTorch, CleanRL-style".into(), pytorch)),
        notes: format!("{notes}; the reference also takes the critics' weight gradients in the actor step (CleanRL), uncounted; {bound}"),
        extra,
    })
}

/// 10,000 random transitions in episodes of 100, so that sampled windows span episode starts.
fn episode_buffer(o: i64, a: i64, device: Device) -> ReplayBuffer {
    let (n, len) = (10_000, 100);
    let opts = (Kind::Float, device);
    let mut buf = ReplayBuffer::new(n, o, a, device);
    for _ in 0..n / len {
        buf.push(&Tensor::randn([len, o], opts), &(Tensor::rand([len, a], opts) * 2.0 - 1.0), &Tensor::randn([len], opts), &Tensor::randn([len, o], opts), &Tensor::zeros([len], opts), true);
    }
    buf
}

fn encoder_label(e: &EncoderConfig) -> String {
    match e.kind {
        EncoderKind::Transformer => format!("Transformer (K {}, d {}, {} heads, {} block{}, z {})", e.context_len, e.d_model, e.heads, e.layers, if e.layers == 1 { "" } else { "s" }, e.z_dim),
        EncoderKind::Gru => format!("GRU (K {}, hidden {}, z {})", e.context_len, e.gru_hidden, e.z_dim),
    }
}

/// Context-SAC update (default encoder sizes, Transformer and GRU) on InvertedPendulum and
/// HalfCheetah dims against `scripts/bench/context_sac.py`.
pub fn measure_context_sac(updates: usize, repeats: usize, device: Device) -> Result<Vec<Comparison>> {
    cpu_only(device)?;
    let configs: Vec<(Task, EncoderConfig)> = [Task::InvertedPendulum, Task::HalfCheetah]
        .into_iter()
        .flat_map(|t| [EncoderKind::Transformer, EncoderKind::Gru].map(|kind| (t, EncoderConfig { kind, ..Default::default() })))
        .collect();
    let mut redm = Vec::new();
    for (task, enc) in &configs {
        let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
        let mut sac = Sac::new(o, a, task.action_bound(), &SacConfig::default(), Some(enc), device)?;
        let buf = episode_buffer(o, a, device);
        redm.push(rates(|| { sac.update(&buf); }, 1.0, updates, repeats, updates.min(20)));
    }
    let spec: Vec<Value> = configs.iter().map(|(t, e)| json!({"obs": t.obs_dim(), "act": t.act_dim(), "bound": t.action_bound(), "encoder": e})).collect();
    let py = run_reference("context_sac.py", &["--spec".into(), json!(spec).to_string(), "--updates".into(), updates.to_string(), "--repeats".into(), repeats.to_string()], Some(threads()))?;
    let pytorch: Vec<Vec<f64>> = field(&py, "updates_per_s")?;
    let gemm: Vec<f64> = field(&py, "gemm_ms")?;
    if pytorch.len() != configs.len() || gemm.len() != configs.len() {
        bail!("context_sac.py returned {} configs, expected {}", pytorch.len(), configs.len());
    }
    Ok(configs
        .iter()
        .zip(redm)
        .zip(pytorch.into_iter().zip(gemm))
        .map(|(((task, enc), redm), (py, gemm_ms))| {
            let (bound, extra) = gemm_bound(median(&py), gemm_ms, "update");
            Comparison {
                kernel: format!("context-SAC update, {} encoder, batch 256, 256x256, {task} obs {} / act {}", encoder_label(enc), task.obs_dim(), task.act_dim()),
                unit: "updates/s",
                redm,
                reference: Some(("eager PyTorch, same architecture and update".into(), py)),
                notes: format!(
                    "encoder trained by the critic loss, Polyak target encoder, actor reads z detached{}; {bound}",
                    if enc.kind == EncoderKind::Transformer { ", last block computes the readout only" } else { "" }
                ),
                extra,
            }
        })
        .collect())
}

/// One PPO epoch's data collection of model generation (Algorithm 2): `generate_candidate` with
/// `e_model = epochs` and no PPO update, against `scripts/bench/generation.py`; redm is also timed
/// with the configured PPO update (notes and JSON).
pub fn measure_generation(config: &Config, epochs: usize, repeats: usize, device: Device) -> Result<Comparison> {
    cpu_only(device)?;
    let task = config.run.task;
    let cfg = &config.redm;
    if task != Task::InvertedPendulum || cfg.objective != Objective::Eq3 || cfg.ablation != Ablation::None {
        bail!("the generation reference implements Eq. 3 on inverted-pendulum without ablation (got {task}, {:?}, {:?})", cfg.objective, cfg.ablation);
    }
    let sac = new_policy(config, device)?;
    let mut collect = RedmConfig { e_model: 1, ..cfg.clone() };
    collect.generator.update_epochs = 0;
    generate_candidate(task, &collect, &sac, None, device)?;
    collect.e_model = epochs;
    let full = RedmConfig { e_model: epochs, ..cfg.clone() };
    let states = (epochs as i64 * cfg.generation_rollouts * cfg.horizon) as f64;
    let (mut redm, mut with_update) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        for (c, out) in [(&collect, &mut redm), (&full, &mut with_update)] {
            let t0 = Instant::now();
            generate_candidate(task, c, &sac, None, device)?;
            out.push(states / t0.elapsed().as_secs_f64());
        }
    }
    let (lo, hi) = task.state_bounds();
    let spec = json!({"obs": task.obs_dim(), "act": task.act_dim(), "bound": task.action_bound(), "lo": lo, "hi": hi, "redm": cfg,
        "encoder": config.encoder, "actor_hidden": config.sac.hidden, "epochs": epochs, "repeats": repeats});
    let py = run_reference("generation.py", &["--spec".into(), spec.to_string()], Some(threads()))?;
    let pytorch: Vec<f64> = field(&py, "states_per_s")?;
    let g = &cfg.generator;
    let update_share = 1.0 - median(&with_update) / median(&redm);
    let mut extra = Map::new();
    extra.insert("redm_with_ppo_update".into(), json!(with_update));
    extra.insert("redm_with_ppo_update_median".into(), json!(median(&with_update)));
    extra.insert("model_steps_per_state".into(), json!(cfg.planner_trajectories * cfg.planner_horizon + cfg.rc_samples * cfg.rc_horizon + 1));
    Ok(Comparison {
        kernel: format!(
            "generation epoch data collection, {task}: {} rollouts x H {} in a fresh 2x{} candidate, r^e from N {} x {}-step random branches, r^c, {} policy",
            cfg.generation_rollouts,
            cfg.horizon,
            cfg.model_hidden.first().copied().unwrap_or(0),
            cfg.planner_trajectories,
            cfg.planner_horizon,
            encoder_label(&config.encoder)
        ),
        unit: "states/s",
        redm,
        reference: Some(("eager PyTorch, same rollouts and planner".into(), pytorch)),
        notes: format!(
            "{epochs} epoch(s) per repeat, fresh candidate each; with the PPO update ({} x {} minibatches) redm makes {:.0} states/s (update {:.0} % of the epoch)",
            g.update_epochs,
            g.minibatches,
            median(&with_update),
            100.0 * update_share
        ),
        extra,
    })
}

/// NLL training of a 7 x 4x200 swish ensemble (HalfCheetah dims, batch 256, Adam) against
/// `scripts/bench/ensemble.py`, samples/s (a sample is one batch row, seen by every member).
pub fn measure_ensemble(steps: usize, repeats: usize, device: Device) -> Result<Comparison> {
    cpu_only(device)?;
    let cfg = DynamicsConfig::default();
    let (o, a, n) = (17i64, 6i64, 50_000i64);
    let model = GaussianEnsemble::new(o, a, &cfg, device)?;
    let mut opt = crate::optim::Adam::for_stores(&[&model.vs], crate::optim::AdamConfig::lr(cfg.lr))?;
    let opts = (Kind::Float, device);
    let out = o + i64::from(cfg.predict_reward);
    let (obs, act, target) = (Tensor::randn([n, o], opts), Tensor::rand([n, a], opts) * 2.0 - 1.0, Tensor::randn([n, out], opts));
    let (e, b) = (cfg.members, cfg.batch_size);
    // As an iteration of `GaussianEnsemble::fit`: gather E x B rows, one Adam step, read the loss.
    let step = || {
        let idx = Tensor::randint(n, [e * b], (Kind::Int64, device));
        let shape = |t: &Tensor| t.index_select(0, &idx).view([e, b, -1]);
        let loss = model.nll_loss(&shape(&obs), &shape(&act), &shape(&target));
        opt.backward_step(&loss);
        let _ = f64::try_from(&loss);
    };
    let redm = rates(step, b as f64, steps, repeats, steps.min(10));
    let peak = matmul_gflops(repeats);
    let mut args: Vec<String> = [("--obs", o.to_string()), ("--act", a.to_string()), ("--members", e.to_string()), ("--batch", b.to_string()), ("--lr", cfg.lr.to_string()), ("--steps", steps.to_string()), ("--repeats", repeats.to_string())]
        .into_iter()
        .flat_map(|(k, v)| [k.to_string(), v])
        .collect();
    args.push("--hidden".into());
    args.extend(cfg.hidden.iter().map(i64::to_string));
    args.push("--weight-decay".into());
    args.extend(cfg.weight_decay.iter().map(f64::to_string));
    let py = run_reference("ensemble.py", &args, Some(threads()))?;
    let pytorch: Vec<f64> = field(&py, "samples_per_s")?;
    let flops = ensemble_step_flops(e, o + a, &cfg.hidden, 2 * out, b);
    let per_step = |samples: &[f64]| median(samples) / b as f64;
    let (notes, mut extra) = flop_rate(flops, per_step(&redm), per_step(&pytorch), &peak, &field::<Vec<f64>>(&py, "matmul_gflops")?, "step");
    let (bound, bound_extra) = gemm_bound(per_step(&pytorch), field(&py, "gemm_ms")?, "step");
    extra.extend(bound_extra);
    let notes = format!("{notes}; {bound}");
    Ok(Comparison {
        kernel: format!("ensemble NLL step, {e} members x {}x{} swish, obs {o} / act {a}, batch {b}, Adam", cfg.hidden.len(), cfg.hidden.first().copied().unwrap_or(0)),
        unit: "samples/s",
        redm,
        reference: Some(("eager PyTorch, OfflineRL-Kit loss".into(), pytorch)),
        notes,
        extra,
    })
}

/// Bridge env steps/s against a plain Python loop (`scripts/bench/bridge.py`) on the same env.
pub fn measure_bridge(task: Task, param: f64, steps: usize, repeats: usize, rng: &mut StdRng, seed: u64) -> Result<Comparison> {
    let mut env = GymEnv::for_task(task, Some(param))?;
    let b = task.action_bound() as f32;
    let actions: Vec<Vec<f32>> = (0..steps).map(|_| (0..task.act_dim()).map(|_| rng.random_range(-b..=b)).collect()).collect();
    let mut redm = Vec::new();
    for r in 0..repeats {
        env.reset(Some(seed + r as u64))?;
        let t0 = Instant::now();
        for a in &actions {
            if env.step(a)?.done() {
                env.reset(None)?;
            }
        }
        redm.push(steps as f64 / t0.elapsed().as_secs_f64());
    }
    let py = run_reference(
        "bridge.py",
        &["--env-id".into(), task.gym_id().into(), "--param-name".into(), task.param().name.into(), "--param".into(), param.to_string(), "--steps".into(), steps.to_string(), "--repeats".into(), repeats.to_string(), "--seed".into(), seed.to_string()],
        None,
    )?;
    Ok(Comparison {
        kernel: format!("env steps through the pyo3 bridge, {} {}={param}", task.gym_id(), task.param().name),
        unit: "steps/s",
        redm,
        reference: Some(("plain Python loop".into(), field(&py, "steps_per_s")?)),
        notes: format!("{steps} steps per repeat, actions drawn up front in both"),
        extra: Map::new(),
    })
}

/// One ReDM iteration from scratch (a fresh policy and buffer): `generate_candidate`, then
/// `optimize_policy` on that candidate, seconds. redm only; no real-env evaluation or checkpoint.
pub fn measure_iteration(config: &Config, repeats: usize, device: Device) -> Result<Vec<Comparison>> {
    let task = config.run.task;
    let cfg = &config.redm;
    let (mut generation, mut policy) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let mut sac = new_policy(config, device)?;
        let mut buffer = ReplayBuffer::new(cfg.buffer_size, task.obs_dim() as i64, task.act_dim() as i64, device);
        let t0 = Instant::now();
        let (model, _) = generate_candidate(task, cfg, &sac, None, device)?;
        generation.push(t0.elapsed().as_secs_f64());
        let candidates = GaussianEnsemble::stack(&[&model])?;
        let t1 = Instant::now();
        optimize_policy(task, cfg, &mut sac, &mut buffer, &candidates, device)?;
        policy.push(t1.elapsed().as_secs_f64());
    }
    let total: Vec<f64> = generation.iter().zip(&policy).map(|(g, p)| g + p).collect();
    let row = |kernel: String, redm: Vec<f64>, notes: String| Comparison { kernel, unit: "s", redm, reference: None, notes, extra: Map::new() };
    Ok(vec![
        row(format!("ReDM iteration 1, {task}: generate one candidate (E_model {})", cfg.e_model), generation, format!("{} PPO epochs of {} rollouts x H {}", cfg.e_model, cfg.generation_rollouts, cfg.horizon)),
        row(
            format!("ReDM iteration 1, {task}: optimise the policy (E_policy {})", cfg.e_policy),
            policy,
            format!("{} epochs of {} rollouts + {} context-SAC updates", cfg.e_policy, cfg.policy_rollouts, cfg.sac_updates_per_epoch),
        ),
        row(format!("ReDM iteration 1, {task}: total"), total, "no PyTorch reference; without the real-env evaluation and the checkpoint".into()),
    ])
}

/// `redm bench all`: the comparisons and the ReDM iteration with their default sizes, each
/// benchmark's files and one combined `bench_all.md` / `bench_all.json` in `dir`.
/// `config` configures generation, the iteration and the bridge's task and parameter.
pub fn all(config: &Config, rng: &mut StdRng, device: Device, dir: &RunDir) -> Result<()> {
    let mut rows = Vec::new();
    let mut run = |name: &str, r: Vec<Comparison>| -> Result<()> {
        report(dir, name, &r)?;
        rows.extend(r);
        Ok(())
    };
    run("sac", vec![measure_sac_update(500, 3, device)?])?;
    run("context_sac", measure_context_sac(100, 3, device)?)?;
    run("generation", vec![measure_generation(config, 3, 3, device)?])?;
    run("ensemble", vec![measure_ensemble(100, 3, device)?])?;
    let task = config.run.task;
    run("bridge", vec![measure_bridge(task, config.run.param.unwrap_or(task.param().default), 20_000, 3, rng, config.run.seed)?])?;
    run("iteration", measure_iteration(config, 1, device)?)?;
    report(dir, "all", &rows)
}

/// A size that `redm bench scaling` varies.
#[derive(Clone, Copy, Debug)]
enum Knob {
    Planner,
    Horizon,
    Context,
    Models,
    Batch,
}

impl Knob {
    const ALL: [Knob; 5] = [Knob::Planner, Knob::Horizon, Knob::Context, Knob::Models, Knob::Batch];

    fn name(self) -> &'static str {
        match self {
            Knob::Planner => "N (planner trajectories)",
            Knob::Horizon => "H (rollout horizon)",
            Knob::Context => "K (context length)",
            Knob::Models => "candidate models",
            Knob::Batch => "rollout batch (generation; policy = 2x)",
        }
    }

    fn values(self) -> &'static [i64] {
        match self {
            Knob::Planner => &[10, 25, 50, 100],
            Knob::Horizon => &[10, 20, 40],
            Knob::Context => &[2, 5, 10, 20],
            Knob::Models => &[1, 5, 10, 25],
            Knob::Batch => &[32, 64, 128],
        }
    }

    /// The value in `c`: candidate models are not a config key; iteration 1 has one.
    fn get(self, c: &Config) -> i64 {
        match self {
            Knob::Planner => c.redm.planner_trajectories,
            Knob::Horizon => c.redm.horizon,
            Knob::Context => c.encoder.context_len,
            Knob::Models => 1,
            Knob::Batch => c.redm.generation_rollouts,
        }
    }

    fn set(self, c: &mut Config, v: i64) {
        match self {
            Knob::Planner => c.redm.planner_trajectories = v,
            Knob::Horizon => c.redm.horizon = v,
            Knob::Context => c.encoder.context_len = v,
            Knob::Models => {}
            Knob::Batch => {
                c.redm.policy_rollouts = c.redm.policy_rollouts * v / c.redm.generation_rollouts;
                c.redm.generation_rollouts = v;
            }
        }
    }
}

/// Median seconds of one generation epoch (with its PPO update) and of one policy epoch (rollouts
/// in `models` stacked fresh candidates, then the SAC updates) under `config`.
fn epoch_seconds(config: &Config, models: i64, repeats: usize, device: Device) -> Result<(f64, f64)> {
    let task = config.run.task;
    let mut sac = new_policy(config, device)?;
    let generation = RedmConfig { e_model: 1, ..config.redm.clone() };
    let policy = RedmConfig { e_policy: 1, ..config.redm.clone() };
    let candidates: Vec<GaussianEnsemble> = (0..models).map(|_| new_candidate(task, &config.redm, device)).collect::<Result<_>>()?;
    let stacked = GaussianEnsemble::stack(&candidates.iter().collect::<Vec<_>>())?;
    let (mut g, mut p) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let t0 = Instant::now();
        generate_candidate(task, &generation, &sac, None, device)?;
        g.push(t0.elapsed().as_secs_f64());
        let mut buffer = ReplayBuffer::new(config.redm.buffer_size, task.obs_dim() as i64, task.act_dim() as i64, device);
        let t1 = Instant::now();
        optimize_policy(task, &policy, &mut sac, &mut buffer, &stacked, device)?;
        p.push(t1.elapsed().as_secs_f64());
    }
    Ok((median(&g), median(&p)))
}

/// `redm bench scaling`: one generation epoch and one policy epoch as N, H, K, the number of
/// candidate models and the rollout batch vary one at a time around `config`; writes
/// `scaling.csv`, `scaling.md` and two plots (seconds against the multiple of the default).
pub fn scaling(config: &Config, repeats: usize, device: Device, dir: &RunDir) -> Result<()> {
    // Warm-up: the first epochs pay one-time allocations.
    epoch_seconds(config, 1, 1, device)?;
    let mut csv = String::from("parameter,value,default,generation_epoch_s,policy_epoch_s\n");
    let mut md = format!(
        "One generation epoch (rollouts, r^c and r^e, PPO update) and one policy epoch (rollouts + {} SAC updates) of ReDM on {}, {} thread(s), median of {repeats}; one size varied at a time.\n\n| parameter | value | default | generation epoch (s) | policy epoch (s) |\n|---|---|---|---|---|\n",
        config.redm.sac_updates_per_epoch,
        config.run.task,
        threads()
    );
    let (mut gen_series, mut pol_series) = (Vec::new(), Vec::new());
    for knob in Knob::ALL {
        let default = knob.get(config);
        let (mut x, mut gs, mut ps) = (Vec::new(), Vec::new(), Vec::new());
        for &v in knob.values() {
            let mut c = config.clone();
            knob.set(&mut c, v);
            let models = if matches!(knob, Knob::Models) { v } else { 1 };
            let (g, p) = epoch_seconds(&c, models, repeats, device)?;
            eprintln!("scaling {}: {v} -> generation {g:.3} s, policy {p:.3} s", knob.name());
            csv += &format!("{},{v},{default},{g},{p}\n", knob.name());
            md += &format!("| {} | {v} | {default} | {g:.3} | {p:.3} |\n", knob.name());
            x.push(v as f64 / default as f64);
            gs.push(g);
            ps.push(p);
        }
        gen_series.push(json!({"label": knob.name(), "x": x, "y": gs}));
        pol_series.push(json!({"label": knob.name(), "x": x, "y": ps}));
    }
    std::fs::write(dir.path.join("scaling.csv"), &csv)?;
    std::fs::write(dir.path.join("scaling.md"), &md)?;
    let plots = dir.path.join("plots");
    for (what, series) in [("generation", gen_series), ("policy", pol_series)] {
        let spec = json!({"title": format!("ReDM {what} epoch, {}", config.run.task), "xlabel": "value / default", "ylabel": "seconds per epoch", "logx": true, "series": series});
        crate::run::plot(&spec, &plots.join(format!("scaling_{what}.png")))?;
    }
    println!("{md}\nwritten to {}", dir.path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documented count: 6·in·out·batch for a trained hidden layer, 4 for a trained first
    /// layer, 2 for a forward; SAC's update at HalfCheetah dims is about 0.62 GFLOP.
    #[test]
    fn flop_counts() {
        assert_eq!(linear_flops(10, &[(3, 4), (4, 5)], Pass::Backward { first_input_grad: false, weight_grad: true }), (4 * 10 * 12 + 6 * 10 * 20) as f64);
        assert_eq!(linear_flops(10, &[(3, 4)], Pass::Forward), 240.0);
        assert_eq!(linear_flops(10, &[(3, 4)], Pass::Backward { first_input_grad: true, weight_grad: false }), 480.0);
        let sac = sac_update_flops(17, 6, &[256, 256], 256);
        assert!((sac / 1e9 - 0.619).abs() < 0.001, "{sac}");
        assert_eq!(ensemble_step_flops(2, 3, &[4], 5, 10), 2.0 * (4.0 * 10.0 * 12.0 + 6.0 * 10.0 * 20.0));
    }
}
