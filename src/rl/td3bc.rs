//! TD3+BC (Fujimoto & Gu 2021, "A Minimalist Approach to Offline Reinforcement Learning"), as
//! CORL's `algorithms/offline/td3_bc.py`: TD3 (twin critics, target policy smoothing, delayed
//! actor and target updates) whose actor loss adds behaviour cloning,
//! `-λ·Q1(s, π(s)) + MSE(π(s), a)` with `λ = α / mean|Q1(s, π(s))|` (detached), on states
//! normalised by the dataset's mean and std.
//!
//! ReDM-o uses it twice: as the model-free offline baseline, and as the planner π_b of the
//! eligibility reward ("trained via SAC with the offline data, plus an additional BC regularizer
//! similar to TD3+BC"), whose N trajectories need exploration noise ([`Td3Bc::act_noisy`]).

use crate::checkpoint;
use crate::datasets::OfflineTensors;
use crate::eval::{evaluate, Actor};
use crate::gym::Env;
use crate::nn::{Activation, LinearInit, Mlp, TwinQ};
use crate::optim::{polyak_update, Adam, AdamConfig, FlatParams, OptimState};
use crate::record;
use crate::rl::buffer::Batch;
use crate::run::RunDir;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Added to the dataset's std (CORL `compute_mean_std(..., eps=1e-3)`): constant dimensions stay finite.
pub const NORM_EPS: f64 = 1e-3;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// Hidden widths of actor and critics (CORL: 256 x 256).
    pub hidden: Vec<i64>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub batch_size: i64,
    pub gamma: f64,
    pub tau: f64,
    /// Std and clip of the target policy smoothing noise, in units of the action bound.
    pub policy_noise: f64,
    pub noise_clip: f64,
    /// One actor (and target) update every this many critic updates (CORL `policy_freq`).
    pub policy_delay: u64,
    /// α of λ = α / mean|Q|: the weight of the RL term against behaviour cloning.
    pub alpha: f64,
    /// Normalise states by the dataset's mean and std.
    pub normalize: bool,
    /// `train_offline` writes the losses to the `train` stream every this many updates.
    pub log_every: i64,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            alpha: 2.5,
            normalize: true,
            log_every: 1000,
        }
    }
}

/// Losses of one update (actor quantities only on updates that trained the actor).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Td3BcStats {
    pub critic_loss: f64,
    pub q_mean: f64,
    pub actor_loss: Option<f64>,
    /// MSE(π(s), a), the BC term.
    pub bc_mse: Option<f64>,
    pub lambda: Option<f64>,
}

pub struct Td3Bc {
    pub actor_vs: nn::VarStore,
    actor_target_vs: nn::VarStore,
    pub critic_vs: nn::VarStore,
    critic_target_vs: nn::VarStore,
    actor: Mlp,
    actor_target: Mlp,
    critic: TwinQ,
    critic_target: TwinQ,
    actor_opt: Adam,
    critic_opt: Adam,
    /// The target stores' variables in one buffer each, lined up with the optimisers' (Polyak).
    actor_target_params: FlatParams,
    critic_target_params: FlatParams,
    /// State normaliser `(s - mean) / std`, [obs_dim] each (0 and 1 until fitted).
    pub obs_mean: Tensor,
    pub obs_std: Tensor,
    pub action_bound: f64,
    pub cfg: Td3BcConfig,
    pub device: Device,
    /// Critic updates so far (CORL `total_it`).
    pub updates: u64,
}

impl Td3Bc {
    pub fn new(obs_dim: i64, act_dim: i64, action_bound: f64, cfg: &Td3BcConfig, device: Device) -> Result<Td3Bc> {
        if cfg.policy_delay == 0 {
            bail!("td3bc.policy_delay must be at least 1");
        }
        let actor_vs = nn::VarStore::new(device);
        let mut actor_target_vs = nn::VarStore::new(device);
        let critic_vs = nn::VarStore::new(device);
        let mut critic_target_vs = nn::VarStore::new(device);
        // CORL's Actor: Linear-ReLU-Linear-ReLU-Linear-Tanh, scaled by max_action (tanh in `policy`).
        let mk_actor = |vs: &nn::VarStore| Mlp::new(vs.root(), obs_dim, &cfg.hidden, act_dim, Activation::Relu, LinearInit::Default, LinearInit::Default);
        let actor = mk_actor(&actor_vs);
        let actor_target = mk_actor(&actor_target_vs);
        let critic = TwinQ::new(critic_vs.root(), obs_dim, act_dim, &cfg.hidden);
        let critic_target = TwinQ::new(critic_target_vs.root(), obs_dim, act_dim, &cfg.hidden);
        actor_target_vs.copy(&actor_vs)?;
        critic_target_vs.copy(&critic_vs)?;
        Ok(Td3Bc {
            actor_opt: Adam::for_stores(&[&actor_vs], AdamConfig::lr(cfg.actor_lr))?,
            // One Adam over both critics equals CORL's two (Adam is per parameter).
            critic_opt: Adam::for_stores(&[&critic_vs], AdamConfig::lr(cfg.critic_lr))?,
            actor_target_params: FlatParams::of_stores(&[&actor_target_vs])?,
            critic_target_params: FlatParams::of_stores(&[&critic_target_vs])?,
            actor_vs,
            actor_target_vs,
            critic_vs,
            critic_target_vs,
            actor,
            actor_target,
            critic,
            critic_target,
            obs_mean: Tensor::zeros([obs_dim], (Kind::Float, device)),
            obs_std: Tensor::ones([obs_dim], (Kind::Float, device)),
            action_bound,
            cfg: cfg.clone(),
            device,
            updates: 0,
        })
    }

    /// Fits the state normaliser to `obs` [n, obs_dim]: per-dimension mean and population std
    /// plus [`NORM_EPS`] (CORL `compute_mean_std`).
    pub fn fit_normaliser(&mut self, obs: &Tensor) {
        let obs = obs.to_device(self.device).to_kind(Kind::Float);
        self.obs_mean = obs.mean_dim(0, false, Kind::Float);
        self.obs_std = obs.std_dim(0, false, false) + NORM_EPS;
    }

    fn normalise(&self, obs: &Tensor) -> Tensor {
        (obs - &self.obs_mean) / &self.obs_std
    }

    /// `bound · tanh(actor(x))` of normalised states.
    fn policy(net: &Mlp, x: &Tensor, bound: f64) -> Tensor {
        net.forward(x).tanh() * bound
    }

    /// Deterministic actions [B, act_dim] for raw observations [B, obs_dim], no grad.
    pub fn act(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| Self::policy(&self.actor, &self.normalise(&obs.to_device(self.device)), self.action_bound))
    }

    /// `act` plus Gaussian noise of std `rel_std × action_bound` (TD3's `expl_noise`), clipped to
    /// the action bounds: the ReDM-o planner's N distinct trajectories from one state.
    pub fn act_noisy(&self, obs: &Tensor, rel_std: f64) -> Tensor {
        let a = self.act(obs);
        (&a + a.randn_like() * (rel_std * self.action_bound)).clamp(-self.action_bound, self.action_bound)
    }

    /// One TD3+BC update on a minibatch of raw (unnormalised) transitions. `batch.terminated` is
    /// the MDP's terminal flag only: a timed-out transition is bootstrapped.
    pub fn update(&mut self, b: &Batch) -> Td3BcStats {
        self.updates += 1;
        let bound = self.action_bound;
        let s = self.normalise(&b.obs);
        let s_next = self.normalise(&b.next_obs);
        // Target: r + γ (1 - terminal) min Q'(s', clip(π'(s') + clip(ε, ±c), ±bound)), ε ~ N(0, σ²).
        let y = tch::no_grad(|| {
            let noise = (b.act.randn_like() * (self.cfg.policy_noise * bound)).clamp(-self.cfg.noise_clip * bound, self.cfg.noise_clip * bound);
            let next_action = (Self::policy(&self.actor_target, &s_next, bound) + noise).clamp(-bound, bound);
            let (q1, q2) = self.critic_target.forward(&s_next, &next_action);
            &b.rew + (1.0 - &b.terminated) * self.cfg.gamma * q1.minimum(&q2)
        });
        let (q1, q2) = self.critic.forward(&s, &b.act);
        let critic_loss = q1.mse_loss(&y, tch::Reduction::Mean) + q2.mse_loss(&y, tch::Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);
        let mut stats = Td3BcStats {
            critic_loss: f64::try_from(&critic_loss).unwrap_or(f64::NAN),
            q_mean: f64::try_from(q1.mean(Kind::Float)).unwrap_or(f64::NAN),
            ..Default::default()
        };

        // CORL counts from 1 and updates the actor and all targets when total_it % policy_freq == 0.
        if self.updates % self.cfg.policy_delay == 0 {
            // The actor's optimiser differentiates for the actor's weights only: the critics' weight
            // gradients are never computed.
            let pi = Self::policy(&self.actor, &s, bound);
            let q = self.critic.q1.forward(&Tensor::cat(&[&s, &pi], -1)).squeeze_dim(-1);
            let lambda = (self.cfg.alpha / q.abs().mean(Kind::Float)).detach();
            let bc = pi.mse_loss(&b.act, tch::Reduction::Mean);
            let actor_loss = -&lambda * q.mean(Kind::Float) + &bc;
            self.actor_opt.backward_step(&actor_loss);
            stats.actor_loss = Some(f64::try_from(&actor_loss).unwrap_or(f64::NAN));
            stats.bc_mse = Some(f64::try_from(&bc).unwrap_or(f64::NAN));
            stats.lambda = Some(f64::try_from(&lambda).unwrap_or(f64::NAN));
            polyak_update(&mut self.critic_target_params, &self.critic_opt.params, self.cfg.tau);
            polyak_update(&mut self.actor_target_params, &self.actor_opt.params, self.cfg.tau);
        }
        stats
    }

    /// Q1 of raw (s, a), no grad, [B] (diagnostics and tests).
    pub fn q1(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        tch::no_grad(|| self.critic.forward(&self.normalise(obs), act).0)
    }

    /// Networks, targets, the normaliser, the update counter and both optimisers' states in one
    /// safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let updates = Tensor::from_slice(&[self.updates as i64]);
        let opt = self.optim_state();
        checkpoint::save(path, &self.stores(), &[&[("obs_mean", &self.obs_mean), ("obs_std", &self.obs_std), ("updates", &updates)][..], &opt.entries()].concat())
    }

    /// Loads what [`Td3Bc::save`] wrote; returns whether the file had the optimiser states (files
    /// from before they were saved load without, and Adam restarts).
    pub fn load(&mut self, path: &Path) -> Result<bool> {
        let updates = Tensor::zeros([1], (Kind::Int64, Device::Cpu));
        let opt = self.optim_state();
        let restored = checkpoint::load(path, &self.stores(), &[("obs_mean", &self.obs_mean), ("obs_std", &self.obs_std), ("updates", &updates)], &opt.entries())?;
        if restored {
            opt.restore_steps(&mut [&mut self.actor_opt, &mut self.critic_opt])?;
        }
        self.updates = i64::try_from(&updates)? as u64;
        Ok(restored)
    }

    fn optim_state(&self) -> OptimState {
        OptimState::of(&[("actor_opt", &self.actor_opt), ("critic_opt", &self.critic_opt)])
    }

    fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [("actor", &self.actor_vs), ("actor_target", &self.actor_target_vs), ("critic", &self.critic_vs), ("critic_target", &self.critic_target_vs)]
    }
}

/// A uniform minibatch of `data` (CORL's `ReplayBuffer.sample`); `terminated` is `terminals`,
/// whatever `timeouts` says.
pub fn sample_batch(data: &OfflineTensors, batch_size: i64) -> Batch {
    let idx = Tensor::randint(data.rewards.size()[0], [batch_size], (Kind::Int64, data.rewards.device()));
    let pick = |t: &Tensor| t.index_select(0, &idx);
    Batch { obs: pick(&data.obs), act: pick(&data.actions), rew: pick(&data.rewards), next_obs: pick(&data.next_obs), terminated: pick(&data.terminals), context: None }
}

/// The deterministic TD3+BC policy as an [`Actor`] for [`evaluate`].
pub struct Td3BcActor<'a>(pub &'a Td3Bc);

impl Actor for Td3BcActor<'_> {
    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let a = self.0.act(&Tensor::from_slice(obs).unsqueeze(0));
        Vec::try_from(a.view([-1])).unwrap_or_default()
    }
}

/// Real-environment evaluation during [`train_offline`]: `episodes` episodes every `every`
/// updates (and after the last), episode i reset with seed `seed + i`.
pub struct OfflineEval<'a> {
    pub env: &'a mut dyn Env,
    pub episodes: usize,
    pub every: i64,
    pub seed: u64,
}

/// Result of an offline run.
#[derive(Clone, Debug, Serialize)]
pub struct OfflineReport {
    pub updates: u64,
    /// Evaluation returns (NaN without evaluation).
    pub final_eval_mean: f64,
    pub final_eval_std: f64,
    pub best_eval_mean: f64,
    pub final_critic_loss: f64,
    pub final_bc_mse: f64,
    pub wall_s: f64,
    pub updates_per_s: f64,
}

/// Trains TD3+BC for `steps` updates on `data` (on its device), fitting the normaliser to its
/// observations first (with `cfg.normalize`). Writes the `train` stream every `cfg.log_every`
/// updates, the `eval` stream at each evaluation, and the final checkpoint to
/// `checkpoints/td3bc.safetensors`. The caller seeds tch.
pub fn train_offline(data: &OfflineTensors, action_bound: f64, cfg: &Td3BcConfig, steps: i64, mut eval: Option<OfflineEval<'_>>, run: &RunDir) -> Result<(Td3Bc, OfflineReport)> {
    let n = data.rewards.size()[0];
    if n == 0 {
        bail!("TD3+BC needs a non-empty dataset");
    }
    let (o, a) = (data.obs.size()[1], data.actions.size()[1]);
    let device = data.obs.device();
    let mut agent = Td3Bc::new(o, a, action_bound, cfg, device)?;
    if cfg.normalize {
        agent.fit_normaliser(&data.obs);
    }
    let mut metrics = run.metrics()?;
    let mut report = OfflineReport {
        updates: 0,
        final_eval_mean: f64::NAN,
        final_eval_std: f64::NAN,
        best_eval_mean: f64::NAN,
        final_critic_loss: f64::NAN,
        final_bc_mse: f64::NAN,
        wall_s: 0.0,
        updates_per_s: 0.0,
    };
    let bar = crate::run::progress(steps.max(0) as u64, "td3bc");
    let start = Instant::now();
    let mut learn_time = 0.0;
    let mut bc_mse = f64::NAN;
    for step in 1..=steps {
        let t = Instant::now();
        let stats = agent.update(&sample_batch(data, cfg.batch_size));
        learn_time += t.elapsed().as_secs_f64();
        bc_mse = stats.bc_mse.unwrap_or(bc_mse);
        report.final_critic_loss = stats.critic_loss;
        report.final_bc_mse = bc_mse;
        if step % cfg.log_every.max(1) == 0 || step == steps {
            super::ensure_finite("critic_loss", stats.critic_loss, &format!("update {step}"))?;
            metrics.log("train", &record! {"step" => step, "critic_loss" => stats.critic_loss, "q_mean" => stats.q_mean, "actor_loss" => stats.actor_loss, "bc_mse" => bc_mse, "lambda" => stats.lambda})?;
        }
        if let Some(ev) = eval.as_mut() {
            if step % ev.every.max(1) == 0 || step == steps {
                let res = evaluate(&mut *ev.env, &mut Td3BcActor(&agent), ev.episodes, ev.seed)?;
                report.final_eval_mean = res.mean;
                report.final_eval_std = res.std;
                report.best_eval_mean = report.best_eval_mean.max(res.mean); // NaN.max(x) = x
                metrics.log("eval", &record! {"step" => step, "eval_return_mean" => res.mean, "eval_return_std" => res.std, "wall_s" => start.elapsed().as_secs_f64()})?;
                bar.set_message(format!("eval return {:.1}", res.mean));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    report.updates = agent.updates;
    report.wall_s = start.elapsed().as_secs_f64();
    report.updates_per_s = agent.updates as f64 / learn_time.max(1e-9);
    agent.save(&run.path.join("checkpoints").join("td3bc.safetensors"))?;
    Ok((agent, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    const OPTS: (Kind, Device) = (Kind::Float, Device::Cpu);

    /// Small, fast networks for the unit tests.
    fn small() -> Td3BcConfig {
        Td3BcConfig { hidden: vec![64, 64], actor_lr: 1e-3, critic_lr: 1e-3, ..Default::default() }
    }

    fn dataset(obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, terminals: f64, timeouts: f64) -> OfflineTensors {
        let n = obs.size()[0];
        OfflineTensors { obs, actions, next_obs, rewards, terminals: Tensor::full([n], terminals, OPTS), timeouts: Tensor::full([n], timeouts, OPTS) }
    }

    /// States off-centre and on different scales, so that the normaliser matters.
    fn states(n: i64) -> Tensor {
        Tensor::randn([n, 3], OPTS) * Tensor::from_slice(&[1.0f32, 5.0, 0.2]) + Tensor::from_slice(&[3.0f32, -10.0, 0.5])
    }

    fn mean(t: &Tensor) -> f64 {
        f64::try_from(t.mean(Kind::Float)).unwrap()
    }

    /// α → 0 leaves behaviour cloning (λ·Q is scale-free in Q, so α = 1e-3 is BC whatever Q is):
    /// the actor must fit a linear behaviour policy of the (unnormalised) state.
    #[test]
    fn bc_limit_clones_a_linear_policy() {
        tch::manual_seed(0);
        let n = 4096;
        let s = states(n);
        let z = (&s - Tensor::from_slice(&[3.0f32, -10.0, 0.5])) / Tensor::from_slice(&[1.0f32, 5.0, 0.2]);
        let a = (z.matmul(&Tensor::from_slice(&[0.4f32, -0.3, 0.2, 0.1, 0.3, -0.4]).view([3, 2])) * 0.7).clamp(-1.4, 1.4);
        let data = dataset(s.shallow_clone(), a.shallow_clone(), Tensor::randn([n], OPTS), states(n), 0.0, 0.0);
        let mut agent = Td3Bc::new(3, 2, 1.5, &Td3BcConfig { alpha: 1e-3, ..small() }, Device::Cpu).unwrap();
        agent.fit_normaliser(&data.obs);
        let start = mean(&(agent.act(&s) - &a).square());
        for _ in 0..300 {
            agent.update(&sample_batch(&data, 256));
        }
        let mse = mean(&(agent.act(&s) - &a).square());
        assert!(mse < 0.002, "BC mse {mse} (at init {start}, action variance {})", mean(&(&a - a.mean_dim(0, true, Kind::Float)).square()));
    }

    /// One-step episodes (all terminal) with r = s0·a0 − a1²: Q must converge to r, which it only
    /// does if terminals do not bootstrap (the next states here would add γ·Q(s', ·) ≠ 0).
    #[test]
    fn critic_of_terminal_transitions_is_the_reward() {
        tch::manual_seed(1);
        let n = 4096;
        let s = Tensor::randn([n, 2], OPTS);
        let a = Tensor::rand([n, 2], OPTS) * 2.0 - 1.0;
        let r = s.select(1, 0) * a.select(1, 0) - a.select(1, 1).square();
        let next = Tensor::randn([n, 2], OPTS) + 5.0;
        let data = dataset(s.shallow_clone(), a.shallow_clone(), r.shallow_clone(), next, 1.0, 0.0);
        let mut agent = Td3Bc::new(2, 2, 1.0, &Td3BcConfig { tau: 0.05, ..small() }, Device::Cpu).unwrap();
        agent.fit_normaliser(&data.obs);
        for _ in 0..800 {
            agent.update(&sample_batch(&data, 256));
        }
        let err = mean(&(agent.q1(&s, &a) - &r).square());
        let var = mean(&(&r - r.mean(Kind::Float)).square());
        assert!(err < 0.02 * var, "Q mse {err}, reward variance {var}");
    }

    /// A timed-out row (timeouts 1, terminals 0) is bootstrapped: with r = 1 everywhere and
    /// γ = 0.5, Q → 1 / (1 − γ) = 2, where a terminal would give 1.
    #[test]
    fn timeouts_are_bootstrapped() {
        tch::manual_seed(2);
        let n = 2048;
        let s = Tensor::randn([n, 2], OPTS);
        let a = Tensor::rand([n, 1], OPTS) * 2.0 - 1.0;
        let data = dataset(s.shallow_clone(), a.shallow_clone(), Tensor::ones([n], OPTS), &s + 0.1, 0.0, 1.0);
        assert_eq!(mean(&sample_batch(&data, 64).terminated), 0.0);
        let mut agent = Td3Bc::new(2, 1, 1.0, &Td3BcConfig { gamma: 0.5, tau: 0.05, ..small() }, Device::Cpu).unwrap();
        agent.fit_normaliser(&data.obs);
        for _ in 0..800 {
            agent.update(&sample_batch(&data, 256));
        }
        let q = mean(&agent.q1(&s, &a));
        assert!((q - 2.0).abs() < 0.1, "Q {q}, expected 2 (1 if the timeout were a terminal)");
    }

    /// (target, online) values of one critic and one actor variable.
    fn tracked(agent: &Td3Bc) -> [(Tensor, Tensor); 2] {
        let get = |vs: &nn::VarStore, name: &str| vs.variables()[name].detach().copy();
        [
            (get(&agent.critic_target_vs, "q2.layers.0.weight"), get(&agent.critic_vs, "q2.layers.0.weight")),
            (get(&agent.actor_target_vs, "layers.1.bias"), get(&agent.actor_vs, "layers.1.bias")),
        ]
    }

    /// Targets stay put on critic-only updates and move by τ towards the online nets with each
    /// actor update (CORL: every `policy_delay` updates).
    #[test]
    fn targets_move_by_tau_on_actor_updates_only() {
        tch::manual_seed(3);
        let n = 512;
        let data = dataset(Tensor::randn([n, 3], OPTS), Tensor::rand([n, 1], OPTS), Tensor::randn([n], OPTS), Tensor::randn([n, 3], OPTS), 0.0, 0.0);
        let cfg = Td3BcConfig { hidden: vec![16], tau: 0.25, ..Default::default() };
        let mut agent = Td3Bc::new(3, 1, 1.0, &cfg, Device::Cpu).unwrap();
        let before = tracked(&agent);
        assert!(agent.update(&sample_batch(&data, 32)).actor_loss.is_none());
        let after_critic_step = tracked(&agent);
        for ((t0, _), (t1, _)) in before.iter().zip(&after_critic_step) {
            assert!(bool::try_from(t0.equal(t1)).unwrap(), "a target moved on a critic-only update");
        }
        assert!(!bool::try_from(after_critic_step[0].1.equal(&before[0].1)).unwrap(), "the critic did not learn");
        let stats = agent.update(&sample_batch(&data, 32));
        assert!(stats.actor_loss.is_some() && stats.lambda.is_some());
        for ((t0, _), (t2, online)) in before.iter().zip(&tracked(&agent)) {
            let expected = t0 * 0.75 + online * 0.25;
            assert!(bool::try_from(t2.allclose(&expected, 1e-6, 1e-6, false)).unwrap());
        }
    }

    #[test]
    fn save_load_gives_identical_actions_with_the_normaliser() {
        tch::manual_seed(4);
        let n = 512;
        let data = dataset(states(n), Tensor::rand([n, 2], OPTS) * 4.0 - 2.0, Tensor::randn([n], OPTS), states(n), 0.0, 0.0);
        let cfg = Td3BcConfig { hidden: vec![32, 32], ..Default::default() };
        let mut agent = Td3Bc::new(3, 2, 2.0, &cfg, Device::Cpu).unwrap();
        agent.fit_normaliser(&data.obs);
        for _ in 0..5 {
            agent.update(&sample_batch(&data, 64));
        }
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("td3bc.safetensors");
        agent.save(&p).unwrap();
        let mut other = Td3Bc::new(3, 2, 2.0, &cfg, Device::Cpu).unwrap();
        other.load(&p).unwrap();
        assert_eq!(other.updates, 5);
        assert!(bool::try_from(other.obs_mean.equal(&agent.obs_mean)).unwrap() && bool::try_from(other.obs_std.equal(&agent.obs_std)).unwrap());
        let s = states(64);
        let (a1, a2) = (agent.act(&s), other.act(&s));
        assert!(bool::try_from(a1.equal(&a2)).unwrap());
        assert!(bool::try_from(a1.abs().le(2.0).all()).unwrap());
        // Noisy actions differ from the deterministic ones but stay in bounds.
        let noisy = agent.act_noisy(&s, 0.5);
        assert!(bool::try_from(noisy.abs().le(2.0).all()).unwrap());
        assert!(!bool::try_from(noisy.equal(&a1)).unwrap());
        // The actor trait acts on one observation as `act` on a batch of one.
        let row: Vec<f32> = Vec::try_from(s.get(0)).unwrap();
        assert_eq!(Td3BcActor(&other).act(&row), Vec::<f32>::try_from(agent.act(&s.narrow(0, 0, 1)).view([-1])).unwrap());
    }
}
