//! Evaluation of a policy in a real environment: returns per episode, mean and standard deviation.

use crate::gym::Env;
use anyhow::Result;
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
