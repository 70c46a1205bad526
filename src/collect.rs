//! `redm collect`: D4RL-style datasets made by redm itself in the real environments, for every task
//! and parameter (D4RL's originals cannot be downloaded here, and the gravity-changed variants of
//! the mismatch experiments never existed).
//!
//! The recipes are D4RL's (Fu et al. 2020):
//! - `random`: uniform actions in the action box.
//! - `medium`: an online SAC run ([`crate::rl::sac::train_online_with`]) stopped at the first
//!   evaluation whose deterministic return reaches the medium target (about a third of the way from
//!   random to expert); that policy, actions sampled as D4RL did, collects the data.
//! - `medium-replay`: every transition of that SAC run up to the stop, random warm-up included.
//! - `expert`: the policy after a longer SAC run (`collect.expert_steps`).
//! - `medium-expert`: medium + expert concatenated, from one SAC run that snapshots the medium
//!   policy on its way to the expert.
//!
//! Sizes are `collect.size` transitions per random / medium / expert dataset, 200k by default
//! instead of D4RL's 1M (medium-expert holds twice that, medium-replay what the run took): this is
//! a 2-core machine, where the behaviour policies' SAC runs and the ReDM-o model fits that read the
//! data dominate, and 200k transitions already cover hundreds of episodes.

use crate::config::Config;
use crate::datasets::{self, Metadata, OfflineData, Transition};
use crate::eval::{Actor, EvalResult, Policy};
use crate::gym::{Env, GymEnv, Step};
use crate::rl::sac::{self, OnlineObserver, Sac};
use crate::rl::OnlineSpec;
use crate::run::{write_json, RunDir};
use crate::tasks::Task;
use anyhow::{bail, Result};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use tch::{Device, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// Transitions of a random, medium or expert dataset (D4RL: 1M; see the module docs).
    pub size: usize,
    /// Medium target return at this fraction of the way from the task's random to its expert
    /// reference return ([`reference_returns`]; D4RL: "about 1/3 of the expert").
    pub medium_fraction: f64,
    /// An explicit medium target return instead of `medium_fraction`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub medium_return: Option<f64>,
    /// Env-step budget of the medium SAC run; a run that misses the target by then is used as it
    /// is (with a warning, and `medium_target_reached = false` in the file's metadata).
    pub medium_max_steps: i64,
    /// Env steps of the expert SAC run.
    pub expert_steps: i64,
    /// Evaluate the SAC policy every this many env steps (the medium stop is checked there).
    pub eval_every: i64,
    pub eval_episodes: usize,
    /// Behaviour actions: sampled from the SAC policy (false, as D4RL) or its mean (true).
    pub deterministic: bool,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            size: 200_000,
            medium_fraction: 0.33,
            medium_return: None,
            medium_max_steps: 300_000,
            expert_steps: 500_000,
            eval_every: 5000,
            eval_episodes: 5,
            deterministic: false,
        }
    }
}

impl CollectConfig {
    pub fn validate(&self) -> Result<()> {
        let positive = [("size", self.size as i64), ("medium_max_steps", self.medium_max_steps), ("expert_steps", self.expert_steps), ("eval_every", self.eval_every), ("eval_episodes", self.eval_episodes as i64)];
        for (key, v) in positive {
            if v < 1 {
                bail!("key `collect.{key}`: expected at least 1, got {v}");
            }
        }
        if !self.medium_fraction.is_finite() {
            bail!("key `collect.medium_fraction`: expected a finite number, got {}", self.medium_fraction);
        }
        if let Some(r) = self.medium_return.filter(|r| !r.is_finite()) {
            bail!("key `collect.medium_return`: expected a finite return, got {r}");
        }
        Ok(())
    }
}

/// The dataset recipes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
}

impl Kind {
    pub const ALL: [Kind; 5] = [Kind::Random, Kind::Medium, Kind::MediumReplay, Kind::Expert, Kind::MediumExpert];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Random => "random",
            Kind::Medium => "medium",
            Kind::MediumReplay => "medium-replay",
            Kind::Expert => "expert",
            Kind::MediumExpert => "medium-expert",
        }
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Kind> {
        let key = s.to_ascii_lowercase().replace('_', "-");
        Kind::ALL.into_iter().find(|k| k.name() == key).ok_or_else(|| {
            let names: Vec<_> = Kind::ALL.iter().map(|k| k.name()).collect();
            anyhow::anyhow!("unknown dataset kind `{s}`; expected one of {}", names.join(", "))
        })
    }
}

/// (random, expert) reference returns of a task: D4RL's constants for the locomotion tasks, and for
/// the classic tasks the random policy and the published SAC/PPO agents of REFERENCE.md
/// (InvertedPendulum 1000 is the maximum; MountainCar SAC 94.7 and Acrobot PPO -73.5 from
/// rl-baselines3-zoo).
pub fn reference_returns(task: Task) -> (f64, f64) {
    match task {
        Task::InvertedPendulum => (6.0, 1000.0),
        Task::MountainCar => (-33.0, 94.7),
        Task::Acrobot => (-499.0, -73.5),
        Task::HalfCheetah | Task::Hopper | Task::Walker2d => datasets::d4rl_reference(task.name()).expect("D4RL_REFERENCE lists the locomotion domains"),
    }
}

/// The return the medium SAC run stops at.
pub fn medium_target(task: Task, cfg: &CollectConfig) -> f64 {
    cfg.medium_return.unwrap_or_else(|| {
        let (lo, hi) = reference_returns(task);
        lo + cfg.medium_fraction * (hi - lo)
    })
}

/// The SAC policy as a behaviour policy (no context: plain SAC).
struct SacActor<'a> {
    sac: &'a Sac,
    deterministic: bool,
    device: Device,
}

impl Actor for SacActor<'_> {
    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let a = self.sac.act(&Tensor::from_slice(obs).to_device(self.device).unsqueeze(0), None, self.deterministic);
        Vec::try_from(a.view([-1])).unwrap_or_default()
    }
}

/// `transitions` steps of `actor` in `env` (first reset with `seed`), with a progress bar.
/// Returns the data, its last episode flagged as timed out when the budget cut it, and the
/// returns of the episodes that ended on their own.
pub fn rollout(env: &mut dyn Env, actor: &mut dyn Actor, transitions: usize, seed: u64, what: &str) -> Result<(OfflineData, Vec<f64>)> {
    let mut data = OfflineData::new(env.obs_dim(), env.act_dim());
    let bar = crate::run::progress(transitions as u64, &format!("collect {what}"));
    let mut obs = env.reset(Some(seed))?;
    actor.reset();
    let mut ret = 0.0;
    while data.len() < transitions {
        let action = actor.act(&obs);
        let st = env.step(&action)?;
        data.push(Transition { obs: &obs, action: &action, reward: st.reward as f32, next_obs: &st.obs, terminal: st.terminated, timeout: st.truncated })?;
        ret += st.reward;
        if st.done() {
            bar.set_message(format!("episode return {ret:.1}"));
            ret = 0.0;
            obs = env.reset(None)?;
            actor.reset();
        } else {
            obs = st.obs;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let returns = data.completed_episode_returns();
    data.end_with_timeout();
    Ok((data, returns))
}

/// The medium policy taken during a SAC run.
struct Snapshot {
    sac: Sac,
    eval_return: f64,
    env_step: i64,
    reached: bool,
}

/// Watches a SAC run: records its transitions (medium-replay) until the medium snapshot, takes the
/// snapshot, and stops there or at `stop_at` env steps.
struct MediumWatch<'a> {
    config: &'a Config,
    device: Device,
    target: f64,
    stop_at: Option<i64>,
    replay: Option<OfflineData>,
    medium: Option<Snapshot>,
}

impl OnlineObserver for MediumWatch<'_> {
    fn step(&mut self, obs: &[f32], action: &[f32], st: &Step) -> Result<()> {
        match (&self.medium, self.replay.as_mut()) {
            (None, Some(replay)) => replay.push(Transition { obs, action, reward: st.reward as f32, next_obs: &st.obs, terminal: st.terminated, timeout: st.truncated }),
            _ => Ok(()),
        }
    }

    fn evaluated(&mut self, sac: &Sac, env_step: i64, result: &EvalResult) -> Result<bool> {
        let reached = result.mean >= self.target;
        if self.medium.is_none() && (reached || env_step >= self.config.collect.medium_max_steps) {
            let task = self.config.run.task;
            let mut copy = Sac::new(task.obs_dim() as i64, task.act_dim() as i64, task.action_bound(), &self.config.sac, None, self.device)?;
            copy.actor_vs.copy(&sac.actor_vs)?;
            self.medium = Some(Snapshot { sac: copy, eval_return: result.mean, env_step, reached });
        }
        Ok(self.medium.is_some() && self.stop_at.is_none_or(|n| env_step >= n))
    }
}

/// What `redm collect` wrote.
pub struct Collected {
    pub file: PathBuf,
    pub subsets: Vec<PathBuf>,
    pub data: OfflineData,
    pub run: RunDir,
}

/// `<stem>-k<K>.hdf5` next to `file`.
pub fn subset_path(file: &Path, k: usize) -> PathBuf {
    let stem = file.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    file.with_file_name(format!("{stem}-k{k}.hdf5"))
}

/// Collects a `kind` dataset for the configured task and parameter, writes it to `out` (default
/// `<run dir>/<task>-<kind>.hdf5`) and a `k`-transition subset per entry of `subsets` (drawn with
/// `run.seed`), and `dataset.json` (the metadata) into the run directory
/// `runs/<task>/collect-<kind>/...`, which also holds the SAC run's metrics and checkpoint.
pub fn collect(config: &Config, kind: Kind, out: Option<&Path>, subsets: &[usize], device: Device) -> Result<Collected> {
    let task = config.run.task;
    let cfg = &config.collect;
    if let Some(k) = subsets.iter().find(|&&k| k == 0) {
        bail!("--subsets: a subset of {k} transitions is empty");
    }
    // A missing venv must fail before a run directory exists.
    let mut env = GymEnv::for_task(task, config.run.param)?;
    let run = RunDir::create(config, &format!("collect-{kind}"))?;
    let seed = config.run.seed;
    let mut meta = Metadata::new();
    let put = |m: &mut Metadata, k: &str, v: Value| {
        m.insert(k.to_string(), v);
    };
    let behaviour = if cfg.deterministic { "sac policy mean" } else { "sac policy samples" };
    let (mut data, returns) = match kind {
        Kind::Random => {
            let mut policy = Policy::Random { act_dim: task.act_dim(), bound: task.action_bound(), rng: StdRng::seed_from_u64(seed ^ 0xDA7A) };
            let (data, returns) = rollout(&mut env, &mut policy, cfg.size, seed, "random")?;
            put(&mut meta, "behaviour", json!("uniform random actions"));
            policy_metadata(&mut meta, task, "", returns.iter().sum::<f64>() / returns.len().max(1) as f64, 0);
            (data, returns)
        }
        Kind::Expert => {
            let spec = online_spec(config, cfg.expert_steps, device);
            let (sac, report) = sac::train_online(&spec, &config.sac, &run)?;
            let (data, returns) = rollout(&mut env, &mut SacActor { sac: &sac, deterministic: cfg.deterministic, device }, cfg.size, seed.wrapping_add(2), "expert")?;
            put(&mut meta, "behaviour", json!(behaviour));
            policy_metadata(&mut meta, task, "", report.final_eval_mean, report.env_steps);
            (data, returns)
        }
        Kind::Medium | Kind::MediumReplay | Kind::MediumExpert => {
            let target = medium_target(task, cfg);
            let expert = kind == Kind::MediumExpert;
            let total = if expert { cfg.medium_max_steps.max(cfg.expert_steps) } else { cfg.medium_max_steps };
            let mut watch = MediumWatch {
                config,
                device,
                target,
                stop_at: expert.then_some(cfg.expert_steps),
                replay: (kind == Kind::MediumReplay).then(|| OfflineData::new(task.obs_dim(), task.act_dim())),
                medium: None,
            };
            let (sac, report) = sac::train_online_with(&online_spec(config, total, device), &config.sac, &run, &mut watch)?;
            let medium = watch.medium.ok_or_else(|| anyhow::anyhow!("the SAC run ended before its medium snapshot"))?;
            if !medium.reached {
                eprintln!(
                    "warning: the medium SAC run did not reach the target return {target:.1} in {} env steps (collect.medium_max_steps); using its policy at return {:.1}",
                    cfg.medium_max_steps, medium.eval_return
                );
            }
            put(&mut meta, "medium_target", json!(target));
            put(&mut meta, "medium_target_reached", json!(medium.reached));
            let prefix = if expert { "medium_" } else { "" };
            policy_metadata(&mut meta, task, prefix, medium.eval_return, medium.env_step);
            match kind {
                Kind::MediumReplay => {
                    let mut replay = watch.replay.unwrap_or_else(|| OfflineData::new(task.obs_dim(), task.act_dim()));
                    let returns = replay.completed_episode_returns();
                    replay.end_with_timeout();
                    put(&mut meta, "behaviour", json!("sac training (replay buffer up to the medium policy)"));
                    (replay, returns)
                }
                Kind::Medium => {
                    put(&mut meta, "behaviour", json!(behaviour));
                    rollout(&mut env, &mut SacActor { sac: &medium.sac, deterministic: cfg.deterministic, device }, cfg.size, seed.wrapping_add(1), "medium")?
                }
                _ => {
                    let (m, mut returns) = rollout(&mut env, &mut SacActor { sac: &medium.sac, deterministic: cfg.deterministic, device }, cfg.size, seed.wrapping_add(1), "medium")?;
                    let (e, expert_returns) = rollout(&mut env, &mut SacActor { sac: &sac, deterministic: cfg.deterministic, device }, cfg.size, seed.wrapping_add(2), "expert")?;
                    returns.extend(expert_returns);
                    policy_metadata(&mut meta, task, "expert_", report.final_eval_mean, report.env_steps);
                    put(&mut meta, "medium_size", json!(m.len()));
                    put(&mut meta, "expert_size", json!(e.len()));
                    put(&mut meta, "behaviour", json!(behaviour));
                    (OfflineData::concat(&[&m, &e])?, returns)
                }
            }
        }
    };
    if data.is_empty() {
        bail!("the {kind} dataset is empty (the SAC run stopped before its first step)");
    }
    let (lo, hi) = reference_returns(task);
    let p = task.param();
    let data_return = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    let mut all = Metadata::new();
    for (k, v) in [
        ("kind", json!(kind.name())),
        ("task", json!(task.name())),
        ("env_id", json!(task.gym_id())),
        ("stock_env_id", json!(task.stock_gym_id())),
        ("param_name", json!(p.name)),
        ("param", json!(config.run.param.unwrap_or(p.default))),
        ("seed", json!(seed)),
        ("redm_version", json!(env!("CARGO_PKG_VERSION"))),
        ("size", json!(data.len())),
        ("episodes", json!(data.episode_starts.len())),
        ("completed_episodes", json!(returns.len())),
        ("reference_random_return", json!(lo)),
        ("reference_expert_return", json!(hi)),
    ] {
        all.insert(k.to_string(), v);
    }
    if !returns.is_empty() {
        all.insert("data_return_mean".into(), json!(data_return));
        if let Ok(score) = datasets::normalized_score(task.name(), data_return) {
            all.insert("data_normalized_score".into(), json!(score));
        }
    }
    all.extend(meta);
    data.metadata = all;

    let file = out.map(Path::to_path_buf).unwrap_or_else(|| run.path.join(format!("{}-{kind}.hdf5", task.name())));
    datasets::write_d4rl(&file, &data)?;
    let mut written = vec![];
    for &k in subsets {
        let path = subset_path(&file, k);
        datasets::write_d4rl(&path, &data.subset(k, seed)?)?;
        written.push(path);
    }
    write_json(&run.path.join("dataset.json"), &json!({"file": file, "subsets": written, "metadata": data.metadata}))?;
    Ok(Collected { file, subsets: written, data, run })
}

fn online_spec(config: &Config, total_steps: i64, device: Device) -> OnlineSpec {
    let task = config.run.task;
    OnlineSpec {
        task,
        param: config.run.param,
        total_steps,
        eval_every: config.collect.eval_every,
        eval_episodes: config.collect.eval_episodes,
        threshold: Some(medium_target(task, &config.collect)),
        seed: config.run.seed,
        device,
    }
}

/// `<prefix>policy_return` (deterministic evaluation of the behaviour policy), its env steps of
/// training and, for D4RL domains, its normalised score.
fn policy_metadata(meta: &mut Metadata, task: Task, prefix: &str, eval_return: f64, env_steps: i64) {
    meta.insert(format!("{prefix}policy_return"), json!(eval_return));
    meta.insert(format!("{prefix}policy_env_steps"), json!(env_steps));
    if let Ok(score) = datasets::normalized_score(task.name(), eval_return) {
        meta.insert(format!("{prefix}policy_normalized_score"), json!(score));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_parse_and_medium_targets_follow_the_references() {
        for k in Kind::ALL {
            assert_eq!(k.name().parse::<Kind>().unwrap(), k);
        }
        assert_eq!("Medium_Replay".parse::<Kind>().unwrap(), Kind::MediumReplay);
        assert!("mediocre".parse::<Kind>().unwrap_err().to_string().contains("medium-expert"));
        let cfg = CollectConfig::default();
        for t in Task::ALL {
            let (lo, hi) = reference_returns(t);
            assert!(lo < hi, "{t}");
            let target = medium_target(t, &cfg);
            assert!(lo < target && target < hi, "{t}");
        }
        // halfcheetah: -280.178953 + 0.33 * (12135 + 280.178953) = 3816.83...
        assert!((medium_target(Task::HalfCheetah, &cfg) - 3816.8301).abs() < 1e-3);
        assert_eq!(medium_target(Task::Hopper, &CollectConfig { medium_return: Some(1500.0), ..cfg.clone() }), 1500.0);
    }

    #[test]
    fn bad_collect_settings_name_the_key() {
        let err = format!("{:#}", Config::load(None, &[crate::config::Override::set("collect.size=0")]).unwrap_err());
        assert!(err.contains("collect.size"), "{err}");
        let err = format!("{:#}", Config::load(None, &[crate::config::Override::set("collect.eval_every=0")]).unwrap_err());
        assert!(err.contains("collect.eval_every"), "{err}");
        assert_eq!(subset_path(Path::new("d/hopper-random.hdf5"), 200), Path::new("d/hopper-random-k200.hdf5"));
    }
}
