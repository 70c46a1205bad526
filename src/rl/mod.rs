//! Learners: SAC for the (context-conditioned) adaptive policy, PPO for candidate-model
//! generation, TD3+BC for ReDM-o's planner and offline baseline, and their replay buffer.

pub mod buffer;
pub mod ppo;
pub mod sac;
pub mod td3bc;

use crate::eval::EvalResult;
use crate::tasks::Task;
use tch::Device;
use crate::record;
use crate::run::MetricsWriter;
use anyhow::{bail, Result};
use serde::Serialize;
use std::time::Instant;

/// What an online run (SAC or PPO through the bridge) trains on and how it is evaluated.
#[derive(Clone, Debug)]
pub struct OnlineSpec {
    pub task: Task,
    pub param: Option<f64>,
    pub total_steps: i64,
    /// Evaluate the deterministic policy every this many env steps (and at the end).
    pub eval_every: i64,
    pub eval_episodes: usize,
    /// Return whose first crossing is reported as `steps_to_threshold`.
    pub threshold: Option<f64>,
    pub seed: u64,
    pub device: Device,
}

/// Result of an online run.
#[derive(Clone, Debug, Serialize)]
pub struct OnlineReport {
    pub env_steps: i64,
    pub final_eval_mean: f64,
    pub final_eval_std: f64,
    pub best_eval_mean: f64,
    /// First evaluation step whose mean return reached the threshold (if given and reached).
    pub steps_to_threshold: Option<i64>,
    pub wall_s: f64,
    pub updates_per_s: f64,
}

impl OnlineReport {
    pub fn new() -> OnlineReport {
        OnlineReport { env_steps: 0, final_eval_mean: f64::NAN, final_eval_std: f64::NAN, best_eval_mean: f64::NEG_INFINITY, steps_to_threshold: None, wall_s: 0.0, updates_per_s: 0.0 }
    }
}

impl Default for OnlineReport {
    fn default() -> Self {
        OnlineReport::new()
    }
}

/// Records one evaluation in the metrics and the report.
pub fn log_eval(metrics: &mut MetricsWriter, report: &mut OnlineReport, res: &EvalResult, threshold: Option<f64>, start: Instant, updates: usize) -> Result<()> {
    report.final_eval_mean = res.mean;
    report.final_eval_std = res.std;
    report.best_eval_mean = report.best_eval_mean.max(res.mean);
    if report.steps_to_threshold.is_none() && threshold.is_some_and(|t| res.mean >= t) {
        report.steps_to_threshold = Some(report.env_steps);
    }
    let wall = start.elapsed().as_secs_f64();
    metrics.log("eval", &record! {"env_step" => report.env_steps, "eval_return_mean" => res.mean, "eval_return_std" => res.std, "wall_s" => wall, "updates" => updates})
}


/// Stops a learner whose `name` (a loss) is NaN or infinite, at `at` (e.g. "iteration 7"): the
/// training diverged, and going on would only write NaN metrics and policies. Checkpoints written
/// before stay as they are.
pub fn ensure_finite(name: &str, value: f64, at: &str) -> Result<()> {
    if !value.is_finite() {
        bail!("{at}: {name} = {value}: the training diverged (a model, the policy or the critics produced NaN or inf); nothing of {at} was kept, the last checkpoint is the one before it");
    }
    Ok(())
}
