//! Soft Actor-Critic for continuous actions, after CleanRL's `sac_continuous_action.py`:
//! twin Q critics with Polyak targets, auto-tuned entropy with target -|A|, delayed actor updates
//! (`policy_delay` actor steps every `policy_delay` critic steps), bootstrapping on truncation but
//! not on termination.
//!
//! With `context_len > 0` it is the context-conditioned SAC of ReDM's adaptive policy (paper
//! Algorithm 3): actor and critics take (s, z) with z = φ(window of the last K transitions). The
//! encoder is trained through the critic loss; the actor reads a detached z (as in PEARL), and the
//! target critic has a Polyak-averaged copy of the encoder.

use crate::checkpoint;
use crate::encoder::{transition_features, ContextEncoder, EncoderConfig};
use crate::eval::{evaluate, ContextActor, EvalResult};
use crate::gym::{Env, GymEnv, Step};
use crate::nn::{TanhGaussianActor, TwinQ};
use crate::optim::{polyak_update, Adam, AdamConfig, FlatParams, OptimState};
use crate::record;
use crate::rl::buffer::{Batch, ReplayBuffer};
use crate::rl::{log_eval, OnlineReport, OnlineSpec};
use crate::run::RunDir;
use crate::tasks::{Mirror, Task};
use anyhow::{bail, Result};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tch::nn;
use tch::{Device, Kind, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden widths of actor and critics (CleanRL: 256 x 256).
    pub hidden: Vec<i64>,
    pub q_lr: f64,
    pub policy_lr: f64,
    pub batch_size: i64,
    pub gamma: f64,
    pub tau: f64,
    /// Critic updates per round of (as many) actor updates.
    pub policy_delay: u64,
    /// Environment steps with uniform random actions before learning starts.
    pub learning_starts: i64,
    /// Online training: each warm-up action is held for this many env steps (redrawn at every
    /// episode start). 1 = CleanRL's i.i.d. actions. Not in SAC: held actions explore like a
    /// bang-bang controller, which reaches MountainCar's goal at coef 2.0 where i.i.d. ones never
    /// do (results/zero_data_table_s63/).
    pub warmup_hold: u64,
    pub buffer_size: i64,
    /// Tune α (from 1) towards the target entropy -|A|; otherwise α stays at `alpha`.
    pub autotune: bool,
    pub alpha: f64,
    /// Polyak rate of the deployed policy: with τ > 0 an average of the actor's and the context
    /// encoder's weights follows every round of actor updates, i.e. every `policy_delay` updates
    /// (avg ← avg + τ (θ − avg)), and evaluation,
    /// exports and the finished run's policy use it while training goes on with θ (not in SAC or
    /// the paper: it damps the policy's swings between nearby updates). 0 = the last weights.
    pub average_tau: f64,
    /// Deploy the mirror-symmetric part of the policy under the task's mirror symmetry
    /// ([`Task::mirror`], [`Sac::deployed_dist`]): the deployed action at a mirrored state (and
    /// context) is the mirror of its action there. Training acts and learns as without it (not in
    /// SAC or the paper: the policy learnt in non-symmetric candidates has a bias at the symmetric
    /// state that drives the real InvertedPendulum's cart to the rail). Off by default.
    pub mirror_policy: bool,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: vec![256, 256],
            q_lr: 1e-3,
            policy_lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            policy_delay: 2,
            learning_starts: 5000,
            warmup_hold: 1,
            buffer_size: 1_000_000,
            autotune: true,
            alpha: 0.2,
            average_tau: 0.0,
            mirror_policy: false,
        }
    }
}

/// Losses of one update (actor/alpha losses only on steps that updated the actor).
#[derive(Clone, Debug, Default, Serialize)]
pub struct SacStats {
    pub critic_loss: f64,
    pub q_mean: f64,
    pub actor_loss: Option<f64>,
    pub alpha: f64,
    pub entropy: Option<f64>,
}

pub struct Sac {
    pub actor_vs: nn::VarStore,
    pub critic_vs: nn::VarStore,
    target_vs: nn::VarStore,
    alpha_vs: nn::VarStore,
    pub actor: TanhGaussianActor,
    critic: TwinQ,
    target: TwinQ,
    pub encoder: Option<ContextEncoder>,
    target_encoder: Option<ContextEncoder>,
    log_alpha: Tensor,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    /// The target store's variables in one buffer, lined up with `critic_opt`'s (Polyak).
    target_params: FlatParams,
    target_entropy: f64,
    pub cfg: SacConfig,
    /// The encoder's architecture (None without context), for exports that rebuild it.
    pub encoder_cfg: Option<EncoderConfig>,
    pub context_len: i64,
    pub updates: u64,
    /// Bounds of the soft TD target (MAPLE's Q-target clip, set by the offline trainer); None:
    /// unclipped, as in CleanRL.
    pub target_clip: Option<(f64, f64)>,
    /// The deployed policy's averaged weights (`average_tau` > 0; empty otherwise) as
    /// `actor.*` / `encoder.*`, and each one's live variable.
    average_vs: nn::VarStore,
    average: Vec<(Tensor, Tensor)>,
    /// `sac.mirror_policy`'s mirror and its sign rows, set by [`Sac::with_mirror`].
    mirror: Option<MirrorSigns>,
}

/// A [`Mirror`] with its signs as rows that multiply observations [1, o], actions [1, a] and
/// context windows of transition features (s, a, s' − s) [1, 1, 2o + a].
struct MirrorSigns {
    mirror: Mirror,
    obs: Tensor,
    act: Tensor,
    features: Tensor,
}

impl Sac {
    /// `encoder`: Some for the context-conditioned variant.
    pub fn new(obs_dim: i64, act_dim: i64, action_bound: f64, cfg: &SacConfig, encoder: Option<&EncoderConfig>, device: Device) -> Result<Sac> {
        if !(0.0..=1.0).contains(&cfg.average_tau) {
            bail!("key `sac.average_tau`: expected a Polyak rate in [0, 1] (0 = off), got {}", cfg.average_tau);
        }
        let actor_vs = nn::VarStore::new(device);
        let critic_vs = nn::VarStore::new(device);
        let mut target_vs = nn::VarStore::new(device);
        let alpha_vs = nn::VarStore::new(device);
        let feature_dim = 2 * obs_dim + act_dim;
        let z_dim = encoder.map(|e| e.z_dim).unwrap_or(0);
        let input = obs_dim + z_dim;
        let actor = TanhGaussianActor::new(actor_vs.root(), input, &cfg.hidden, act_dim, action_bound);
        let critic = TwinQ::new(critic_vs.root(), input, act_dim, &cfg.hidden);
        let target = TwinQ::new(target_vs.root(), input, act_dim, &cfg.hidden);
        let enc = encoder.map(|e| ContextEncoder::new(critic_vs.root() / "encoder", feature_dim, e));
        let target_enc = encoder.map(|e| ContextEncoder::new(target_vs.root() / "encoder", feature_dim, e));
        target_vs.copy(&critic_vs)?;
        // CleanRL starts a tuned temperature at α = 1 (log α = 0); a fixed one is `alpha`.
        let log_alpha = alpha_vs.root().var("log_alpha", &[1], nn::Init::Const(if cfg.autotune { 0.0 } else { cfg.alpha.ln() }));
        let average_vs = nn::VarStore::new(device);
        let mut average = Vec::new();
        if cfg.average_tau > 0.0 {
            let encoder_vars = critic_vs.variables().into_iter().filter(|(name, _)| name.starts_with("encoder."));
            let live = actor_vs.variables().into_iter().map(|(name, t)| (format!("actor.{name}"), t)).chain(encoder_vars);
            for (name, t) in live {
                average.push((copy_var(average_vs.root(), &name, &t), t));
            }
        }
        Ok(Sac {
            actor_opt: Adam::for_stores(&[&actor_vs], AdamConfig::lr(cfg.policy_lr))?,
            critic_opt: Adam::for_stores(&[&critic_vs], AdamConfig::lr(cfg.q_lr))?,
            alpha_opt: Adam::for_stores(&[&alpha_vs], AdamConfig::lr(cfg.q_lr))?,
            target_params: FlatParams::of_stores(&[&target_vs])?,
            actor_vs,
            critic_vs,
            target_vs,
            alpha_vs,
            actor,
            critic,
            target,
            encoder: enc,
            target_encoder: target_enc,
            log_alpha,
            target_entropy: -(act_dim as f64),
            cfg: cfg.clone(),
            encoder_cfg: encoder.cloned(),
            context_len: encoder.map(|e| e.context_len).unwrap_or(0),
            updates: 0,
            target_clip: None,
            average_vs,
            average,
            mirror: None,
        })
    }

    /// With `sac.mirror_policy`, makes the deployed policy symmetric under `task`'s
    /// [`Task::mirror`] ([`Sac::deployed_dist`]); without it, returns the policy unchanged.
    pub fn with_mirror(mut self, task: Task) -> Result<Sac> {
        if !self.cfg.mirror_policy {
            return Ok(self);
        }
        let Some(mirror) = task.mirror() else {
            bail!("key `sac.mirror_policy`: task {task} has no mirror symmetry (Task::mirror: inverted-pendulum and acrobot have one); set it to false");
        };
        let device = self.actor_vs.device();
        let row = |v: &[f64]| Tensor::from_slice(v).to_kind(Kind::Float).to_device(device).unsqueeze(0);
        let (obs, act, features) = (row(&mirror.obs), row(&mirror.act), row(&mirror.features()).unsqueeze(0));
        self.mirror = Some(MirrorSigns { mirror, obs, act, features });
        Ok(self)
    }

    /// The mirror the deployed policy is symmetric under (None: the policy as trained).
    pub fn mirror(&self) -> Option<&Mirror> {
        self.mirror.as_ref().map(|m| &m.mirror)
    }

    /// Runs `f` on the deployed policy: with `average_tau` > 0 the averaged weights stand in for
    /// the live ones during `f` and are swapped back after it (exactly); otherwise `f(self)`.
    pub fn with_average<T>(&self, f: impl FnOnce(&Sac) -> T) -> T {
        if self.average.is_empty() {
            return f(self);
        }
        let live: Vec<Tensor> = self.average.iter().map(|(_, var)| var.detach().copy()).collect();
        self.put_average();
        let out = f(self);
        tch::no_grad(|| {
            for ((_, var), kept) in self.average.iter().zip(&live) {
                var.shallow_clone().copy_(kept);
            }
        });
        out
    }

    /// Makes the deployed policy the live one for good (a finished run's policy, an export, the
    /// start of fine-tuning); a no-op without `average_tau`.
    pub fn adopt_average(&mut self) {
        self.put_average();
    }

    /// Writes the averaged weights into the live variables.
    fn put_average(&self) {
        tch::no_grad(|| {
            for (avg, var) in &self.average {
                var.shallow_clone().copy_(avg);
            }
        });
    }

    /// avg ← avg + τ (θ − avg) for trained weights; fixed ones (the encoder's fitted input
    /// scaler) are copied.
    fn update_average(&self, tau: f64) {
        tch::no_grad(|| {
            for (avg, var) in &self.average {
                if var.requires_grad() {
                    let _ = avg.shallow_clone().lerp_(var, tau);
                } else {
                    avg.shallow_clone().copy_(var);
                }
            }
        });
    }

    pub fn alpha(&self) -> f64 {
        f64::try_from(self.log_alpha.exp()).unwrap_or(f64::NAN)
    }

    /// Actor/critic input: obs, or [obs, z].
    fn input(obs: &Tensor, z: Option<&Tensor>) -> Tensor {
        match z {
            Some(z) => Tensor::cat(&[obs, z], -1),
            None => obs.shallow_clone(),
        }
    }

    /// Fits the context encoder's feature standardisation (`encoder.standardize_inputs`) to the
    /// transitions stored in `buffer`, the same for the target encoder; a no-op without it.
    pub fn fit_context_scaler(&self, buffer: &ReplayBuffer) {
        let (obs, act, _, next_obs, _) = buffer.contents();
        let features = transition_features(&obs, &act, &next_obs);
        for e in self.encoder.iter().chain(&self.target_encoder) {
            e.fit_scaler(&features);
        }
        self.update_average(0.0);
    }

    /// z for windows (None without encoder).
    pub fn context(&self, window: Option<(&Tensor, &Tensor)>) -> Option<Tensor> {
        match (&self.encoder, window) {
            (Some(e), Some((w, v))) => Some(e.forward(w, v)),
            _ => None,
        }
    }

    /// Actions for a batch of observations (and their windows for the context variant), no grad:
    /// the deployed policy's deterministic action ([`Sac::deployed_dist`]) or a sample of the
    /// policy that trains.
    pub fn act(&self, obs: &Tensor, window: Option<(&Tensor, &Tensor)>, deterministic: bool) -> Tensor {
        tch::no_grad(|| {
            if deterministic {
                self.actor.squash(&self.deployed_dist(obs, window).0)
            } else {
                let z = self.context(window);
                self.actor.sample(&Self::input(obs, z.as_ref())).action
            }
        })
    }

    /// The deployed policy's pre-tanh Gaussian (mean, log-std) at `obs` with its `window`: the
    /// actor's, or with `sac.mirror_policy` (mirror M = (M_s, M_a)) its symmetric part
    /// μ = ½[μ(s, c) + M_a μ(M_s s, M c)], log σ = ½[log σ(s, c) + log σ(M_s s, M c)], so that the
    /// action at the mirrored state and context is exactly M_a times the action at (s, c). Both
    /// halves go through the networks as one batch.
    pub fn deployed_dist(&self, obs: &Tensor, window: Option<(&Tensor, &Tensor)>) -> (Tensor, Tensor) {
        let dist = |obs: &Tensor, window: Option<(&Tensor, &Tensor)>| self.actor.dist(&Self::input(obs, self.context(window).as_ref()));
        let Some(m) = &self.mirror else {
            return dist(obs, window);
        };
        let both = Tensor::cat(&[obs.shallow_clone(), obs * &m.obs], 0);
        let windows = window.map(|(w, v)| (Tensor::cat(&[w.shallow_clone(), w * &m.features], 0), Tensor::cat(&[v, v], 0)));
        let (mean, log_std) = dist(&both, windows.as_ref().map(|(w, v)| (w, v)));
        // `chunk`, not a narrow by the batch size, which a trace would freeze.
        let (mean, log_std) = (mean.chunk(2, 0), log_std.chunk(2, 0));
        ((&mean[0] + &mean[1] * &m.act) * 0.5, (&log_std[0] + &log_std[1]) * 0.5)
    }

    /// One SAC update on a minibatch from `buffer`.
    pub fn update(&mut self, buffer: &ReplayBuffer) -> SacStats {
        let batch = buffer.sample(self.cfg.batch_size, self.context_len);
        self.update_on(&batch)
    }

    pub fn update_on(&mut self, b: &Batch) -> SacStats {
        let alpha = self.log_alpha.exp().detach();
        let ctx = b.context.as_ref();
        // Target: r + γ (1 - terminated) (min Q'(s', a') - α log π(a'|s')), a' ~ π(s', z').
        let y = tch::no_grad(|| {
            let z_next = ctx.and_then(|c| self.encoder.as_ref().map(|e| e.forward(&c.next_window, &c.next_valid)));
            let z_next_t = ctx.and_then(|c| self.target_encoder.as_ref().map(|e| e.forward(&c.next_window, &c.next_valid)));
            let next = self.actor.sample(&Self::input(&b.next_obs, z_next.as_ref()));
            let (q1, q2) = self.target.forward(&Self::input(&b.next_obs, z_next_t.as_ref()), &next.action);
            let soft = q1.minimum(&q2) - &alpha * &next.log_prob;
            let y: Tensor = &b.rew + (1.0 - &b.terminated) * self.cfg.gamma * soft;
            match self.target_clip {
                Some((lo, hi)) => y.clamp(lo, hi),
                None => y,
            }
        });
        let z = ctx.and_then(|c| self.encoder.as_ref().map(|e| e.forward(&c.window, &c.valid)));
        let x = Self::input(&b.obs, z.as_ref());
        let (q1, q2) = self.critic.forward(&x, &b.act);
        let critic_loss = q1.mse_loss(&y, tch::Reduction::Mean) + q2.mse_loss(&y, tch::Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);
        let mut stats = SacStats {
            critic_loss: f64::try_from(&critic_loss).unwrap_or(f64::NAN),
            q_mean: f64::try_from(q1.mean(Kind::Float)).unwrap_or(f64::NAN),
            alpha: f64::try_from(&alpha).unwrap_or(f64::NAN),
            ..Default::default()
        };

        if self.updates % self.cfg.policy_delay == 0 {
            let x = x.detach();
            // The actor's optimiser differentiates for the actor's weights only, so the critics'
            // weight gradients are never computed (dQ/da is all the actor loss needs).
            for _ in 0..self.cfg.policy_delay {
                let alpha = self.log_alpha.exp().detach();
                let pi = self.actor.sample(&x);
                let (q1, q2) = self.critic.forward(&x, &pi.action);
                let actor_loss = (&alpha * &pi.log_prob - q1.minimum(&q2)).mean(Kind::Float);
                self.actor_opt.backward_step(&actor_loss);
                stats.actor_loss = Some(f64::try_from(&actor_loss).unwrap_or(f64::NAN));
                stats.entropy = Some(-f64::try_from(pi.log_prob.mean(Kind::Float)).unwrap_or(f64::NAN));
                if self.cfg.autotune {
                    // CleanRL resamples from the updated actor for the temperature loss.
                    let log_prob = tch::no_grad(|| self.actor.sample(&x).log_prob);
                    let alpha_loss = (-self.log_alpha.exp() * (log_prob + self.target_entropy)).mean(Kind::Float);
                    self.alpha_opt.backward_step(&alpha_loss);
                }
            }
            self.update_average(self.cfg.average_tau);
        }
        polyak_update(&mut self.target_params, &self.critic_opt.params, self.cfg.tau);
        self.updates += 1;
        stats
    }

    /// Networks, targets, log α, the update counter and the three optimisers' states in one
    /// safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let updates = Tensor::from_slice(&[self.updates as i64]);
        let opt = self.optim_state();
        checkpoint::save(path, &self.stores(), &[&[("updates", &updates)][..], &opt.entries()].concat())
    }

    /// Loads what [`Sac::save`] wrote; returns whether the file had the optimiser states (files
    /// from before they were saved load without, and Adam restarts).
    pub fn load(&mut self, path: &Path) -> Result<bool> {
        let updates = Tensor::zeros([1], (Kind::Int64, Device::Cpu));
        let opt = self.optim_state();
        let restored = checkpoint::load(path, &self.stores(), &[("updates", &updates)], &opt.entries())?;
        if restored {
            opt.restore_steps(&mut [&mut self.actor_opt, &mut self.critic_opt, &mut self.alpha_opt])?;
        }
        self.updates = i64::try_from(&updates)? as u64;
        Ok(restored)
    }

    fn optim_state(&self) -> OptimState {
        OptimState::of(&[("actor_opt", &self.actor_opt), ("critic_opt", &self.critic_opt), ("alpha_opt", &self.alpha_opt)])
    }

    /// The stores a checkpoint holds; `average` only where there is one (older files load).
    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut stores = vec![("actor", &self.actor_vs), ("critic", &self.critic_vs), ("target", &self.target_vs), ("alpha", &self.alpha_vs)];
        if !self.average.is_empty() {
            stores.push(("average", &self.average_vs));
        }
        stores
    }
}

/// A copy of `t` in `root` under the dotted `name` (as `VarStore::variables` names it).
fn copy_var(root: nn::Path, name: &str, t: &Tensor) -> Tensor {
    let mut parts: Vec<&str> = name.split('.').collect();
    let leaf = parts.pop().expect("a variable name");
    let path = parts.iter().fold(root, |p, part| p / *part);
    tch::no_grad(|| path.var_copy(leaf, t))
}

/// What [`train_online_with`] reports as it goes: dataset collection records the training steps
/// (D4RL's medium-replay) and stops at a target return (medium); plain training observes nothing.
pub trait OnlineObserver {
    /// After every env step: the observation acted on, the action taken and the outcome.
    fn step(&mut self, _obs: &[f32], _action: &[f32], _step: &Step) -> Result<()> {
        Ok(())
    }
    /// After every evaluation of the deterministic policy; `true` stops training there.
    fn evaluated(&mut self, _sac: &Sac, _env_step: i64, _result: &EvalResult) -> Result<bool> {
        Ok(false)
    }
}

impl OnlineObserver for () {}

/// Online SAC through the bridge (CleanRL's loop: uniform random actions for `learning_starts`
/// steps, each held for `warmup_hold` steps, then one update per env step). Evaluates the deterministic policy every `eval_every`
/// steps, writes metrics as it goes and the final checkpoint to `checkpoints/sac.safetensors`.
pub fn train_online(spec: &OnlineSpec, cfg: &SacConfig, run: &RunDir) -> Result<(Sac, OnlineReport)> {
    train_online_with(spec, cfg, run, &mut ())
}

/// [`train_online`] with an observer that sees every step and may stop training at an evaluation
/// (the report and the checkpoint then describe the policy at that evaluation).
pub fn train_online_with(spec: &OnlineSpec, cfg: &SacConfig, run: &RunDir, observer: &mut dyn OnlineObserver) -> Result<(Sac, OnlineReport)> {
    let task = spec.task;
    let mut env = GymEnv::for_task(task, spec.param)?;
    let mut eval_env = GymEnv::for_task(task, spec.param)?;
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let bound = task.action_bound();
    let mut sac = Sac::new(o, a, bound, cfg, None, spec.device)?.with_mirror(task)?;
    let mut buffer = ReplayBuffer::new(cfg.buffer_size.min(spec.total_steps), o, a, spec.device);
    let mut rng = StdRng::seed_from_u64(spec.seed ^ 0x5AC);
    let mut metrics = run.metrics()?;
    let mut report = OnlineReport::new();
    let bar = crate::run::progress(spec.total_steps as u64, "sac");
    let start = Instant::now();
    let row = |v: &[f32]| Tensor::from_slice(v).to_device(spec.device).unsqueeze(0);
    let mut obs = env.reset(Some(spec.seed))?;
    let (mut ep_ret, mut ep_len, mut episodes) = (0.0, 0, 0);
    let mut last = SacStats::default();
    let mut learn_time = 0.0;
    let mut held: Vec<f32> = Vec::new();
    for step in 1..=spec.total_steps {
        let action: Vec<f32> = if step <= cfg.learning_starts {
            if ep_len % cfg.warmup_hold == 0 {
                held = (0..a).map(|_| rng.random_range(-bound..=bound) as f32).collect();
            }
            held.clone()
        } else {
            Vec::try_from(sac.act(&row(&obs), None, false).view([-1]))?
        };
        let st = env.step(&action)?;
        observer.step(&obs, &action, &st)?;
        report.env_steps = step;
        buffer.push(&row(&obs), &row(&action), &Tensor::from_slice(&[st.reward as f32]), &row(&st.obs), &Tensor::from_slice(&[st.terminated as i32 as f32]), st.done());
        ep_ret += st.reward;
        ep_len += 1;
        if st.done() {
            episodes += 1;
            metrics.log("episodes", &record! {"env_step" => step, "episode" => episodes, "episode_return" => ep_ret, "episode_length" => ep_len})?;
            bar.set_message(format!("episode return {ep_ret:.1}"));
            (ep_ret, ep_len) = (0.0, 0);
            obs = env.reset(None)?;
        } else {
            obs = st.obs;
        }
        if step > cfg.learning_starts {
            let t = Instant::now();
            last = sac.update(&buffer);
            learn_time += t.elapsed().as_secs_f64();
        }
        if step % spec.eval_every == 0 || step == spec.total_steps {
            let res = sac.with_average(|sac| evaluate(&mut eval_env, &mut ContextActor::new(sac, task, spec.device), spec.eval_episodes, spec.seed + 10_000))?;
            super::ensure_finite("critic_loss", last.critic_loss, &format!("env step {step}"))?;
            log_eval(&mut metrics, &mut report, &res, spec.threshold, start, sac.updates as usize)?;
            metrics.log("train", &record! {"env_step" => step, "critic_loss" => last.critic_loss, "q_mean" => last.q_mean, "actor_loss" => last.actor_loss, "alpha" => last.alpha, "entropy" => last.entropy})?;
            if sac.with_average(|sac| observer.evaluated(sac, step, &res))? {
                break;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    report.wall_s = start.elapsed().as_secs_f64();
    report.updates_per_s = sac.updates as f64 / learn_time.max(1e-9);
    sac.save(&run.path.join("checkpoints").join("sac.safetensors"))?;
    sac.adopt_average();
    Ok((sac, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::EncoderKind;

    fn filled_buffer() -> ReplayBuffer {
        let mut b = ReplayBuffer::new(512, 3, 1, Device::Cpu);
        for ep in 0..8 {
            let n = 32;
            let o = Tensor::randn([n, 3], (Kind::Float, Device::Cpu));
            let a = Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let r = a.squeeze_dim(1) * -1.0;
            let term = Tensor::zeros([n], (Kind::Float, Device::Cpu));
            if ep % 2 == 0 {
                let _ = term.get(n - 1).fill_(1.0);
            }
            b.push(&o, &a, &r, &(&o + 0.1), &term, true);
        }
        b
    }

    /// The deployed policy's average follows avg + τ (θ − avg) after an actor update, for the
    /// actor and the encoder (the critics' store) alike; `with_average` acts with it and puts the
    /// live weights back exactly; a checkpoint carries it; `adopt_average` makes it the policy.
    #[test]
    fn the_averaged_policy_follows_the_weights_at_its_rate() {
        tch::manual_seed(3);
        let enc = EncoderConfig { kind: EncoderKind::Transformer, context_len: 4, z_dim: 4, d_model: 8, heads: 2, standardize_inputs: true, ..Default::default() };
        let cfg = SacConfig { hidden: vec![16, 16], batch_size: 32, policy_delay: 1, average_tau: 0.25, ..Default::default() };
        let mut sac = Sac::new(3, 1, 2.0, &cfg, Some(&enc), Device::Cpu).unwrap();
        let buf = filled_buffer();
        sac.fit_context_scaler(&buf);
        // Copies: `variables()` hands out the live tensors themselves.
        let vars = |vs: &nn::VarStore| vs.variables().into_iter().map(|(n, t)| (n, t.copy())).collect::<std::collections::HashMap<_, _>>();
        let (actor0, critic0) = (vars(&sac.actor_vs), vars(&sac.critic_vs));
        sac.update(&buf);
        let (actor1, critic1, avg) = (vars(&sac.actor_vs), vars(&sac.critic_vs), vars(&sac.average_vs));
        assert_eq!(avg.len(), actor1.len() + critic1.keys().filter(|n| n.starts_with("encoder.")).count());
        for (name, live0, live1) in [("actor.mean.weight", &actor0["mean.weight"], &actor1["mean.weight"]), ("encoder.readout", &critic0["encoder.readout"], &critic1["encoder.readout"])] {
            assert!(!bool::try_from(live0.allclose(live1, 0.0, 0.0, false)).unwrap(), "{name} did not train");
            let expected = live0 + (live1 - live0) * 0.25;
            assert!(bool::try_from(avg[name].allclose(&expected, 1e-6, 1e-7, false)).unwrap(), "{name}");
        }
        // The fitted scaler is the live one, not averaged.
        assert!(bool::try_from(avg["encoder.input_std"].allclose(&critic1["encoder.input_std"], 0.0, 0.0, false)).unwrap());
        assert!(!bool::try_from(critic1["encoder.input_std"].eq(1.0).all()).unwrap());

        let b = buf.sample(16, sac.context_len);
        let win = b.context.as_ref().map(|c| (&c.window, &c.valid));
        let live_actions = sac.act(&b.obs, win, true);
        let averaged = sac.with_average(|s| s.act(&b.obs, win, true));
        assert!(!bool::try_from(live_actions.allclose(&averaged, 1e-6, 1e-6, false)).unwrap(), "the average acts like the live policy");
        assert!(bool::try_from(sac.act(&b.obs, win, true).allclose(&live_actions, 0.0, 0.0, false)).unwrap(), "with_average left other weights behind");

        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sac.safetensors");
        sac.save(&p).unwrap();
        let mut other = Sac::new(3, 1, 2.0, &cfg, Some(&enc), Device::Cpu).unwrap();
        other.load(&p).unwrap();
        assert!(bool::try_from(other.act(&b.obs, win, true).allclose(&live_actions, 0.0, 0.0, false)).unwrap());
        other.adopt_average();
        assert!(bool::try_from(other.act(&b.obs, win, true).allclose(&averaged, 0.0, 0.0, false)).unwrap());
        // Off (the default), nothing extra is kept and the checkpoint has no average.
        let plain = Sac::new(3, 1, 2.0, &SacConfig { average_tau: 0.0, ..cfg.clone() }, Some(&enc), Device::Cpu).unwrap();
        assert!(plain.average_vs.variables().is_empty());
        let err = Sac::new(3, 1, 2.0, &SacConfig { average_tau: 1.5, ..cfg.clone() }, None, Device::Cpu).err().expect("a rate above 1 is refused");
        assert!(err.to_string().contains("sac.average_tau"), "{err}");
    }

    #[test]
    fn save_load_gives_identical_actions_and_values_for_both_variants() {
        for enc in [None, Some(EncoderConfig { kind: EncoderKind::Gru, context_len: 4, gru_hidden: 8, ..Default::default() })] {
            tch::manual_seed(0);
            let cfg = SacConfig { hidden: vec![16, 16], batch_size: 32, ..Default::default() };
            let mut sac = Sac::new(3, 1, 2.0, &cfg, enc.as_ref(), Device::Cpu).unwrap();
            let buf = filled_buffer();
            for _ in 0..5 {
                sac.update(&buf);
            }
            let d = tempfile::tempdir().unwrap();
            let p = d.path().join("sac.safetensors");
            sac.save(&p).unwrap();
            let mut other = Sac::new(3, 1, 2.0, &cfg, enc.as_ref(), Device::Cpu).unwrap();
            assert!(other.load(&p).unwrap(), "the optimiser states were not restored");
            assert_eq!(other.updates, 5);
            assert_eq!(other.alpha(), sac.alpha());
            let b = buf.sample(16, sac.context_len);
            let win = b.context.as_ref().map(|c| (&c.window, &c.valid));
            let a1 = sac.act(&b.obs, win, true);
            let a2 = other.act(&b.obs, win, true);
            assert!(bool::try_from(a1.allclose(&a2, 0.0, 0.0, false)).unwrap());
            assert!(bool::try_from(a1.abs().le(2.0).all()).unwrap());

            // Resuming is exact: the same updates after the load give the same networks as
            // without the save (Adam's moments and bias correction carried over).
            for learner in [&mut sac, &mut other] {
                tch::manual_seed(7);
                for _ in 0..3 {
                    learner.update(&buf);
                }
            }
            for (vs_a, vs_b) in [(&sac.actor_vs, &other.actor_vs), (&sac.critic_vs, &other.critic_vs), (&sac.alpha_vs, &other.alpha_vs)] {
                for (name, t) in vs_a.variables() {
                    assert!(t.equal(&vs_b.variables()[&name]), "{name} differs after resumed updates");
                }
            }

            // A file written before optimiser states were saved still loads.
            let old = d.path().join("old.safetensors");
            checkpoint::save(&old, &sac.stores(), &[("updates", &Tensor::from_slice(&[5i64]))]).unwrap();
            let mut fresh = Sac::new(3, 1, 2.0, &cfg, enc.as_ref(), Device::Cpu).unwrap();
            assert!(!fresh.load(&old).unwrap());
            assert_eq!(fresh.updates, 5);
        }
    }

    /// A hidden sign c per episode that only the history reveals (each transition has s' - s =
    /// shift·c) and reward c·a with γ = 0: without context every action has expected reward 0; a
    /// context policy must read c from the window and act with its sign from the second step on.
    /// At shift 0.1 it does so in the task's units; at 1e-3 (MountainCar's Δv next to s ~ 1) only
    /// with `standardize_inputs`, and without it the policy stays blind.
    #[test]
    fn context_sac_identifies_a_hidden_parameter_from_history() {
        use EncoderKind::{Gru, Transformer};
        for (kind, shift, standardize, identifies) in [(Transformer, 0.1, false, true), (Gru, 0.1, false, true), (Transformer, 1e-3, true, true), (Gru, 1e-3, true, true), (Transformer, 1e-3, false, false)] {
            tch::manual_seed(4);
            let opts = (Kind::Float, Device::Cpu);
            let (episodes, t) = (300i64, 6i64);
            let mut b = ReplayBuffer::new(episodes * t, 1, 1, Device::Cpu);
            let mut signs = Vec::new();
            for e in 0..episodes {
                let c = if e % 2 == 0 { 1.0 } else { -1.0 };
                signs.push(c);
                let o = Tensor::randn([t, 1], opts);
                let a = Tensor::rand([t, 1], opts) * 2.0 - 1.0;
                b.push(&o, &a, &(a.squeeze_dim(1) * c), &(&o + shift * c), &Tensor::zeros([t], opts), true);
            }
            let cfg = SacConfig { hidden: vec![32, 32], batch_size: 64, gamma: 0.0, q_lr: 3e-3, policy_lr: 3e-3, ..Default::default() };
            let enc = EncoderConfig { kind, context_len: 4, d_model: 32, heads: 2, gru_hidden: 32, z_dim: 8, standardize_inputs: standardize, ..Default::default() };
            let mut sac = Sac::new(1, 1, 1.0, &cfg, Some(&enc), Device::Cpu).unwrap();
            sac.fit_context_scaler(&b);
            for _ in 0..600 {
                sac.update(&b);
            }
            // Every transition after the first of its episode, of 40 episodes.
            let idx: Vec<i64> = (0..40).flat_map(|e| (1..t).map(move |k| e * t + k)).collect();
            let batch = b.gather(&Tensor::from_slice(&idx), sac.context_len);
            let c = batch.context.as_ref().unwrap();
            let act: Vec<f32> = Vec::try_from(sac.act(&batch.obs, Some((&c.window, &c.valid)), true).view([-1])).unwrap();
            let reward: f64 = idx.iter().zip(&act).map(|(&i, &a)| signs[(i / t) as usize] * a as f64).sum::<f64>() / idx.len() as f64;
            let what = format!("{kind:?}, shift {shift}, standardize {standardize}: mean reward {reward} of the context policy (0 without context)");
            assert_eq!(reward > 0.6, identifies, "{what}");
            assert!(identifies || reward < 0.3, "{what}");
        }
    }

    /// Every transition terminal with reward 10: the critic's fixed point is 10, but with the
    /// target clipped to [0, 1] (MAPLE's Q-target clip) it must settle at the bound instead.
    #[test]
    fn clipped_targets_bound_the_critic() {
        for (clip, lo, hi) in [(None, 9.0, 11.0), (Some((0.0, 1.0)), 0.8, 1.1)] {
            tch::manual_seed(2);
            let cfg = SacConfig { hidden: vec![32, 32], batch_size: 128, q_lr: 3e-3, ..Default::default() };
            let mut sac = Sac::new(3, 1, 1.0, &cfg, None, Device::Cpu).unwrap();
            sac.target_clip = clip;
            let n = 1024;
            let mut b = ReplayBuffer::new(n, 3, 1, Device::Cpu);
            let o = Tensor::randn([n, 3], (Kind::Float, Device::Cpu));
            let a = Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            b.push(&o, &a, &Tensor::full([n], 10.0, (Kind::Float, Device::Cpu)), &o, &Tensor::ones([n], (Kind::Float, Device::Cpu)), true);
            let mut q = 0.0;
            for _ in 0..600 {
                q = sac.update(&b).q_mean;
            }
            assert!(q > lo && q < hi, "clip {clip:?}: mean Q {q}");
        }
    }

    /// One-step problem: r = -a, every transition terminal, so Q*(s, a) = -a and the optimal
    /// action is the lower bound. A few hundred updates must get there (and the critic close).
    #[test]
    fn learns_a_one_step_bandit() {
        tch::manual_seed(1);
        let cfg = SacConfig { hidden: vec![32, 32], batch_size: 128, q_lr: 3e-3, policy_lr: 3e-3, ..Default::default() };
        let mut sac = Sac::new(3, 1, 1.0, &cfg, None, Device::Cpu).unwrap();
        let mut b = ReplayBuffer::new(2048, 3, 1, Device::Cpu);
        let n = 2048;
        let o = Tensor::randn([n, 3], (Kind::Float, Device::Cpu));
        let a = Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        b.push(&o, &a, &(a.squeeze_dim(1) * -1.0), &o, &Tensor::ones([n], (Kind::Float, Device::Cpu)), true);
        for _ in 0..1000 {
            sac.update(&b);
        }
        // Optimal is the bound (-1); entropy keeps the mean a little inside it. A policy that
        // has not learned sits at 0.
        let act = sac.act(&o.narrow(0, 0, 64), None, true);
        let mean = f64::try_from(act.mean(Kind::Float)).unwrap();
        assert!(mean < -0.7, "deterministic action {mean}");
    }

    /// `sac.mirror_policy`: the deployed policy is ½[μ(s, c) + M_a μ(M_s s, M c)] (log-std the
    /// mean of both) of the policy that trains, so its action at the mirrored observation and
    /// window is exactly the mirrored action, with and without a context encoder; sampling is the
    /// unmirrored policy's; a task without a mirror refuses the key.
    #[test]
    fn the_mirrored_policy_acts_symmetrically() {
        let enc = EncoderConfig { kind: EncoderKind::Transformer, context_len: 4, z_dim: 4, d_model: 16, heads: 2, layers: 1, gru_hidden: 8, standardize_inputs: false };
        for task in [Task::InvertedPendulum, Task::Acrobot] {
            for encoder in [Some(&enc), None] {
                let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
                let cfg = SacConfig { hidden: vec![16, 16], mirror_policy: true, ..Default::default() };
                let build = |cfg: &SacConfig| {
                    tch::manual_seed(5);
                    Sac::new(o, a, task.action_bound(), cfg, encoder, Device::Cpu).unwrap().with_mirror(task).unwrap()
                };
                let (sac, plain) = (build(&cfg), build(&SacConfig { mirror_policy: false, ..cfg.clone() }));
                let m = task.mirror().unwrap();
                let row = |v: &[f64]| Tensor::from_slice(v).to_kind(Kind::Float).unsqueeze(0);
                assert_eq!(sac.mirror(), Some(&m));
                assert_eq!(plain.mirror(), None);
                let (mo, ma, mf) = (row(&m.obs), row(&m.act), row(&m.features()));
                let obs = Tensor::randn([16, o], (Kind::Float, Device::Cpu));
                let window = Tensor::randn([16, 4, 2 * o + a], (Kind::Float, Device::Cpu));
                let valid = Tensor::rand([16, 4], (Kind::Float, Device::Cpu)).gt(0.3);
                let window_m = &window * &mf;
                let (win, win_m) = match encoder {
                    Some(_) => (Some((&window, &valid)), Some((&window_m, &valid))),
                    None => (None, None),
                };
                let act = sac.act(&obs, win, true);
                let act_m = sac.act(&(&obs * &mo), win_m, true);
                assert!(act_m.allclose(&(&act * &ma), 1e-5, 1e-6, false), "{task}: not mirror-symmetric");
                let (_, log_std) = sac.deployed_dist(&obs, win);
                assert!(sac.deployed_dist(&(&obs * &mo), win_m).1.allclose(&log_std, 1e-5, 1e-6, false), "{task}: log-std not even");
                // By hand from the unmirrored policy, which is not symmetric itself.
                let (mean, _) = tch::no_grad(|| plain.deployed_dist(&obs, win));
                let (mean_m, _) = tch::no_grad(|| plain.deployed_dist(&(&obs * &mo), win_m));
                let by_hand = plain.actor.squash(&((&mean + &mean_m * &ma) * 0.5));
                assert!(act.allclose(&by_hand, 1e-5, 1e-6, false), "{task}: deployed mean");
                let plain_act = plain.act(&obs, win, true);
                assert!(!plain.act(&(&obs * &mo), win_m, true).allclose(&(&plain_act * &ma), 1e-3, 1e-3, false), "{task}: the plain policy is symmetric already");
                tch::manual_seed(9);
                let sampled = sac.act(&obs, win, false);
                tch::manual_seed(9);
                assert!(sampled.allclose(&plain.act(&obs, win, false), 0.0, 0.0, false), "{task}: sampling changed");
            }
        }
        let cfg = SacConfig { hidden: vec![8], mirror_policy: true, ..Default::default() };
        let err = Sac::new(2, 1, 1.0, &cfg, None, Device::Cpu).unwrap().with_mirror(Task::MountainCar).err().expect("no mirror for mountain car").to_string();
        assert!(err.contains("sac.mirror_policy") && err.contains("mountain-car"), "{err}");
    }
}
