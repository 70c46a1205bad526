//! Rehearsal with offline data (paper Section 3.4, Algorithm 5, Appendix B/C): ReDM-o and the
//! model-based baselines that share its parts, in the OfflineRL-Kit split (dynamics / policy /
//! buffer / trainer).
//!
//! One loop serves the three algorithms:
//! - a supervised Gaussian ensemble fitted to the data by NLL (OfflineRL-Kit recipe);
//! - the candidate set: its elites (MOPO, MAPLE), plus for ReDM-o one generated candidate every
//!   `generation_interval` epochs (Algorithm 5: pre-fitted to the data, then PPO on
//!   α*·(−r^c + λ r^e) minus the data log-likelihood, Eq. 4, with π_b — TD3+BC pretrained on the
//!   data — as the eligibility planner and rollout starts drawn from the data);
//! - SAC on a mixture of real transitions (`real_ratio`) and H-step synthetic rollouts from data
//!   states, with MOPO's uncertainty penalty r − c·max_i ||σ_i(s, a)||;
//! - the policy: plain SAC (MOPO) or the context-conditioned adaptive policy (MAPLE, ReDM-o).
//!
//! MAPLE is therefore exactly ReDM-o with generation switched off. Synthetic rewards come from the
//! task's reward function for all three (the paper's task knowledge; MOPO learns it instead).

use crate::config::Config;
use crate::datasets::{self, OfflineData, OfflineTensors};
use crate::dynamics::{DynamicsConfig, GaussianEnsemble};
use crate::eval::{evaluate, ContextActor};
use crate::gym::GymEnv;
use crate::record;
use crate::rehearsal::{self, MemberDraw, OfflineGuide, Penalty, TrainState};
use crate::rl::buffer::{Batch, ReplayBuffer};
use crate::rl::sac::Sac;
use crate::rl::td3bc::Td3Bc;
use crate::run::{MetricsWriter, RunDir};
use crate::tasks::Task;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::Path;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OfflineAlgo {
    /// ReDM-o (paper Algorithm 5 within Algorithm 4).
    RedmO,
    /// MAPLE (Chen et al. 2021): supervised ensemble + context policy.
    Maple,
    /// MOPO (Yu et al. 2020): supervised ensemble + penalty + plain SAC.
    Mopo,
    /// TD3+BC (Fujimoto & Gu 2021): the model-free baseline, [`train_td3bc`].
    Td3bc,
}

impl OfflineAlgo {
    pub const ALL: [OfflineAlgo; 4] = [OfflineAlgo::RedmO, OfflineAlgo::Maple, OfflineAlgo::Mopo, OfflineAlgo::Td3bc];

    pub fn name(self) -> &'static str {
        match self {
            OfflineAlgo::RedmO => "redm-o",
            OfflineAlgo::Maple => "maple",
            OfflineAlgo::Mopo => "mopo",
            OfflineAlgo::Td3bc => "td3bc",
        }
    }
}

impl std::str::FromStr for OfflineAlgo {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<OfflineAlgo> {
        OfflineAlgo::ALL.into_iter().find(|a| a.name() == s.trim().to_ascii_lowercase()).ok_or_else(|| {
            let names: Vec<_> = OfflineAlgo::ALL.iter().map(|a| a.name()).collect();
            anyhow::anyhow!("unknown offline algorithm `{s}`; expected one of {}", names.join(", "))
        })
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OfflineConfig {
    /// D4RL HDF5 file, Minari `main_data.hdf5` / dataset folder / id; empty: zero-data ReDM.
    pub dataset: String,
    /// Train on K transitions of it drawn with `subset_seed` (0: all of it).
    pub subset: usize,
    pub subset_seed: u64,
    pub algo: OfflineAlgo,
    /// Coefficient of MOPO's uncertainty penalty (Table 3: 0.25).
    pub penalty: f64,
    /// H: synthetic rollout length of MAPLE and ReDM-o (Table 3: 20, 10 for some tasks).
    pub rollout_horizon: i64,
    /// MOPO's own rollout length (Yu et al. 2020; polixir OfflineRL, which the paper ran its
    /// baselines with "as in their original papers": 5). With Table 3's 20 MOPO fails on
    /// halfcheetah-medium (seed 0: −6.4, 24.5 with 5) but is better on hopper-medium (10.0 against
    /// 3.2; results/mismatch/README.md, session 15).
    pub mopo_rollout_horizon: i64,
    /// Synthetic trajectories per epoch, started from data states. MAPLE and MOPO start 50k every
    /// 1000 SAC updates (50 per update); 2500 per epoch of 200 updates is a quarter of that, what a
    /// CPU run affords. redm's earlier 256 (1.3 per update) left SAC too few fresh transitions of
    /// the current policy: on halfcheetah-medium (seed 0) MOPO scored 7.1 and MAPLE 3.2 with it,
    /// 24.5 and 18.0 with this; MOPO's seed 1 stayed at 4.1, and with 100k updates MOPO climbs to
    /// 37 where the sparse buffer diverged (results/mismatch/README.md, session 15).
    pub rollout_batch: i64,
    /// Fraction of real transitions in each SAC minibatch (MOPO / MAPLE: 0.05).
    pub real_ratio: f64,
    /// Policy epochs in all (each: one batch of rollouts, then `sac_updates_per_epoch` updates).
    pub epochs: usize,
    pub sac_updates_per_epoch: usize,
    /// ReDM-o: a new candidate every this many epochs (the paper: 50).
    pub generation_interval: usize,
    /// α* of Eq. 4 (Table 3: 0.01).
    pub alpha_star: f64,
    /// Most epochs of the supervised pre-fit of each generated candidate (Algorithm 5 line 2); the
    /// fit stops earlier by the ensemble's early-stopping rule. 200, i.e. fitted to convergence like
    /// the supervised ensemble: with 5 epochs a HalfCheetah candidate is far from the data, Eq. 4
    /// turns it adversarial and ReDM-o falls below MAPLE (results/limited_data, session 12).
    pub pretrain_epochs: usize,
    /// Eq. 4's likelihood term pulls a candidate back to its pre-fit's data NLL but not past it
    /// (`rehearsal::likelihood_term`); false: Eq. 4 as written, the default: with the floor
    /// hopper-random-200 scored 5.8 against 7.2 and halfcheetah-random-200 no better (seeds 0 / 1),
    /// since the term's extra fitting is what fits the early-stopped pre-fits (results/limited_data,
    /// session 36).
    pub likelihood_floor: bool,
    /// TD3+BC updates for the planner π_b.
    pub planner_steps: usize,
    /// Std of π_b's Gaussian exploration noise as a fraction of the action bound (TD3: 0.1).
    pub planner_noise: f64,
    /// Capacity of the synthetic-transition buffer: 250k keeps the last 5 epochs of rollouts at
    /// the default batch and H 20 (MAPLE's `model_retain_epochs` = 5); MOPO's 5-step rollouts
    /// fill it in 20 epochs. Keeping every epoch (5M) did not change halfcheetah-random-5000
    /// (seed 0: 1.4 against 2.0 with 250k; results/limited_data/README.md, session 17).
    pub model_buffer: i64,
    /// Evaluate in the real env every this many epochs (and at the end).
    pub eval_every: usize,
    /// MAPLE's supervised ensemble (xionghuichen/MAPLE for D4RL: 20 models, 14 elites), used by
    /// MAPLE and by ReDM-o, which is MAPLE plus generation; MOPO keeps `[dynamics]`'s
    /// OfflineRL-Kit 7 / 5.
    pub maple_members: i64,
    pub maple_elites: i64,
    /// MAPLE's value clip, for MAPLE and ReDM-o: synthetic rewards clipped to [r_min − c·p_max,
    /// r_max] of the data (c = `penalty`, p_max = `max_penalty`) and SAC targets to that range
    /// / (1 − γ); without it a few exploding model rollouts drive Q far past any real return.
    pub value_clip: bool,
    /// MAPLE's `penalty_clip`: the uncertainty u(s, a) is capped at this before scaling by `penalty`.
    pub max_penalty: f64,
    /// Reuse the supervised ensemble a run with the same data, ensemble config, seed, threads and
    /// device fitted before (`<runs_dir>/<task>/ensemble-cache/`); false: always fit.
    pub ensemble_cache: bool,
}

impl Default for OfflineConfig {
    fn default() -> Self {
        OfflineConfig {
            dataset: String::new(),
            subset: 0,
            subset_seed: 0,
            algo: OfflineAlgo::RedmO,
            penalty: 0.25,
            rollout_horizon: 20,
            mopo_rollout_horizon: 5,
            rollout_batch: 2500,
            real_ratio: 0.05,
            epochs: 100,
            sac_updates_per_epoch: 200,
            generation_interval: 10,
            alpha_star: 0.01,
            pretrain_epochs: 200,
            likelihood_floor: false,
            planner_steps: 20_000,
            planner_noise: 0.1,
            model_buffer: 250_000,
            eval_every: 10,
            maple_members: 20,
            maple_elites: 14,
            value_clip: true,
            max_penalty: 20.0,
            ensemble_cache: true,
        }
    }
}

impl OfflineConfig {
    /// The synthetic rollout length `algo` trains with.
    pub fn horizon(&self) -> i64 {
        if self.algo == OfflineAlgo::Mopo {
            self.mopo_rollout_horizon
        } else {
            self.rollout_horizon
        }
    }
}

/// Loads `cfg.dataset` for `task` (validated by [`datasets::load`]) and draws the subset.
pub fn load_dataset(cfg: &OfflineConfig, task: Task) -> Result<OfflineData> {
    if cfg.dataset.is_empty() {
        bail!("key `offline.dataset`: no dataset given (a D4RL HDF5 file or a Minari dataset; `redm collect` makes one)");
    }
    let data = datasets::load(Path::new(&cfg.dataset), task)?;
    if cfg.subset > 0 {
        return data.subset(cfg.subset, cfg.subset_seed).with_context(|| format!("key `offline.subset` = {} of {}", cfg.subset, cfg.dataset));
    }
    Ok(data)
}

/// The real transitions as episodes in a replay buffer (context windows never cross episodes).
fn offline_buffer(data: &OfflineData, t: &OfflineTensors, device: Device) -> ReplayBuffer {
    let mut buf = ReplayBuffer::new(data.len().max(1) as i64, data.obs_dim as i64, data.act_dim as i64, device);
    for ep in data.episodes() {
        let (s, n) = (ep.start as i64, (ep.end - ep.start) as i64);
        let cut = |x: &Tensor| x.narrow(0, s, n);
        buf.push(&cut(&t.obs), &cut(&t.actions), &cut(&t.rewards), &cut(&t.next_obs), &cut(&t.terminals), true);
    }
    buf
}

/// What an offline run returns.
pub struct OfflineResult {
    pub sac: Sac,
    pub candidates: Vec<GaussianEnsemble>,
    /// (epoch, real return) of every evaluation.
    pub evals: Vec<(usize, f64)>,
    pub run: RunDir,
}

/// Checkpoint after an epoch: the supervised ensemble, the candidate sets (`models/set_000` the
/// elites, then one file per generated candidate), the synthetic-rollout buffer, the policy, and
/// the state last, so a kill at any moment leaves the previous epoch's checkpoint loadable.
fn save_checkpoint(dir: &Path, ensemble: &GaussianEnsemble, candidates: &[GaussianEnsemble], vouched: usize, model_buf: &ReplayBuffer, sac: &Sac, state: &TrainState) -> Result<()> {
    let ck = dir.join("checkpoints");
    std::fs::create_dir_all(ck.join("models"))?;
    let ens = ck.join("ensemble.safetensors");
    if !ens.exists() {
        ensemble.save(&ens)?;
    }
    // Candidates are fixed once made; those the previous state does not vouch for (`vouched`
    // first ones do) may be stale leftovers of a kill between a model file and the state.
    for (i, m) in candidates.iter().enumerate().skip(vouched) {
        m.save(&ck.join("models").join(format!("set_{i:03}.safetensors")))?;
    }
    model_buf.save(&ck.join("buffer.safetensors"))?;
    sac.save(&ck.join("policy.safetensors"))?;
    crate::checkpoint::write_atomic(&ck.join("state.json"), serde_json::to_string_pretty(state)?.as_bytes())
}

/// MAPLE's range of synthetic rewards: [min r − penalty · max_penalty, max r] over the data.
fn reward_clip(rewards: &Tensor, cfg: &OfflineConfig) -> (f64, f64) {
    let lo = f64::try_from(rewards.min()).unwrap_or(f64::NEG_INFINITY);
    let hi = f64::try_from(rewards.max()).unwrap_or(f64::INFINITY);
    (lo - cfg.penalty * cfg.max_penalty, hi)
}

/// The supervised ensemble fitted to the data by NLL, or the one a run with the same data,
/// ensemble config, seed, threads and device fitted before, from
/// `<runs_dir>/<task>/ensemble-cache/` (`offline.ensemble_cache`). MAPLE and ReDM-o use the same
/// ensemble by design (MAPLE is ReDM-o without generation), so a seed's pair fits it once: with
/// MAPLE's 20 members the fit is a third of a run or more. Either way the run's metrics get the
/// fit's records (`dynamics` with `"cache": "hit"` or `"miss"`, and `dynamics_epoch`). A cache
/// entry that cannot be read is reported and fitted again.
fn supervised_ensemble(config: &Config, dcfg: &DynamicsConfig, t: &OfflineTensors, run: &RunDir, metrics: &mut MetricsWriter, device: Device) -> Result<GaussianEnsemble> {
    let task = config.run.task;
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let bytes = |x: &Tensor| -> Vec<u8> { Vec::<f32>::try_from(x.flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default().iter().flat_map(|v| v.to_le_bytes()).collect() };
    let data: Vec<u8> = [&t.obs, &t.actions, &t.next_obs].into_iter().flat_map(bytes).collect();
    let key = json!({"task": task.name(), "data": crate::config::fnv1a_bytes(&data), "transitions": t.obs.size()[0], "dynamics": dcfg, "seed": config.run.seed, "threads": config.run.threads, "device": format!("{device:?}"), "redm": env!("CARGO_PKG_VERSION")});
    let (entry, cached) = crate::run::cache_entry(&config.run.runs_dir, task.name(), "ensemble", "", &key);
    let weights = entry.with_extension("safetensors");
    if config.offline.ensemble_cache {
        let mut ensemble = GaussianEnsemble::new(o, a, dcfg, device)?;
        match cached.and_then(|v| v.map(|v| ensemble.load(&weights).map(|_| v)).transpose()) {
            Ok(Some(v)) => {
                for rec in v["dynamics_epoch"].as_array().into_iter().flatten().filter_map(|r| r.as_object()) {
                    metrics.log("dynamics_epoch", rec)?;
                }
                let mut rec = v["dynamics"].as_object().cloned().unwrap_or_default();
                rec.insert("cache".into(), "hit".into());
                rec.insert("cache_entry".into(), entry.display().to_string().into());
                metrics.log("dynamics", &rec)?;
                eprintln!("supervised ensemble from {}", entry.display());
                return Ok(ensemble);
            }
            Ok(None) => {}
            Err(e) => eprintln!("warning: {e:#}; fitting the ensemble again"),
        }
    }
    let start = Instant::now();
    let mut rng = crate::run::seed_everything(config.run.seed);
    let mut ensemble = GaussianEnsemble::new(o, a, dcfg, device)?;
    let fit = ensemble.fit(&t.obs, &t.actions, &t.next_obs, None, dcfg, &mut rng, Some(&mut *metrics))?;
    let mut rec = record! {"epochs" => fit.epochs, "holdout_mse_standardised" => fit.holdout_mse_standardised, "holdout_nll" => fit.holdout_nll, "elites" => fit.elites.clone(), "transitions" => t.obs.size()[0], "wall_s" => start.elapsed().as_secs_f64()};
    if config.offline.ensemble_cache {
        let dir = entry.parent().expect("a cache entry has a folder");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        ensemble.save(&weights)?;
        crate::run::write_json(&entry, &json!({"key": key, "dynamics": rec, "dynamics_epoch": fit.epoch_records, "fitted_in": run.path}))?;
    }
    rec.insert("cache".into(), if config.offline.ensemble_cache { "miss" } else { "off" }.into());
    metrics.log("dynamics", &rec)?;
    Ok(ensemble)
}

/// Epochs among 1..=`epochs` that start with a new generated candidate (ReDM-o).
fn generation_epochs(cfg: &OfflineConfig, epochs: usize) -> usize {
    if cfg.algo != OfflineAlgo::RedmO || epochs == 0 {
        return 0;
    }
    (epochs - 1) / cfg.generation_interval.max(1) + 1
}

/// TD3+BC on `config.offline.dataset` with the model-based runs' update budget (`epochs` ×
/// `sac_updates_per_epoch`), evaluated in the real env every `eval_every` epochs as they are;
/// the checkpoint is `checkpoints/td3bc.safetensors`.
pub fn train_td3bc(config: &Config, run: &RunDir, device: Device) -> Result<(Td3Bc, crate::rl::td3bc::OfflineReport)> {
    let task = config.run.task;
    let cfg = &config.offline;
    let t = load_dataset(cfg, task)?.tensors(device);
    let mut env = GymEnv::for_task(task, config.run.param)?;
    let per_epoch = cfg.sac_updates_per_epoch.max(1) as i64;
    let eval = crate::rl::td3bc::OfflineEval { env: &mut env, episodes: config.eval.episodes, every: cfg.eval_every.max(1) as i64 * per_epoch, seed: config.run.seed + 10_000 };
    let trained = crate::rl::td3bc::train_offline(&t, task.action_bound(), &config.td3bc, cfg.epochs as i64 * per_epoch, Some(eval), run)?;
    crate::run::plot_metrics(&run.path, "returns", "td3bc: real return", ("update", "return"), false, &[crate::run::Curve { label: "real env", stream: "eval", x: "step", y: "eval_return_mean" }]);
    Ok(trained)
}

/// The TD3+BC policy of a run directory written by [`train_td3bc`] (`config` is the run's).
pub fn load_td3bc(config: &Config, run_dir: &Path, device: Device) -> Result<Td3Bc> {
    let task = config.run.task;
    let mut agent = Td3Bc::new(task.obs_dim() as i64, task.act_dim() as i64, task.action_bound(), &config.td3bc, device)?;
    agent.load(&run_dir.join("checkpoints").join("td3bc.safetensors"))?;
    Ok(agent)
}

/// ReDM-o, MAPLE or MOPO (by `config.offline.algo`) on `config.offline.dataset`. `resume`:
/// continue the run in `run` from its last checkpoint (every epoch is one). A resumed run keeps
/// its fitted ensemble, candidates, planner, policy with its optimisers, and synthetic-rollout
/// buffer, so it continues as the uninterrupted run would have.
pub fn train(config: &Config, run: RunDir, resume: bool, device: Device) -> Result<OfflineResult> {
    let task = config.run.task;
    let cfg = &config.offline;
    if cfg.algo == OfflineAlgo::Td3bc {
        bail!("key `offline.algo` = td3bc is model-free: it trains with offline::train_td3bc");
    }
    let data = load_dataset(cfg, task)?;
    let t = data.tensors(device);
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let ck = run.path.join("checkpoints");
    let mut state = TrainState::new(config);
    if resume {
        state = rehearsal::load_state(&ck)?;
        state.check(config, &ck.join("state.json"))?;
        run.record_resume(config)?;
        // The epoch in progress when the run died may have logged metrics: drop them.
        crate::run::prune_metrics(&run.path, "epoch", state.iterations as f64)?;
        eprintln!("resuming {} after epoch {}", run.path.display(), state.iterations);
    }
    let done = state.iterations;
    let mut metrics = run.metrics()?;
    let start = Instant::now();

    // Supervised ensemble (dynamics only: rewards are the task's), MAPLE's size for the
    // context-policy algorithms.
    let maple = cfg.algo != OfflineAlgo::Mopo;
    let mut dcfg = config.dynamics.clone();
    dcfg.predict_reward = false;
    if maple {
        (dcfg.members, dcfg.elites) = (cfg.maple_members, cfg.maple_elites);
    }
    let ensemble = if resume {
        crate::run::seed_everything(config.run.seed);
        let mut e = GaussianEnsemble::new(o, a, &dcfg, device)?;
        e.load(&ck.join("ensemble.safetensors"))?;
        e
    } else {
        supervised_ensemble(config, &dcfg, &t, &run, &mut metrics, device)?
    };
    // What follows must not depend on whether the ensemble was fitted, loaded from the cache or
    // restored.
    tch::manual_seed(config.run.seed as i64 * 1_000_003 - 2);
    let mut candidates = vec![ensemble.select(&ensemble.elites())?];
    // Generated candidates share the supervised models' architecture: they are pre-fitted to the
    // same data and rolled out in one stacked ensemble with them.
    let redm_cfg = rehearsal::RedmConfig { model_hidden: dcfg.hidden.clone(), ..config.redm.clone() };
    for i in 1..=generation_epochs(cfg, done) {
        let mut m = rehearsal::new_candidate(task, &redm_cfg, device)?;
        m.load(&ck.join("models").join(format!("set_{i:03}.safetensors")))?;
        candidates.push(m);
    }
    // The stacked rollout ensemble, rebuilt only when a candidate joins (stacking copies weights).
    let mut set = GaussianEnsemble::stack(&candidates.iter().collect::<Vec<_>>())?;

    let mut sac = rehearsal::new_policy(config, device)?;
    if resume {
        rehearsal::resume_policy(&mut sac, &ck.join("policy.safetensors"))?;
    }
    let clip = (maple && cfg.value_clip).then(|| reward_clip(&t.rewards, cfg));
    sac.target_clip = clip.map(|(lo, hi)| (lo / (1.0 - config.sac.gamma), hi / (1.0 - config.sac.gamma)));
    let penalty = Penalty { ensemble: &ensemble, coef: cfg.penalty, max: if maple { cfg.max_penalty } else { f64::INFINITY }, clip };
    let planner = match cfg.algo {
        OfflineAlgo::RedmO if resume => {
            let mut p = Td3Bc::new(o, a, task.action_bound(), &config.td3bc, device)?;
            p.load(&run.path.join("planner").join("checkpoints").join("td3bc.safetensors"))?;
            Some(p)
        }
        OfflineAlgo::RedmO => {
            let (p, report) = crate::rl::td3bc::train_offline(&t, task.action_bound(), &config.td3bc, cfg.planner_steps as i64, None, &run.child("planner")?)?;
            metrics.log("planner", &record! {"steps" => cfg.planner_steps, "report" => serde_json::to_value(&report)?})?;
            Some(p)
        }
        _ => None,
    };
    let planner_fn = |s: &Tensor| planner.as_ref().map_or_else(|| s.zeros_like(), |p: &Td3Bc| p.act_noisy(s, cfg.planner_noise));
    let real = offline_buffer(&data, &t, device);
    if !resume {
        // On the dataset (a resumed policy keeps its own).
        sac.fit_context_scaler(&real);
    }
    let mut model_buf = ReplayBuffer::new(cfg.model_buffer, o, a, device);
    // MOPO mixes its elites at every step (OfflineRL-Kit); MAPLE's and ReDM-o's context policy
    // rolls each trajectory out in one candidate, the model it has to identify.
    let draw = if cfg.algo == OfflineAlgo::Mopo { MemberDraw::PerStep } else { MemberDraw::PerTrajectory };
    let draw_starts = || t.obs.index_select(0, &Tensor::randint(t.obs.size()[0], [cfg.rollout_batch], (Kind::Int64, device)));
    if resume {
        rehearsal::resume_buffer(&mut model_buf, &ck)?;
    }
    let mut eval_env = GymEnv::for_task(task, config.run.param)?;
    let mut evals = Vec::new();
    let bar = crate::run::progress(cfg.epochs as u64, cfg.algo.name());
    bar.set_position(done as u64);
    let n_real = ((config.sac.batch_size as f64) * cfg.real_ratio).round() as i64;
    let n_model = config.sac.batch_size - n_real;
    for epoch in done + 1..=cfg.epochs {
        // Reproducible per epoch, also across a resume.
        tch::manual_seed(config.run.seed as i64 * 1_000_003 + epoch as i64);
        // Where the epoch's time goes, logged with its metrics.
        let mut gen_seconds = 0.0;
        if cfg.algo == OfflineAlgo::RedmO && (epoch - 1) % cfg.generation_interval.max(1) == 0 {
            let guide = OfflineGuide { data: &t, planner: &planner_fn, alpha_star: cfg.alpha_star, pretrain: crate::dynamics::DynamicsConfig { members: 1, elites: 1, max_epochs: cfg.pretrain_epochs, predict_reward: false, ..dcfg.clone() }, nll_batch: config.dynamics.batch_size, likelihood_floor: cfg.likelihood_floor, seed: config.run.seed + epoch as u64 };
            let (model, gen) = rehearsal::generate_candidate(task, &redm_cfg, &sac, Some(&guide), device)?;
            metrics.log("generation", &record! {"epoch" => epoch, "rc_mean" => gen.rc_mean, "re_mean" => gen.re_mean, "model_reward_mean" => gen.model_reward_mean, "nll" => gen.ppo.aux_loss, "value_loss" => gen.ppo.value_loss, "explained_var" => gen.ppo.explained_variance, "approx_kl" => gen.ppo.approx_kl, "lr" => gen.ppo.lr, "reward_clip_fraction" => gen.reward_clip_fraction, "pretrain_epochs" => gen.pretrain_epochs, "data_nll_prefit" => gen.data_nll_prefit, "data_nll" => gen.data_nll, "seconds" => gen.seconds})?;
            candidates.push(model);
            set = GaussianEnsemble::stack(&candidates.iter().collect::<Vec<_>>())?;
            gen_seconds = gen.seconds;
        }
        let clock = Instant::now();
        let returns = rehearsal::add_model_rollouts(task, &sac, &mut model_buf, &set, draw, &draw_starts(), cfg.horizon(), Some(&penalty));
        let rollout_seconds = clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let k = sac.context_len;
        let mut last = Default::default();
        for _ in 0..cfg.sac_updates_per_epoch {
            let batch = Batch::cat(&[real.sample(n_real, k), model_buf.sample(n_model, k)]);
            last = sac.update_on(&batch);
        }
        let update_seconds = clock.elapsed().as_secs_f64();
        crate::rl::ensure_finite("critic_loss", last.critic_loss, &format!("epoch {epoch}"))?;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        metrics.log("model_returns", &record! {"epoch" => epoch, "returns" => returns.task.clone(), "trained" => returns.trained.clone()})?;
        let mut rec = record! {"epoch" => epoch, "models" => set.members, "model_return_mean" => mean(&returns.task), "model_return_trained_mean" => mean(&returns.trained), "critic_loss" => last.critic_loss, "q_mean" => last.q_mean, "alpha" => last.alpha, "gen_seconds" => gen_seconds, "rollout_seconds" => rollout_seconds, "update_seconds" => update_seconds, "wall_s" => start.elapsed().as_secs_f64(), "peak_rss_mib" => crate::run::peak_rss_mib()};
        if epoch % cfg.eval_every.max(1) == 0 || epoch == cfg.epochs {
            let clock = Instant::now();
            let res = sac.with_average(|sac| evaluate(&mut eval_env, &mut ContextActor::new(sac, task, device), config.eval.episodes, config.run.seed + 10_000))?;
            rec.insert("real_return_mean".into(), res.mean.into());
            rec.insert("real_return_std".into(), res.std.into());
            if let Ok(score) = datasets::normalized_score(task.name(), res.mean) {
                rec.insert("normalized_score".into(), score.into());
            }
            rec.insert("eval_seconds".into(), clock.elapsed().as_secs_f64().into());
            evals.push((epoch, res.mean));
            bar.set_message(format!("return {:.1}", res.mean));
        }
        metrics.log("epoch", &rec)?;
        // The candidates the previous checkpoint holds: the elites' set and its generated ones.
        let vouched = if state.iterations == 0 { 0 } else { 1 + generation_epochs(cfg, state.iterations) };
        state.iterations = epoch;
        state.config_hash = config.hash();
        save_checkpoint(&run.path, &ensemble, &candidates, vouched, &model_buf, &sac, &state)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let curve = |label, y| crate::run::Curve { label, stream: "epoch", x: "epoch", y };
    crate::run::plot_metrics(&run.path, "returns", &format!("{}: return per epoch", cfg.algo.name()), ("epoch", "return"), false, &[curve("real env", "real_return_mean"), curve("in the models (H steps)", "model_return_mean")]);
    sac.adopt_average();
    Ok(OfflineResult { sac, candidates, evals, run })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// MOPO rolls out with its own length, MAPLE and ReDM-o with Table 3's.
    #[test]
    fn each_algorithm_rolls_out_with_its_own_horizon() {
        let cfg = OfflineConfig { rollout_horizon: 20, mopo_rollout_horizon: 5, ..OfflineConfig::default() };
        let h = |algo| OfflineConfig { algo, ..cfg.clone() }.horizon();
        assert_eq!((h(OfflineAlgo::Mopo), h(OfflineAlgo::Maple), h(OfflineAlgo::RedmO)), (5, 20, 20));
    }
}
