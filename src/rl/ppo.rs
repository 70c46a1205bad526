//! Proximal Policy Optimization with a Gaussian policy, after CleanRL's `ppo_continuous_action.py`:
//! GAE(γ, λ), clipped surrogate, clipped value loss, advantage normalisation, global-norm gradient
//! clipping, minibatch epochs and an optional KL early stop. Truncated episodes are bootstrapped
//! with the value of their final observation (as SB3 does), terminated ones are not.
//!
//! The update is written against [`GaussianPolicy`], so the "agent" can be a dynamics model: ReDM
//! (paper Algorithm 2) trains a candidate model as the PPO policy whose observation is (s, a) and
//! whose action is Δs.

use crate::eval::{evaluate, Actor};
use crate::gym::{Env, GymEnv};
use crate::nn::{gaussian_log_prob, Activation, LinearInit, Mlp};
use crate::optim::{Adam, AdamConfig};
use crate::record;
use crate::rl::{log_eval, OnlineReport, OnlineSpec};
use crate::run::RunDir;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::time::Instant;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Policy and value widths (CleanRL: 64 x 64 tanh).
    pub hidden: Vec<i64>,
    pub lr: f64,
    /// Anneal the learning rate linearly to 0 over training.
    pub anneal_lr: bool,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip_coef: f64,
    pub clip_vloss: bool,
    pub norm_adv: bool,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    pub update_epochs: usize,
    pub minibatches: i64,
    /// Stop the epochs of an update once the approximate KL exceeds this (None: never).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f64>,
    /// Keep each minibatch's approximate KL near this by adapting the learning rate (the
    /// "adaptive" schedule of rl_games and rsl_rl, [`adapt_lr`]); the rate starts at `lr` and
    /// carries over from update to update. None: `lr` as given (or annealed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub desired_kl: Option<f64>,
    /// Online training only: environment steps per rollout, and observation normalisation
    /// (CleanRL's NormalizeObservation, clipped at ±10).
    pub rollout_steps: i64,
    pub normalize_obs: bool,
    /// Reward scaling by the running std of the discounted return ([`ReturnNormalizer`]), online
    /// and in candidate-model generation.
    pub normalize_reward: bool,
}

impl PpoConfig {
    /// Checks the keys of the section `section` (`ppo`, `redm.generator`).
    pub fn validate(&self, section: &str) -> Result<()> {
        for (key, v) in [("target_kl", self.target_kl), ("desired_kl", self.desired_kl)] {
            if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                bail!("key `{section}.{key}`: expected a positive finite KL (omit the key for none), got {v}");
            }
        }
        if self.desired_kl.is_some() && self.anneal_lr {
            bail!("key `{section}.desired_kl`: the adaptive learning rate and `{section}.anneal_lr` = true both set the rate; set anneal_lr = false");
        }
        Ok(())
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            hidden: vec![64, 64],
            lr: 3e-4,
            anneal_lr: true,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_coef: 0.2,
            clip_vloss: true,
            norm_adv: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            update_epochs: 10,
            minibatches: 32,
            target_kl: None,
            desired_kl: None,
            rollout_steps: 2048,
            normalize_obs: true,
            normalize_reward: true,
        }
    }
}

/// A diagonal Gaussian policy: mean and log-std of the action for a batch of observations.
pub trait GaussianPolicy {
    fn dist(&self, obs: &Tensor) -> (Tensor, Tensor);
}

/// CleanRL's actor: `actor_mean` MLP (orthogonal init, gain 0.01 on the last layer) and a
/// state-independent `actor_logstd` parameter.
pub struct GaussianMlpPolicy {
    pub mean: Mlp,
    pub log_std: Tensor,
}

impl GaussianMlpPolicy {
    pub fn new(p: nn::Path, obs_dim: i64, act_dim: i64, hidden: &[i64]) -> GaussianMlpPolicy {
        let gain = 2f64.sqrt();
        GaussianMlpPolicy {
            mean: Mlp::new(&p / "actor_mean", obs_dim, hidden, act_dim, Activation::Tanh, LinearInit::Orthogonal { gain }, LinearInit::Orthogonal { gain: 0.01 }),
            log_std: p.var("actor_logstd", &[1, act_dim], nn::Init::Const(0.0)),
        }
    }
}

impl GaussianPolicy for GaussianMlpPolicy {
    fn dist(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let mean = self.mean.forward(obs);
        let log_std = self.log_std.expand_as(&mean);
        (mean, log_std)
    }
}

/// CleanRL's critic: MLP with orthogonal init, gain 1 on the output.
pub fn value_net(p: nn::Path, obs_dim: i64, hidden: &[i64]) -> Mlp {
    Mlp::new(p, obs_dim, hidden, 1, Activation::Tanh, LinearInit::Orthogonal { gain: 2f64.sqrt() }, LinearInit::Orthogonal { gain: 1.0 })
}

/// Summed log-density of `actions` under N(mean, exp(log_std)²), [B].
pub fn log_prob(actions: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    gaussian_log_prob(actions, mean, log_std).sum_dim_intlist(-1, false, Kind::Float)
}

/// Generalised advantage estimation over time-major `[T, N]` tensors.
///
/// `next_values[t]` is V(s_{t+1}) of the *actual* next state of step t, also where the episode was
/// truncated there (bootstrap); `terminated[t]` zeroes the bootstrap; `dones[t]` (terminated or
/// truncated) stops the advantage recursion. Returns (advantages, returns = advantages + values).
pub fn gae(rewards: &Tensor, values: &Tensor, next_values: &Tensor, terminated: &Tensor, dones: &Tensor, gamma: f64, lambda: f64) -> (Tensor, Tensor) {
    let t_len = rewards.size()[0];
    let not_terminal: Tensor = 1.0 - terminated;
    let delta: Tensor = rewards + next_values * not_terminal * gamma - values;
    let mut adv = Vec::with_capacity(t_len as usize);
    let mut last = delta.get(t_len - 1).zeros_like();
    for t in (0..t_len).rev() {
        let carry: Tensor = 1.0 - dones.get(t);
        last = delta.get(t) + carry * (gamma * lambda) * &last;
        adv.push(last.shallow_clone());
    }
    adv.reverse();
    let adv = Tensor::stack(&adv, 0);
    let returns = &adv + values;
    (adv, returns)
}

/// A flattened batch for [`update`].
pub struct PpoBatch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub log_probs: Tensor,
    pub advantages: Tensor,
    pub returns: Tensor,
    pub values: Tensor,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct PpoStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    /// The regulariser's auxiliary loss (last minibatch; 0 without one).
    pub aux_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
    /// The learning rate after the update (moves only under `desired_kl`).
    pub lr: f64,
    /// 1 - Var(returns - values) / Var(returns) of the batch's value estimates (CleanRL's
    /// `explained_variance`): near 1 when the critic tracks the returns, ≤ 0 when it does not.
    pub explained_variance: f64,
    pub epochs: usize,
}

/// 1 - Var(y - ŷ) / Var(y) (NaN when y is constant).
fn explained_variance(y: &Tensor, pred: &Tensor) -> f64 {
    let var = f64::try_from(y.var(false)).unwrap_or(f64::NAN);
    let resid = f64::try_from((y - pred).var(false)).unwrap_or(f64::NAN);
    if var > 0.0 { 1.0 - resid / var } else { f64::NAN }
}

/// Bounds and factor of rl_games' `AdaptiveScheduler` (`rl_games/common/schedulers.py`; rsl_rl's
/// floor is 1e-5, which ReDM's candidates under `model_gain` [10, 100] reach at desired KL 0.01).
const ADAPTIVE_LR_MIN: f64 = 1e-6;
const ADAPTIVE_LR_MAX: f64 = 1e-2;
const ADAPTIVE_LR_FACTOR: f64 = 1.5;

/// The adaptive learning rate of rl_games and rsl_rl (the adaptive KL penalty of Schulman et al.
/// 2017, Section 4, applied to the step size instead): ÷1.5 when the approximate KL exceeds
/// 2 × `desired`, ×1.5 when it is below `desired` / 2, within [1e-6, 1e-2].
pub fn adapt_lr(lr: f64, kl: f64, desired: f64) -> f64 {
    if kl > 2.0 * desired {
        (lr / ADAPTIVE_LR_FACTOR).max(ADAPTIVE_LR_MIN)
    } else if kl < 0.5 * desired {
        (lr * ADAPTIVE_LR_FACTOR).min(ADAPTIVE_LR_MAX)
    } else {
        lr
    }
}

/// A regularised PPO objective: `pg_weight` x (clipped surrogate - entropy bonus) + value loss +
/// `aux()` (drawn afresh per minibatch). ReDM-o's Eq. 4 weights the generation objective by α* and
/// adds the model's negative log-likelihood of the offline data (paper Section 3.4, Appendix C.2).
pub struct Regulariser<'a> {
    pub pg_weight: f64,
    pub aux: &'a dyn Fn() -> Tensor,
}

/// PPO epochs over `batch`; `opt` holds the parameters of policy and value together (one global
/// gradient norm, as CleanRL's single optimiser).
pub fn update(policy: &dyn GaussianPolicy, value: &dyn Fn(&Tensor) -> Tensor, opt: &mut Adam, b: &PpoBatch, cfg: &PpoConfig) -> PpoStats {
    update_regularised(policy, value, opt, b, cfg, None)
}

/// [`update`] with an optional [`Regulariser`].
pub fn update_regularised(policy: &dyn GaussianPolicy, value: &dyn Fn(&Tensor) -> Tensor, opt: &mut Adam, b: &PpoBatch, cfg: &PpoConfig, reg: Option<&Regulariser>) -> PpoStats {
    let n = b.obs.size()[0];
    let mb = (n / cfg.minibatches).max(1);
    let mut stats = PpoStats { explained_variance: explained_variance(&b.returns, &b.values), ..PpoStats::default() };
    let (mut count, mut kl_sum, mut clip_sum) = (0.0, 0.0, 0.0);
    for epoch in 0..cfg.update_epochs {
        let perm = Tensor::randperm(n, (Kind::Int64, b.obs.device()));
        let mut last_kl = 0.0;
        for start in (0..n).step_by(mb as usize) {
            let idx = perm.narrow(0, start, mb.min(n - start));
            let pick = |t: &Tensor| t.index_select(0, &idx);
            let (obs, act, old_lp, mut adv, ret, old_v) = (pick(&b.obs), pick(&b.actions), pick(&b.log_probs), pick(&b.advantages), pick(&b.returns), pick(&b.values));
            let (mean, log_std) = policy.dist(&obs);
            let new_lp = log_prob(&act, &mean, &log_std);
            let entropy = (log_std + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
            let log_ratio = &new_lp - old_lp;
            let ratio = log_ratio.exp();
            let (approx_kl, clip_frac) = tch::no_grad(|| {
                let kl = ((&ratio - 1.0) - &log_ratio).mean(Kind::Float);
                let cf = (&ratio - 1.0).abs().gt(cfg.clip_coef).to_kind(Kind::Float).mean(Kind::Float);
                (f64::try_from(kl).unwrap_or(f64::NAN), f64::try_from(cf).unwrap_or(f64::NAN))
            });
            // The first minibatch of an update meets the parameters that collected the batch (KL
            // 0 up to rounding), which says nothing about the step size; rl_games and rsl_rl would
            // raise the rate there every update.
            if let Some(desired) = cfg.desired_kl.filter(|_| epoch > 0 || start > 0) {
                opt.set_lr(adapt_lr(opt.current_lr(), approx_kl, desired));
            }
            if cfg.norm_adv && adv.size()[0] > 1 {
                adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
            }
            let pg1 = -&adv * &ratio;
            let pg2 = -&adv * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef);
            let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
            let new_v = value(&obs).view([-1]);
            let v_loss = if cfg.clip_vloss {
                let unclipped = (&new_v - &ret).square();
                let clipped = (&old_v + (&new_v - &old_v).clamp(-cfg.clip_coef, cfg.clip_coef) - &ret).square();
                unclipped.maximum(&clipped).mean(Kind::Float) * 0.5
            } else {
                (&new_v - &ret).square().mean(Kind::Float) * 0.5
            };
            let mut loss = (&pg_loss - &entropy * cfg.ent_coef) * reg.map_or(1.0, |r| r.pg_weight) + &v_loss * cfg.vf_coef;
            if let Some(r) = reg {
                let aux = (r.aux)();
                stats.aux_loss = f64::try_from(&aux).unwrap_or(f64::NAN);
                loss = loss + aux;
            }
            opt.backward(&loss);
            opt.clip_grad_norm(cfg.max_grad_norm);
            opt.step();
            stats.policy_loss = f64::try_from(&pg_loss).unwrap_or(f64::NAN);
            stats.value_loss = f64::try_from(&v_loss).unwrap_or(f64::NAN);
            stats.entropy = f64::try_from(&entropy).unwrap_or(f64::NAN);
            kl_sum += approx_kl;
            clip_sum += clip_frac;
            count += 1.0;
            last_kl = approx_kl;
        }
        stats.epochs = epoch + 1;
        // CleanRL checks the last minibatch's KL at the end of each epoch.
        if cfg.target_kl.is_some_and(|t| last_kl > t) {
            break;
        }
    }
    stats.approx_kl = kl_sum / count;
    stats.clip_frac = clip_sum / count;
    stats.lr = opt.current_lr();
    stats
}

/// Running mean/variance (Welford/Chan batch update), as gymnasium's `RunningMeanStd`.
#[derive(Clone, Debug)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> RunningMeanStd {
        RunningMeanStd { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    /// One sample.
    pub fn update(&mut self, x: &[f64]) {
        for (i, &v) in x.iter().enumerate() {
            self.merge(i, v, 0.0, 1.0);
        }
        self.count += 1.0;
    }

    /// A batch given by its moments (gymnasium's `update_from_moments`), for dimension 0.
    pub fn update_from_moments(&mut self, mean: f64, var: f64, count: f64) {
        self.merge(0, mean, var, count);
        self.count += count;
    }

    /// Chan et al.'s parallel merge of (mean, var, count) into dimension `i` (count not advanced).
    fn merge(&mut self, i: usize, mean: f64, var: f64, count: f64) {
        let total = self.count + count;
        let delta = mean - self.mean[i];
        let m2 = self.var[i] * self.count + var * count + delta * delta * self.count * count / total;
        self.mean[i] += delta * count / total;
        self.var[i] = m2 / total;
    }

    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter().enumerate().map(|(i, &v)| (((v as f64 - self.mean[i]) / (self.var[i] + 1e-8).sqrt()).clamp(-10.0, 10.0)) as f32).collect()
    }
}

/// Reward scaling by the running standard deviation of the discounted return (gymnasium's
/// `NormalizeReward` followed by CleanRL's clip to ±10): keeps the value targets, and with them
/// the value loss's share of the global gradient norm, near unit scale whatever the reward's.
/// Online PPO feeds it one step at a time; model generation (paper Algorithm 2) a batch of
/// fresh H-step trajectories at once.
#[derive(Clone, Debug)]
pub struct ReturnNormalizer {
    gamma: f64,
    rms: RunningMeanStd,
    /// Online: the discounted return of the episode in progress.
    running: f64,
}

impl ReturnNormalizer {
    /// CleanRL's clip of the scaled reward.
    const CLIP: f64 = 10.0;

    pub fn new(gamma: f64) -> ReturnNormalizer {
        ReturnNormalizer { gamma, rms: RunningMeanStd::new(1), running: 0.0 }
    }

    /// The scale applied to rewards: 1 / sqrt(var(G) + 1e-8).
    pub fn scale(&self) -> f64 {
        1.0 / (self.rms.var[0] + 1e-8).sqrt()
    }

    /// Online: records one step's reward (the episode ends after it when `done`) and returns it
    /// scaled.
    pub fn step(&mut self, reward: f64, done: bool) -> f64 {
        self.running = self.running * self.gamma + reward;
        self.rms.update(&[self.running]);
        if done {
            self.running = 0.0;
        }
        (reward * self.scale()).clamp(-Self::CLIP, Self::CLIP)
    }

    /// Batch: records the returns so far, G_t = r_t + γ G_{t-1}, of trajectories that all start
    /// at t = 0, for the steps where `alive` [H, B] is 1 (`rewards` [H, B]).
    pub fn observe(&mut self, rewards: &Tensor, alive: &Tensor) {
        tch::no_grad(|| {
            let mut g = rewards.get(0).zeros_like();
            let mut returns = Vec::with_capacity(rewards.size()[0] as usize);
            for t in 0..rewards.size()[0] {
                g = rewards.get(t) + g * self.gamma;
                returns.push(g.shallow_clone());
            }
            let keep = alive.gt(0.5);
            let g = Tensor::stack(&returns, 0).masked_select(&keep).to_kind(Kind::Double);
            let n = g.size()[0];
            if n > 0 {
                let (mean, var) = (f64::try_from(g.mean(Kind::Double)).unwrap_or(0.0), f64::try_from(g.var(false)).unwrap_or(0.0));
                self.rms.update_from_moments(mean, var, n as f64);
            }
        })
    }

    /// Batch: `rewards` scaled as [`Self::step`] scales them.
    pub fn apply(&self, rewards: &Tensor) -> Tensor {
        (rewards * self.scale()).clamp(-Self::CLIP, Self::CLIP)
    }

    /// Batch: the fraction of the `alive` steps whose scaled reward [`Self::apply`] clips to ±10;
    /// a large one means the clip, not the reward, shapes what PPO learns.
    pub fn clipped_fraction(&self, rewards: &Tensor, alive: &Tensor) -> f64 {
        tch::no_grad(|| {
            let live = alive.gt(0.5);
            let clipped = (rewards * self.scale()).abs().ge(Self::CLIP).logical_and(&live);
            let n = f64::try_from(live.sum(Kind::Float)).unwrap_or(0.0);
            if n > 0.0 { f64::try_from(clipped.sum(Kind::Float)).unwrap_or(0.0) / n } else { 0.0 }
        })
    }
}

/// Deterministic PPO actor (mean action, clipped to the bounds) on normalised observations.
struct PpoEvalActor<'a> {
    policy: &'a GaussianMlpPolicy,
    obs_rms: Option<&'a RunningMeanStd>,
    bound: f64,
    device: Device,
}

impl Actor for PpoEvalActor<'_> {
    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let o = self.obs_rms.map(|r| r.normalize(obs)).unwrap_or_else(|| obs.to_vec());
        let x = Tensor::from_slice(&o).to_device(self.device).unsqueeze(0);
        let a = tch::no_grad(|| self.policy.dist(&x).0.clamp(-self.bound, self.bound));
        Vec::<f32>::try_from(a.view([-1])).unwrap_or_default()
    }
}

/// Online PPO through the bridge (one env, CleanRL defaults). Evaluates the deterministic policy
/// every `eval_every` env steps and writes metrics as it goes.
pub fn train_online(spec: &OnlineSpec, cfg: &PpoConfig, run: &RunDir) -> Result<OnlineReport> {
    let OnlineSpec { task, param, total_steps, eval_every, eval_episodes, threshold, seed, device } = spec.clone();
    let mut env = GymEnv::for_task(task, param)?;
    let mut eval_env = GymEnv::for_task(task, param)?;
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let vs = nn::VarStore::new(device);
    let policy = GaussianMlpPolicy::new(vs.root(), o, a, &cfg.hidden);
    let critic = value_net(vs.root() / "critic", o, &cfg.hidden);
    let mut opt = Adam::for_stores(&[&vs], AdamConfig::lr(cfg.lr).eps(1e-5))?;
    let mut metrics = run.metrics()?;
    let mut obs_rms = RunningMeanStd::new(o as usize);
    let mut ret_norm = ReturnNormalizer::new(cfg.gamma);
    let bound = task.action_bound();
    let t_len = cfg.rollout_steps;
    let iterations = (total_steps / t_len).max(1);
    let bar = crate::run::progress(iterations as u64, "ppo");
    let start = Instant::now();
    let mut raw_obs = env.reset(Some(seed))?;
    if cfg.normalize_obs {
        obs_rms.update(&raw_obs.iter().map(|&x| x as f64).collect::<Vec<_>>());
    }
    let norm = |rms: &RunningMeanStd, x: &[f32]| if cfg.normalize_obs { rms.normalize(x) } else { x.to_vec() };
    let (mut ep_ret, mut ep_len, mut episodes) = (0.0, 0, 0);
    let mut report = OnlineReport::new();
    let mut next_eval = eval_every;
    let mut updates = 0usize;
    for it in 0..iterations {
        if cfg.anneal_lr {
            opt.set_lr(cfg.lr * (1.0 - it as f64 / iterations as f64));
        }
        let (mut obs_b, mut act_b, mut lp_b, mut rew_b, mut term_b, mut done_b, mut next_obs_b) = (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for _ in 0..t_len {
            let x = norm(&obs_rms, &raw_obs);
            let xt = Tensor::from_slice(&x).to_device(device).unsqueeze(0);
            let (action, lp) = tch::no_grad(|| {
                let (mean, log_std) = policy.dist(&xt);
                let act = &mean + log_std.exp() * mean.randn_like();
                let lp = log_prob(&act, &mean, &log_std);
                (act, lp)
            });
            let action_v: Vec<f32> = Vec::try_from(action.view([-1]))?;
            // The env receives the clipped action; PPO learns on the unclipped sample (CleanRL's ClipAction).
            let clipped: Vec<f32> = action_v.iter().map(|&v| v.clamp(-bound as f32, bound as f32)).collect();
            let step = env.step(&clipped)?;
            report.env_steps += 1;
            ep_ret += step.reward;
            ep_len += 1;
            let r = if cfg.normalize_reward { ret_norm.step(step.reward, step.done()) } else { step.reward };
            if cfg.normalize_obs {
                obs_rms.update(&step.obs.iter().map(|&x| x as f64).collect::<Vec<_>>());
            }
            obs_b.push(xt);
            act_b.push(action.view([-1]));
            lp_b.push(lp.view([]));
            rew_b.push(r as f32);
            term_b.push(step.terminated as i32 as f32);
            done_b.push(step.done() as i32 as f32);
            next_obs_b.push(Tensor::from_slice(&norm(&obs_rms, &step.obs)).to_device(device));
            if step.done() {
                episodes += 1;
                metrics.log("episodes", &record! {"env_step" => report.env_steps, "episode" => episodes, "episode_return" => ep_ret, "episode_length" => ep_len})?;
                ep_ret = 0.0;
                ep_len = 0;
                raw_obs = env.reset(None)?;
                if cfg.normalize_obs {
                    obs_rms.update(&raw_obs.iter().map(|&x| x as f64).collect::<Vec<_>>());
                }
            } else {
                raw_obs = step.obs;
            }
        }
        let obs_t = Tensor::cat(&obs_b, 0);
        let next_obs_t = Tensor::stack(&next_obs_b, 0);
        let (values, next_values) = tch::no_grad(|| (critic.forward(&obs_t).view([t_len, 1]), critic.forward(&next_obs_t).view([t_len, 1])));
        let col = |v: &[f32]| Tensor::from_slice(v).to_device(device).view([t_len, 1]);
        let (adv, ret) = gae(&col(&rew_b), &values, &next_values, &col(&term_b), &col(&done_b), cfg.gamma, cfg.gae_lambda);
        let batch = PpoBatch {
            obs: obs_t,
            actions: Tensor::stack(&act_b, 0),
            log_probs: Tensor::stack(&lp_b, 0),
            advantages: adv.view([-1]),
            returns: ret.view([-1]),
            values: values.view([-1]),
        };
        let value_fn = |x: &Tensor| critic.forward(x);
        let stats = update(&policy, &value_fn, &mut opt, &batch, cfg);
        updates += stats.epochs * cfg.minibatches as usize;
        bar.inc(1);
        if report.env_steps >= next_eval || it + 1 == iterations {
            next_eval += eval_every;
            let mut actor = PpoEvalActor { policy: &policy, obs_rms: cfg.normalize_obs.then_some(&obs_rms), bound, device };
            let res = evaluate(&mut eval_env, &mut actor, eval_episodes, seed + 10_000)?;
            log_eval(&mut metrics, &mut report, &res, threshold, start, updates)?;
            metrics.log("train", &record! {"env_step" => report.env_steps, "policy_loss" => stats.policy_loss, "value_loss" => stats.value_loss, "entropy" => stats.entropy, "approx_kl" => stats.approx_kl, "clip_frac" => stats.clip_frac})?;
            bar.set_message(format!("eval {:.1}", res.mean));
        }
    }
    bar.finish_and_clear();
    report.wall_s = start.elapsed().as_secs_f64();
    report.updates_per_s = updates as f64 / report.wall_s;
    vs.save(run.path.join("checkpoints").join("ppo.safetensors"))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([-1, 1])
    }

    /// Hand computation with γ = 0.9, λ = 0.5 over 4 steps: an episode truncated after step 1
    /// (bootstrapped from V(s_2^final) = 5) and one terminated at step 3.
    #[test]
    fn gae_matches_hand_computation_with_truncation_and_termination() {
        let (g, l) = (0.9f64, 0.5f64);
        let r = [1.0, 2.0, 0.5, 3.0];
        let v = [0.5, 1.0, 2.0, 1.5];
        let nv = [1.0, 5.0, 1.5, 9.0]; // V(s_{t+1}); 5.0 is the truncated episode's final state
        let term = [0.0, 0.0, 0.0, 1.0];
        let done = [0.0, 1.0, 0.0, 1.0];
        let delta: Vec<f64> = (0..4).map(|i| r[i] + g * nv[i] * (1.0 - term[i]) - v[i]).collect();
        // delta = [1 + 0.9 - 0.5, 2 + 4.5 - 1, 0.5 + 1.35 - 2, 3 - 1.5] = [1.4, 5.5, -0.15, 1.5]
        assert!((delta[1] - 5.5).abs() < 1e-12 && (delta[2] + 0.15).abs() < 1e-9);
        let a3 = delta[3];
        let a2 = delta[2] + g * l * a3;
        let a1 = delta[1]; // done at 1: no recursion into the next episode
        let a0 = delta[0] + g * l * a1;
        let f = |x: [f64; 4]| t(&x.map(|v| v as f32));
        let (adv, ret) = gae(&f(r), &f(v), &f(nv), &f(term), &f(done), g, l);
        let adv: Vec<f32> = Vec::try_from(adv.view([-1])).unwrap();
        let expect = [a0, a1, a2, a3];
        for i in 0..4 {
            assert!((adv[i] as f64 - expect[i]).abs() < 1e-5, "step {i}: {} vs {}", adv[i], expect[i]);
        }
        let ret: Vec<f32> = Vec::try_from(ret.view([-1])).unwrap();
        assert!((ret[0] as f64 - (a0 + v[0])).abs() < 1e-5);
    }

    /// A batch of trajectories recorded at once gives the same return statistics as the online
    /// normaliser fed the same episodes step by step (Chan's merge is exact), and those are the
    /// population moments of the discounted returns so far, computed by hand.
    #[test]
    fn return_normalizer_batch_matches_online_and_hand_moments() {
        let gamma = 0.5;
        // [H = 3, B = 2]; trajectory 1 terminates at step 1, so its step 2 is not recorded.
        let rewards = Tensor::from_slice(&[1.0f32, 4.0, 2.0, -2.0, 3.0, 100.0]).view([3, 2]);
        let alive = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 1.0, 0.0]).view([3, 2]);
        let mut batch = ReturnNormalizer::new(gamma);
        batch.observe(&rewards, &alive);
        let mut online = ReturnNormalizer::new(gamma);
        for (r, done) in [(1.0, false), (2.0, false), (3.0, true), (4.0, false), (-2.0, true)] {
            online.step(r, done);
        }
        // G: trajectory 0: 1, 2.5, 4.25; trajectory 1: 4, 0.
        let g = [1.0, 2.5, 4.25, 4.0, 0.0];
        let mean = g.iter().sum::<f64>() / 5.0;
        let var = g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0;
        assert!((batch.scale() - online.scale()).abs() < 1e-9, "{} vs {}", batch.scale(), online.scale());
        assert!((batch.scale() - 1.0 / var.sqrt()).abs() < 1e-4, "{} vs {}", batch.scale(), 1.0 / var.sqrt());
        let scaled: Vec<f32> = Vec::try_from(batch.apply(&rewards).view([-1])).unwrap();
        let k = batch.scale();
        for (got, r) in scaled.iter().zip([1.0, 4.0, 2.0, -2.0, 3.0, 100.0]) {
            assert!((*got as f64 - (r * k).clamp(-10.0, 10.0)).abs() < 1e-5, "{got} vs {r} x {k}");
        }
        assert_eq!(scaled[5], 10.0, "clipped at 10");
        // Only the dead step's 100 · k hits the clip, so it counts only once the step is live.
        assert_eq!(batch.clipped_fraction(&rewards, &alive), 0.0);
        assert!((batch.clipped_fraction(&rewards, &alive.ones_like()) - 1.0 / 6.0).abs() < 1e-12);
    }

    /// `updates` PPO updates on a one-step problem with reward -(a - 0.7)² from seed `seed`; returns
    /// each update's stats and the policy's final mean at observation 0.
    fn bandit(seed: i64, lr: f64, cfg: &PpoConfig, updates: usize) -> (Vec<PpoStats>, f64) {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let policy = GaussianMlpPolicy::new(vs.root(), 2, 1, &[16]);
        let critic = value_net(vs.root() / "critic", 2, &[16]);
        let mut opt = Adam::for_stores(&[&vs], AdamConfig::lr(lr)).unwrap();
        let stats = (0..updates)
            .map(|_| {
                let obs = Tensor::randn([256, 2], (Kind::Float, Device::Cpu));
                let (act, lp) = tch::no_grad(|| {
                    let (m, s) = policy.dist(&obs);
                    let a = &m + s.exp() * m.randn_like();
                    let lp = log_prob(&a, &m, &s);
                    (a, lp)
                });
                let r = -(act.squeeze_dim(1) - 0.7).square();
                let v = tch::no_grad(|| critic.forward(&obs).view([-1]));
                let batch = PpoBatch { obs, actions: act, log_probs: lp, advantages: &r - &v, returns: r, values: v };
                update(&policy, &|x: &Tensor| critic.forward(x), &mut opt, &batch, cfg)
            })
            .collect();
        let (m, _) = policy.dist(&Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)));
        (stats, f64::try_from(m).unwrap())
    }

    /// On the bandit PPO moves the Gaussian mean to 0.7.
    #[test]
    fn ppo_update_improves_a_one_step_bandit() {
        let (_, m) = bandit(0, 3e-3, &PpoConfig { minibatches: 4, ..Default::default() }, 40);
        assert!((m - 0.7).abs() < 0.15, "mean {m}");
    }

    #[test]
    fn adapt_lr_follows_the_rl_games_rule() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-15;
        assert!(close(adapt_lr(1e-3, 0.05, 0.01), 1e-3 / 1.5));
        assert!(close(adapt_lr(1e-3, 0.001, 0.01), 1.5e-3));
        assert!(close(adapt_lr(1e-3, 0.01, 0.01), 1e-3));
        assert!(close(adapt_lr(1e-3, 0.02, 0.01), 1e-3), "2x desired is still inside");
        assert!(close(adapt_lr(1.2e-6, 1.0, 0.01), 1e-6));
        assert!(close(adapt_lr(8e-3, 0.0, 0.01), 1e-2));
    }

    #[test]
    fn desired_kl_is_refused_with_annealing_and_when_not_positive() {
        let err = PpoConfig { desired_kl: Some(0.01), ..Default::default() }.validate("ppo").unwrap_err().to_string();
        assert!(err.contains("`ppo.desired_kl`") && err.contains("anneal_lr"), "{err}");
        let err = PpoConfig { desired_kl: Some(0.0), anneal_lr: false, ..Default::default() }.validate("redm.generator").unwrap_err().to_string();
        assert!(err.contains("`redm.generator.desired_kl`") && err.contains("got 0"), "{err}");
        assert!(PpoConfig { target_kl: Some(f64::NAN), ..Default::default() }.validate("ppo").is_err());
        assert!(PpoConfig { desired_kl: Some(0.01), anneal_lr: false, ..Default::default() }.validate("ppo").is_ok());
    }

    /// Each bandit update's mean approx KL and the rate after it.
    fn bandit_updates(lr: f64, desired_kl: Option<f64>, updates: usize) -> Vec<(f64, f64)> {
        let cfg = PpoConfig { minibatches: 4, update_epochs: 5, anneal_lr: false, desired_kl, ..Default::default() };
        bandit(1, lr, &cfg, updates).0.iter().map(|st| (st.approx_kl, st.lr)).collect()
    }

    /// A step size 30x too large leaves the trust region at a fixed rate; the adaptive rate cuts it
    /// until the KL is near the desired one, and raises one that is far too small.
    #[test]
    fn desired_kl_moves_the_rate_toward_the_trust_region() {
        let fixed = bandit_updates(0.1, None, 6);
        let adaptive = bandit_updates(0.1, Some(0.01), 6);
        let (kl_fixed, lr_fixed) = fixed[5];
        let (kl_adaptive, lr_adaptive) = adaptive[5];
        assert_eq!(lr_fixed, 0.1);
        assert!(kl_fixed > 0.05, "fixed rate: KL {kl_fixed}");
        assert!(lr_adaptive < 0.01 && kl_adaptive < 0.5 * kl_fixed, "adaptive: lr {lr_adaptive}, KL {kl_adaptive} (fixed: {kl_fixed})");
        let (_, lr_small) = bandit_updates(1e-6, Some(0.01), 2)[1];
        assert!(lr_small > 1e-4, "a rate of 1e-6 rose only to {lr_small}");
    }
}
