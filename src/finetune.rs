//! Fine-tuning a rehearsed policy with a few online trajectories (paper Section 4.1, Figure 3):
//! context SAC continues on real transitions collected through the bridge, optionally mixed with
//! rehearsal rollouts in the run's candidate models. The same loop trains a fresh policy of the
//! same architecture "from scratch" on the same data budget, the paper's baseline.

use crate::config::Config;
use crate::dynamics::GaussianEnsemble;
use crate::eval::{evaluate, Actor, ContextActor};
use crate::gym::{Env, GymEnv};
use crate::record;
use crate::rehearsal;
use crate::rl::buffer::ReplayBuffer;
use crate::rl::sac::Sac;
use crate::run::RunDir;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::time::Instant;
use tch::{Device, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    /// Online episodes in the real environment.
    pub episodes: usize,
    /// SAC updates per real env step (few trajectories: many updates per transition, as in
    /// high update-to-data fine-tuning).
    pub updates_per_step: usize,
    /// Evaluate (deterministic, `eval.episodes` episodes) after these many episodes; 0 is the
    /// policy before fine-tuning.
    pub eval_at: Vec<usize>,
    /// Rehearsal trajectories in the run's candidate models added per real episode (0: real data
    /// only). They keep the context encoder trained on the dynamics it was rehearsed on.
    pub model_rollouts_per_episode: i64,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig { episodes: 20, updates_per_step: 10, eval_at: vec![0, 1, 2, 5, 10, 20], model_rollouts_per_episode: 0 }
    }
}

/// One evaluation during fine-tuning.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct FinetunePoint {
    pub episodes: usize,
    pub env_steps: usize,
    pub return_mean: f64,
    pub return_std: f64,
}

/// Continues SAC on `sac` with `cfg.finetune.episodes` real episodes of `config.run.task` at
/// `config.run.param`; `models`, when given, are the candidate set for mixed rehearsal rollouts.
/// Writes the `finetune` metrics stream, the evaluations ([`POINTS_FILE`]) and the final policy
/// to `run/checkpoints/policy.safetensors`.
pub fn finetune(config: &Config, sac: &mut Sac, models: Option<&GaussianEnsemble>, run: &RunDir, device: Device) -> Result<Vec<FinetunePoint>> {
    let task = config.run.task;
    let cfg = &config.finetune;
    if cfg.episodes == 0 {
        bail!("key `finetune.episodes`: expected at least 1 episode");
    }
    if cfg.model_rollouts_per_episode > 0 && models.is_none() {
        bail!("key `finetune.model_rollouts_per_episode`: rehearsal rollouts need the run's candidate models (checkpoints/models)");
    }
    let mut env = GymEnv::for_task(task, config.run.param)?;
    let mut eval_env = GymEnv::for_task(task, config.run.param)?;
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let mut buffer = ReplayBuffer::new(config.redm.buffer_size, o, a, device);
    let mut metrics = run.metrics()?;
    let bar = crate::run::progress(cfg.episodes as u64, "finetune");
    let start = Instant::now();
    let mut points = Vec::new();
    let mut env_steps = 0;
    let mut eval = |sac: &Sac, episodes: usize, env_steps: usize, points: &mut Vec<FinetunePoint>| -> Result<()> {
        let res = sac.with_average(|sac| evaluate(&mut eval_env, &mut ContextActor::new(sac, task, device), config.eval.episodes, config.run.seed + 10_000))?;
        metrics.log("finetune", &record! {"episodes" => episodes, "env_steps" => env_steps, "return_mean" => res.mean, "return_std" => res.std, "updates" => sac.updates, "wall_s" => start.elapsed().as_secs_f64()})?;
        points.push(FinetunePoint { episodes, env_steps, return_mean: res.mean, return_std: res.std });
        Ok(())
    };
    if cfg.eval_at.contains(&0) {
        eval(sac, 0, 0, &mut points)?;
    }
    for episode in 1..=cfg.episodes {
        let (obs, act, rew, next, term) = collect_episode(&mut env, sac, task, config.run.seed + episode as u64, device)?;
        let len = obs.size()[0];
        env_steps += len as usize;
        buffer.push(&obs, &act, &rew, &next, &term, true);
        if let Some(models) = models.filter(|_| cfg.model_rollouts_per_episode > 0) {
            let starts = rehearsal::starts_for(task, &config.redm, models.members, cfg.model_rollouts_per_episode, device);
            rehearsal::add_model_rollouts(task, sac, &mut buffer, models, rehearsal::MemberDraw::PerTrajectory, &starts, config.redm.horizon, None);
        }
        if sac.updates == 0 {
            // A fresh policy (the scratch baseline) fits its context standardisation to its own
            // first data, as rehearsal does; a rehearsed one keeps its own.
            sac.fit_context_scaler(&buffer);
        }
        for _ in 0..cfg.updates_per_step * len as usize {
            sac.update(&buffer);
        }
        if cfg.eval_at.contains(&episode) || episode == cfg.episodes {
            eval(sac, episode, env_steps, &mut points)?;
            bar.set_message(format!("return {:.1}", points.last().map_or(f64::NAN, |p| p.return_mean)));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    sac.save(&run.path.join("checkpoints").join("policy.safetensors"))?;
    sac.adopt_average();
    crate::run::write_json(&run.path.join(POINTS_FILE), &serde_json::to_value(&points)?)?;
    Ok(points)
}

/// The evaluations of a finished fine-tuning run, in its directory.
pub const POINTS_FILE: &str = "points.json";

/// The points a finished fine-tuning run in `dir` wrote ([`POINTS_FILE`]).
pub fn read_points(dir: &std::path::Path) -> Result<Vec<FinetunePoint>> {
    let path = dir.join(POINTS_FILE);
    serde_json::from_value(crate::run::read_json(&path)?).with_context(|| format!("{}: expected a list of fine-tuning evaluations", path.display()))
}

/// One episode with the stochastic policy and its context window: (s, a, r, s', terminated).
fn collect_episode(env: &mut GymEnv, sac: &Sac, task: crate::tasks::Task, seed: u64, device: Device) -> Result<(Tensor, Tensor, Tensor, Tensor, Tensor)> {
    let mut actor = ContextActor::new(sac, task, device);
    actor.deterministic = false;
    actor.reset();
    let (mut s, mut a, mut r, mut s2, mut term): (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) = Default::default();
    let mut obs = env.reset(Some(seed))?;
    loop {
        let act = actor.act(&obs);
        let st = env.step(&act)?;
        s.extend(&obs);
        a.extend(&act);
        r.push(st.reward as f32);
        s2.extend(&st.obs);
        term.push(f32::from(u8::from(st.terminated)));
        if st.done() {
            break;
        }
        obs = st.obs;
    }
    let n = r.len() as i64;
    let (o, ad) = (task.obs_dim() as i64, task.act_dim() as i64);
    let t = |v: &[f32], cols: i64| Tensor::from_slice(v).to_device(device).view([n, cols]);
    Ok((t(&s, o), t(&a, ad), Tensor::from_slice(&r).to_device(device), t(&s2, o), Tensor::from_slice(&term).to_device(device)))
}
