//! Evaluation of a policy in a real environment: returns per episode, mean and standard deviation.

use crate::encoder::{transition_features, ContextWindow};
use crate::gym::Env;
use crate::rl::sac::Sac;
use crate::tasks::Task;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{Device, Kind, Tensor};
use rand::rngs::StdRng;
use rand::Rng;
use serde::Serialize;

/// Anything that acts in a real environment, one observation at a time.
pub trait Actor {
    /// Starts a new episode (context-based policies clear their history here).
    fn reset(&mut self) {}
    fn act(&mut self, obs: &[f32]) -> Vec<f32>;
}

/// Policies that `redm eval` can run.
pub enum Policy {
    /// Uniform actions in [-bound, bound]^act_dim (the paper's "random policy" baseline).
    Random { act_dim: usize, bound: f64, rng: StdRng },
}

impl Actor for Policy {
    fn act(&mut self, _obs: &[f32]) -> Vec<f32> {
        match self {
            Policy::Random { act_dim, bound, rng } => {
                (0..*act_dim).map(|_| rng.random_range(-*bound..=*bound) as f32).collect()
            }
        }
    }
}

/// What computes the adaptive policy's action: redm's own networks, or an exported TorchScript
/// module (`export/policy.pt`, see [`crate::export`]).
pub enum PolicyBackend<'a> {
    Sac(&'a Sac),
    TorchScript { module: tch::CModule, context_len: i64, act_dim: i64 },
}

impl PolicyBackend<'_> {
    fn context_len(&self) -> i64 {
        match self {
            PolicyBackend::Sac(s) => s.context_len,
            PolicyBackend::TorchScript { context_len, .. } => *context_len,
        }
    }
}

/// The adaptive policy acting in a real environment: it keeps the rolling window of the last K
/// transitions it has seen (the run-time context c_t of Eq. 1) and records them.
pub struct ContextActor<'a> {
    pub backend: PolicyBackend<'a>,
    pub device: Device,
    /// Only for the Sac backend (the TorchScript module is deterministic).
    pub deterministic: bool,
    win: ContextWindow,
    last: Option<(Vec<f32>, Vec<f32>)>,
    /// (s, a, s') of every step whose successor was observed.
    pub transitions: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
    feature_dim: i64,
}

impl<'a> ContextActor<'a> {
    pub fn new(sac: &'a Sac, task: Task, device: Device) -> ContextActor<'a> {
        ContextActor::with_backend(PolicyBackend::Sac(sac), task, device)
    }

    pub fn with_backend(backend: PolicyBackend<'a>, task: Task, device: Device) -> ContextActor<'a> {
        let f = 2 * task.obs_dim() as i64 + task.act_dim() as i64;
        let win = ContextWindow::new(1, backend.context_len(), f, device);
        ContextActor { backend, device, deterministic: true, win, last: None, transitions: vec![], feature_dim: f }
    }

    /// Loads `policy.pt` with its `policy.json` (written by `redm export`).
    pub fn from_torchscript(path: &Path, task: Task, device: Device) -> Result<ContextActor<'static>> {
        if !path.is_file() {
            bail!("{}: no such policy file (`redm export` writes <run dir>/export/policy.pt; --policy also takes the run directory itself)", path.display());
        }
        let json_path = path.with_file_name("policy.json");
        let spec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json_path).with_context(|| format!("reading {} (written next to policy.pt by redm export)", json_path.display()))?)
            .with_context(|| format!("{}: not JSON", json_path.display()))?;
        if spec["task"].as_str() != Some(task.name()) {
            bail!("{}: policy was trained for task {}, not {task}", path.display(), spec["task"]);
        }
        let context_len = spec["context_len"].as_i64().with_context(|| format!("{}: no context_len", json_path.display()))?;
        let module = tch::CModule::load_on_device(path, device).with_context(|| format!("{}: not a loadable TorchScript module", path.display()))?;
        Ok(ContextActor::with_backend(PolicyBackend::TorchScript { module, context_len, act_dim: task.act_dim() as i64 }, task, device))
    }
}

impl Actor for ContextActor<'_> {
    fn reset(&mut self) {
        self.win = ContextWindow::new(1, self.backend.context_len(), self.feature_dim, self.device);
        self.last = None;
    }

    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let row = |v: &[f32]| Tensor::from_slice(v).to_device(self.device).unsqueeze(0);
        let s = row(obs);
        if let Some((ps, pa)) = self.last.take() {
            self.win.push(&transition_features(&row(&ps), &row(&pa), &s));
            self.transitions.push((ps, pa, obs.to_vec()));
        }
        let a = match &self.backend {
            PolicyBackend::Sac(sac) => sac.act(&s, Some((&self.win.window, &self.win.valid)), self.deterministic),
            PolicyBackend::TorchScript { module, act_dim, .. } => tch::no_grad(|| {
                let valid = self.win.valid.to_kind(Kind::Float);
                module.forward_ts(&[&s, &self.win.window, &valid]).map(|out| out.narrow(-1, 0, *act_dim)).unwrap_or_else(|_| Tensor::full([1, *act_dim], f64::NAN, (Kind::Float, self.device)))
            }),
        };
        let a: Vec<f32> = Vec::try_from(a.view([-1])).unwrap_or_default();
        self.last = Some((obs.to_vec(), a.clone()));
        a
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalResult {
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
}

impl EvalResult {
    pub fn from_returns(returns: Vec<f64>, lengths: Vec<usize>) -> EvalResult {
        let n = returns.len().max(1) as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        EvalResult { episodes: returns.len(), mean, std, returns, lengths }
    }
}

/// Runs `episodes` episodes; episode i is reset with seed `seed + i`, so two evaluations with the
/// same seed see the same initial states.
pub fn evaluate(env: &mut dyn Env, policy: &mut dyn Actor, episodes: usize, seed: u64) -> Result<EvalResult> {
    let bar = crate::run::progress(episodes as u64, "eval");
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    for i in 0..episodes {
        let mut obs = env.reset(Some(seed + i as u64))?;
        policy.reset();
        let (mut ret, mut len) = (0.0, 0);
        loop {
            let step = env.step(&policy.act(&obs))?;
            ret += step.reward;
            len += 1;
            if step.done() {
                break;
            }
            obs = step.obs;
        }
        returns.push(ret);
        lengths.push(len);
        bar.inc(1);
        bar.set_message(format!("last return {ret:.1}"));
    }
    bar.finish_and_clear();
    Ok(EvalResult::from_returns(returns, lengths))
}
