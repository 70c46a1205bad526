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

    let python = crate::gym::venv_python()?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/bench/bridge.py");
    let out = std::process::Command::new(&python)
        .args([script, "--env-id", task.gym_id(), "--param-name", task.param().name])
        .args(["--param", &param.to_string(), "--steps", &steps.to_string()])
        .args(["--repeats", &repeats.to_string(), "--seed", &seed.to_string()])
        .env("OMP_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("running {} {script}", python.display()))?;
    if !out.status.success() {
        bail!("{script} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().ok_or_else(|| anyhow!("{script} printed nothing"))?;
    let parsed: serde_json::Value = serde_json::from_str(line).with_context(|| format!("{script} output {line:?}"))?;
    let py_rates: Vec<f64> = serde_json::from_value(parsed["steps_per_s"].clone())?;

    let (redm, py) = (median(&redm_rates), median(&py_rates));
    let report = serde_json::json!({
        "benchmark": "bridge",
        "env": task.gym_id(),
        "param": param,
        "steps": steps,
        "repeats": repeats,
        "redm_steps_per_s": redm_rates,
        "python_steps_per_s": py_rates,
        "redm_median": redm,
        "python_median": py,
        "ratio": redm / py,
    });
    write_json(&dir.path.join("bench_bridge.json"), &report)?;
    let md = format!(
        "| env | steps x repeats | redm bridge (steps/s) | plain Python loop (steps/s) | ratio |\n|---|---|---|---|---|\n| {} | {steps} x {repeats} | {redm:.0} | {py:.0} | {:.3} |\n",
        task.gym_id(),
        redm / py
    );
    std::fs::write(dir.path.join("bench_bridge.md"), &md)?;
    println!("{md}");
    println!("written to {}", dir.path.display());
    Ok(())
}
