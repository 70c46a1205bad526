//! `redm bench`: redm's kernels side by side with a reference doing the same work in the same
//! invocation (never timed tests). Each benchmark writes JSON + a markdown table to its run dir.

use crate::gym::{Env, GymEnv};
use crate::run::{write_json, RunDir};
use crate::tasks::Task;
use anyhow::{anyhow, bail, Context, Result};
use rand::rngs::StdRng;
use rand::Rng;
use std::time::Instant;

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

/// Runs a reference script with the venv's Python and returns its last stdout line as JSON.
fn run_reference(script: &str, args: &[String]) -> Result<serde_json::Value> {
    let python = crate::gym::venv_python()?;
    let path = format!("{}/scripts/bench/{script}", env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(&python)
        .arg(&path)
        .args(args)
        .output()
        .with_context(|| format!("running {} {path}", python.display()))?;
    if !out.status.success() {
        bail!("{path} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().ok_or_else(|| anyhow!("{path} printed nothing"))?;
    serde_json::from_str(line).with_context(|| format!("{path} output {line:?}"))
}

/// Writes a benchmark's JSON and one-row markdown table into the run dir and prints the table.
fn report(dir: &RunDir, name: &str, json: serde_json::Value, header: &str, row: &str) -> Result<()> {
    write_json(&dir.path.join(format!("bench_{name}.json")), &json)?;
    let cols = header.matches('|').count() - 1;
    let md = format!("{header}\n|{}\n{row}\n", "---|".repeat(cols));
    std::fs::write(dir.path.join(format!("bench_{name}.md")), &md)?;
    println!("{md}\nwritten to {}", dir.path.display());
    Ok(())
}

/// Median updates/s of redm's SAC update and of the eager-PyTorch reference
/// (`scripts/bench/sac_update.py`), batch 256, 256x256 MLPs, HalfCheetah dims, same thread count.
pub struct SacUpdateRates {
    pub threads: usize,
    pub redm: Vec<f64>,
    pub pytorch: Vec<f64>,
}

impl SacUpdateRates {
    pub fn ratio(&self) -> f64 {
        median(&self.redm) / median(&self.pytorch)
    }

    pub fn markdown_row(&self) -> String {
        format!("| SAC update, batch 256, 256x256, obs 17 / act 6 | {} | {:.1} | {:.1} | {:.2} |", self.threads, median(&self.redm), median(&self.pytorch), self.ratio())
    }

    pub const MARKDOWN_HEADER: &'static str = "| kernel | threads | redm (updates/s) | eager PyTorch (updates/s) | ratio |";
}

pub fn measure_sac_update(updates: usize, repeats: usize, device: tch::Device) -> Result<SacUpdateRates> {
    use crate::rl::buffer::ReplayBuffer;
    use crate::rl::sac::{Sac, SacConfig};
    use tch::{Kind, Tensor};
    let threads = tch::get_num_threads() as usize;
    let (o, a, n) = (17i64, 6i64, 10_000i64);
    let mut agent = Sac::new(o, a, 1.0, &SacConfig::default(), None, device)?;
    let mut buf = ReplayBuffer::new(n, o, a, device);
    let opts = (Kind::Float, device);
    buf.push(&Tensor::randn([n, o], opts), &(Tensor::rand([n, a], opts) * 2.0 - 1.0), &Tensor::randn([n], opts), &Tensor::randn([n, o], opts), &Tensor::zeros([n], opts), true);
    for _ in 0..50 {
        agent.update(&buf);
    }
    let mut rates = Vec::new();
    for _ in 0..repeats {
        let t0 = Instant::now();
        for _ in 0..updates {
            agent.update(&buf);
        }
        rates.push(updates as f64 / t0.elapsed().as_secs_f64());
    }
    let py = run_reference("sac_update.py", &["--updates".into(), updates.to_string(), "--repeats".into(), repeats.to_string(), "--threads".into(), threads.to_string()])?;
    Ok(SacUpdateRates { threads, redm: rates, pytorch: serde_json::from_value(py["updates_per_s"].clone())? })
}

/// `redm bench sac`.
pub fn sac(updates: usize, repeats: usize, device: tch::Device, dir: &RunDir) -> Result<()> {
    let r = measure_sac_update(updates, repeats, device)?;
    let json = serde_json::json!({"benchmark": "sac_update", "threads": r.threads, "batch": 256, "hidden": [256, 256], "obs": 17, "act": 6,
        "redm_updates_per_s": r.redm, "pytorch_updates_per_s": r.pytorch, "redm_median": median(&r.redm), "pytorch_median": median(&r.pytorch), "ratio": r.ratio()});
    report(dir, "sac", json, SacUpdateRates::MARKDOWN_HEADER, &r.markdown_row())
}

/// Bridge env steps/s against a plain Python loop (`scripts/bench/bridge.py`) on the same env.
pub fn bridge(task: Task, param: f64, steps: usize, repeats: usize, rng: &mut StdRng, seed: u64, dir: &RunDir) -> Result<()> {
    let mut env = GymEnv::for_task(task, Some(param))?;
    let b = task.action_bound() as f32;
    let actions: Vec<Vec<f32>> =
        (0..steps).map(|_| (0..task.act_dim()).map(|_| rng.random_range(-b..=b)).collect()).collect();
    let mut redm_rates = Vec::new();
    for r in 0..repeats {
        env.reset(Some(seed + r as u64))?;
        let t0 = Instant::now();
        for a in &actions {
            if env.step(a)?.done() {
                env.reset(None)?;
            }
        }
        redm_rates.push(steps as f64 / t0.elapsed().as_secs_f64());
    }

    let py = run_reference(
        "bridge.py",
        &["--env-id".into(), task.gym_id().into(), "--param-name".into(), task.param().name.into(), "--param".into(), param.to_string(), "--steps".into(), steps.to_string(), "--repeats".into(), repeats.to_string(), "--seed".into(), seed.to_string()],
    )?;
    let py_rates: Vec<f64> = serde_json::from_value(py["steps_per_s"].clone())?;
    let (redm, py) = (median(&redm_rates), median(&py_rates));
    let json = serde_json::json!({"benchmark": "bridge", "env": task.gym_id(), "param": param, "steps": steps, "repeats": repeats,
        "redm_steps_per_s": redm_rates, "python_steps_per_s": py_rates, "redm_median": redm, "python_median": py, "ratio": redm / py});
    report(dir, "bridge", json, "| env | steps x repeats | redm bridge (steps/s) | plain Python loop (steps/s) | ratio |", &format!("| {} | {steps} x {repeats} | {redm:.0} | {py:.0} | {:.3} |", task.gym_id(), redm / py))
}
