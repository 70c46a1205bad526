//! ReDM: policy rehearsal on generated candidate dynamics models, with zero interaction data
//! (paper Section 3.3 and Appendix B).
//!
//! - [`generate_candidate`] is Algorithm 2: a new Gaussian model T_μ(s'|s, a) is trained by PPO as
//!   an agent whose observation is (s, a) and whose action is Δs, on rollouts of the current
//!   meta-policy, with reward -r^c(s') + λ r^e(s') (Eq. 3): r^c(s') = E_{a'~π(·|s',z')} r(s', a', s'')
//!   (Eq. 2, estimated from policy samples) and r^e(s') = max over N random-policy trajectories from
//!   s' in the candidate model of their discounted return (random-shooting planner).
//! - [`optimize_policy`] is Algorithm 3: context-conditioned SAC on rollouts in the candidate set,
//!   each trajectory in one candidate.
//! - [`train`] is Algorithm 4: E_total iterations of generate → add → optimise, with evaluation in
//!   the real environment (return and the minimal model error Δ of Section 4.2) and a checkpoint
//!   after every iteration.
//!
//! Rollouts run under `no_grad`, batched over trajectories, candidate models (stacked into one
//! ensemble), planner trajectories and time; the random planner branches only from live (not
//! terminal) generated states.

use crate::checkpoint::write_atomic;
use crate::config::Config;
use crate::datasets::OfflineTensors;
use crate::dynamics::{DynamicsConfig, GaussianEnsemble};
use crate::encoder::{transition_features, ContextWindow};
use crate::eval::{evaluate, ContextActor};
use crate::gym::GymEnv;
use crate::nn::{gaussian_log_prob, Mlp};
use crate::optim::{Adam, AdamConfig};
use crate::record;
use crate::rl::buffer::ReplayBuffer;
use crate::rl::ppo::{self, GaussianPolicy, PpoBatch, PpoConfig, ReturnNormalizer};
use crate::rl::sac::Sac;
use crate::run::{MetricsWriter, RunDir};
use crate::tasks::{Mirror, Task};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;
use tch::nn::{self as tnn, Module};
use tch::{Device, Kind, Tensor};

/// What a fresh candidate standardises its inputs by (see [`RedmConfig::model_input_scale`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputScale {
    Bounds,
    Rehearsal,
}

/// How r^e aggregates the planner's N random trajectories (see [`RedmConfig::eligibility`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Eligibility {
    BestOfN,
    Mean,
}

impl Eligibility {
    /// r^e from the returns of N branches per state, `[rows, N]` -> `[rows]`.
    fn aggregate(self, returns: &Tensor) -> Tensor {
        match self {
            Eligibility::BestOfN => returns.amax(&[1i64][..], false),
            Eligibility::Mean => returns.mean_dim(1, false, Kind::Float),
        }
    }

    /// The branch per state that stands for the planner in the regret objective, `[rows, N]` ->
    /// `[rows]` indices: the best, or one drawn uniformly (an unbiased sample of the mean).
    fn pick(self, returns: &Tensor) -> Tensor {
        match self {
            Eligibility::BestOfN => returns.argmax(1, false),
            Eligibility::Mean => Tensor::randint(returns.size()[1], [returns.size()[0]], (Kind::Int64, returns.device())),
        }
    }
}

/// Which iteration's policy a finished run keeps (see [`RedmConfig::final_policy`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FinalPolicy {
    /// The last iteration's (Algorithm 4 as printed).
    Last,
    /// The iteration whose policy has the highest mean return over the final candidate set.
    BestInCandidates,
}

/// Where the rollouts that score every iteration's policy start (see
/// [`RedmConfig::selection_starts`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectionStarts {
    /// The rehearsal initial states (`redm.init_scale`), the starts the policy trained from.
    Rehearsal,
    /// The real environment's start states ([`Task::start_states`]).
    Task,
}

/// Which members of the final candidate set score every iteration's policy (see
/// [`RedmConfig::selection_candidates`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectionCandidates {
    /// Every candidate (and mirrored twin).
    All,
    /// Those in which uniform random actions succeed from at most `open_loop_max_success` of the
    /// scoring starts within `selection_horizon` steps.
    RandomFails,
}

/// How the model-generation objective of Eq. 3, max_M E[-r^c + λ r^e], is turned into PPO experience.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// As printed: per generated state s' on the policy's trajectories, reward -r^c(s') + λ r^e(s')
    /// with r^e from random branches that are not the model's PPO experience.
    Eq3,
    /// Trajectory level: from each start, the policy's trajectory earns the model -r per step and
    /// the best of N uniform-random trajectories +λ r per step, both as the model's PPO experience.
    /// The model is credited for how it treats other actions too, so it can learn dynamics in which
    /// the policy fails while some plan succeeds (λ = 1: the policy's regret against the planner,
    /// as in PAIRED, Dennis et al. 2020, which the paper cites).
    Regret,
}

/// Which parts of the model-generation reward are used (paper Section 4.2 ablations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// Full ReDM: -r^c + λ r^e.
    None,
    /// Eligibility only: λ r^e.
    NoDiversity,
    /// Diversity only: -r^c.
    NoEligibility,
    /// M^random: candidates with random parameters, no generation.
    RandomModels,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RedmConfig {
    /// λ of Eq. 3 (paper Table 2: 0.2).
    pub lambda: f64,
    /// N: random-policy trajectories per state for r^e (Table 2: 50).
    pub planner_trajectories: i64,
    /// Length of each planner trajectory (the paper does not give it; 5 keeps the planner, the
    /// dominant cost, at ~3 GFLOP per PPO epoch for a 2x64 model).
    pub planner_horizon: i64,
    pub planner_gamma: f64,
    /// Smallest action range of the random planner's N trajectories, as a fraction of the action
    /// bound (log-spaced from 1). 1 is the paper's uniform random policy; smaller values let the
    /// planner certify dynamics in which only gentle actions succeed, which a uniform policy over
    /// the full range almost never finds.
    pub planner_min_scale: f64,
    /// r^e from the planner's N random trajectories: `best-of-n` (the paper: some action sequence
    /// succeeds, chosen in hindsight) or `mean` (their average: what behaviour that does not know
    /// the model achieves, so a model cannot be eligible only for a policy that already knows it;
    /// the regret objective then uses one uniformly drawn trajectory per start, an unbiased sample).
    pub eligibility: Eligibility,
    /// H: rollout horizon of generation and policy optimisation (Table 2: 20).
    pub horizon: i64,
    /// E_model: PPO epochs per candidate (Table 2: 200).
    pub e_model: usize,
    /// E_policy: policy-optimisation epochs per iteration (Table 2: 20).
    pub e_policy: usize,
    /// E_total: iterations, i.e. candidates generated (Table 2: 25).
    pub e_total: usize,
    /// Hidden widths of a candidate model (small: the planner multiplies its cost by N x planner_horizon).
    pub model_hidden: Vec<i64>,
    /// A candidate predicts Δs in units of `delta_scale` x half the state-bound range per dimension.
    pub delta_scale: f64,
    /// Initial upper bound of a fresh candidate's noise std in those units (learnable). A std of 1
    /// unit is a random walk that ends most rollouts by luck, whatever the policy does.
    pub model_max_std: f64,
    /// Prior on a fresh candidate's responsiveness: its mean outputs' weights are multiplied by a
    /// gain drawn log-uniformly from [lo, hi] per candidate (one value: fixed). 1 is the plain
    /// OfflineRL-Kit initialisation, whose Δs moves by only a few percent of a unit per unit of
    /// input; M^random draws from the same prior.
    pub model_gain: Vec<f64>,
    /// Beyond the paper: fresh candidates integrate positions from velocities (Δpos = dt · vel,
    /// [`Task::kinematics`]) before their network's own Δs, a fixed part that generation does not
    /// change. Without it no generic candidate has the pendulum's Δθ = dt·θ̇, so a velocity kick
    /// costs nothing in rehearsal and kills in reality. Off: the paper's generic models.
    pub kinematic_prior: bool,
    /// Each candidate's kinematic step length as a multiple of the task's ([`Task::kinematics`]),
    /// drawn log-uniformly from [lo, hi] per candidate (one value: fixed). Where the step length
    /// is the parameter the paper varies (Acrobot's dt), a range keeps the prior from knowing it.
    pub kinematic_dt_scale: Vec<f64>,
    /// With `kinematic_prior`: positions integrate the velocity *after* the step (the network's
    /// Δvel included; semi-implicit Euler, the integrator of MuJoCo and of gymnasium's
    /// MountainCar) instead of the current one (explicit Euler). Explicit Euler adds energy to
    /// every oscillation, so any restoring force a candidate has swings it up by itself; off keeps
    /// the runs made before it.
    pub kinematic_semi_implicit: bool,
    /// Beyond the paper, with `kinematic_prior`: a restoring field pulls each fresh candidate
    /// down the gradient of the goal's height ([`Task::height_gradient`], Acrobot's tip height),
    /// as gravity does. Its stiffness per step κ = G·dt² (G the field's acceleration per unit
    /// gradient, dt the candidate's kinematic step) sets Δvel = −(κ/dt)·∂h/∂q; κ, not G, decides
    /// whether the discrete step swings like a pendulum (semi-implicit Euler gains energy from
    /// κ ≈ 1 on), so κ is what is drawn: [0] = none, one value fixed, [lo, hi] log-uniform per
    /// candidate. Without it a random candidate's free motion is its network's drift, under which
    /// random torque swings Acrobot up (results/kinematic_semi_implicit/).
    pub restoring_stiffness: Vec<f64>,
    /// Beyond the paper: false takes each candidate network's mean output at a = 0 off, so the
    /// network is the control response alone and the free motion comes from the fixed parts
    /// (kinematic prior, restoring field). true: the paper's generic models. Costs a second
    /// network pass per step.
    pub model_free_drift: bool,
    /// Beyond the paper: a fresh candidate is drawn again while a constant action (−bound, 0 or
    /// +bound on every dimension) succeeds within this many steps from more than
    /// `open_loop_max_success` of the task's start states ([`Task::start_states`]; success is
    /// reaching the goal where the terminal state is the goal, surviving the steps otherwise),
    /// stepping the candidate's mean. A world that a blind push or doing nothing solves teaches
    /// the policy to push blindly (Acrobot: from rest the zero action swings 57 of 60 M^random
    /// candidates up, and the trained policies hold a near-constant torque; the real Acrobot
    /// needs pumping). 0 = off, every draw kept.
    pub open_loop_steps: i64,
    /// See `open_loop_steps`: the largest fraction of start states a constant action may succeed
    /// from in a kept candidate; also the largest fraction random actions may succeed from in a
    /// candidate that scores the policies (`selection_candidates = "random-fails"`).
    pub open_loop_max_success: f64,
    /// Beyond the paper: the policy rehearses in every candidate and in its action-mirrored twin
    /// T(s, −a) ([`GaussianEnsemble::reflected`] by [`Mirror::negated_actions`]). Task knowledge
    /// does not fix the sign of the actuation; a set whose candidates mostly push the wrong way
    /// teaches a blind first push that fails for real, while a mirrored set leaves the sign to be
    /// read from the context.
    pub mirror_actions: bool,
    /// Beyond the paper: the policy also rehearses in every candidate reflected by the task's
    /// mirror symmetry ([`Task::mirror`]), M T(M s, M a), so the set, like the real dynamics, is
    /// symmetric, and a policy that trains in it has no side to prefer (a generated candidate
    /// drifts one way; its twin the other). With `mirror_actions` too, the set holds each
    /// candidate under both reflections and their composition (4x the candidates).
    pub mirror_states: bool,
    /// What a candidate's inputs are standardised by: `bounds` (midpoint and half-range of the
    /// state bounds) or `rehearsal` (mean and std of the rehearsal initial states, the scale
    /// states take in rollouts; much smaller than loose velocity bounds).
    pub model_input_scale: InputScale,
    /// Std of the rehearsal initial states per dimension (paper: N(0, I), i.e. 1; one value is
    /// broadcast), clipped to the task's state bounds and resampled where terminal.
    pub init_scale: Vec<f64>,
    /// Trajectories per PPO epoch of model generation.
    pub generation_rollouts: i64,
    /// Policy branches per state for the r^c estimate (1 is already unbiased; PPO averages over
    /// thousands of states per epoch).
    pub rc_samples: i64,
    /// Steps of each policy branch for r^c. 1 is Eq. 2 as printed (the expected next reward); equal
    /// to `planner_horizon` it puts r^c and r^e on one scale, and λ = 1 makes the model maximise
    /// the policy's regret against the planner (see the module docs).
    pub rc_horizon: i64,
    /// Trajectories per policy-optimisation epoch (spread evenly over the candidates).
    pub policy_rollouts: i64,
    /// Beyond the paper: the fraction of those trajectories that start from the task's real start
    /// states ([`Task::start_states`], gymnasium's reset distribution, the task knowledge that
    /// `selection_starts = "task"` uses) instead of the rehearsal initial states; each start is
    /// drawn from one or the other independently. 0 (the paper): N(0, diag(init_scale²)) only.
    /// Generation keeps the rehearsal initial states either way.
    pub policy_task_starts: f64,
    /// SAC updates per policy-optimisation epoch.
    pub sac_updates_per_epoch: usize,
    /// Capacity of the meta-policy's replay buffer (transitions).
    pub buffer_size: i64,
    pub ablation: Ablation,
    pub objective: Objective,
    /// Evaluate in the real environment (return, minimal model error) every this many iterations
    /// (0: never). Training never uses what it sees there.
    pub eval_every: usize,
    /// The policy a finished run ends with (and exports): `last`, or `best-in-candidates`, the
    /// iteration whose policy scores best on the *final* candidate set, the objective Algorithm 3
    /// maximises, judged on one set for all iterations. It uses no real data; every iteration's
    /// score is logged (`selection.csv`) either way.
    pub final_policy: FinalPolicy,
    /// Steps of each rollout that scores an iteration's policy on the final candidate set
    /// (`selection.csv`, `best-in-candidates`); 20 (= H) by default. Longer rollouts let a score
    /// see what H steps cannot, e.g. the cost of pushing that never reaches MountainCar's goal.
    pub selection_horizon: i64,
    /// Beyond the paper: where those scoring rollouts start, `rehearsal` (the rehearsal initial
    /// states) or `task` (the real start states of [`Task::start_states`], task knowledge the
    /// open-loop test uses too). Acrobot's hanging start needs a pump that the rehearsal starts,
    /// most of which already carry energy, rarely ask for.
    pub selection_starts: SelectionStarts,
    /// Beyond the paper: which candidates score the policies, `all` or `random-fails` (those in
    /// which uniform random actions succeed from at most `open_loop_max_success` of the scoring
    /// starts within `selection_horizon` steps; all of them if none does). A world that random
    /// actions solve gives any policy a high score, so it dilutes the score's spread between
    /// policies (Acrobot from rest: the real task is one random torque fails).
    pub selection_candidates: SelectionCandidates,
    /// PPO of model generation (the model is the agent).
    pub generator: PpoConfig,
}

impl Default for RedmConfig {
    fn default() -> Self {
        RedmConfig {
            lambda: 0.2,
            planner_trajectories: 50,
            planner_horizon: 5,
            planner_gamma: 0.99,
            planner_min_scale: 1.0,
            eligibility: Eligibility::BestOfN,
            horizon: 20,
            e_model: 200,
            e_policy: 20,
            e_total: 25,
            model_hidden: vec![64, 64],
            delta_scale: 0.1,
            model_max_std: 1.28,
            model_gain: vec![1.0],
            kinematic_prior: false,
            kinematic_dt_scale: vec![1.0],
            kinematic_semi_implicit: false,
            restoring_stiffness: vec![0.0],
            model_free_drift: true,
            open_loop_steps: 0,
            open_loop_max_success: 0.1,
            mirror_actions: false,
            mirror_states: false,
            model_input_scale: InputScale::Bounds,
            init_scale: vec![1.0],
            generation_rollouts: 64,
            policy_task_starts: 0.0,
            rc_samples: 1,
            rc_horizon: 1,
            policy_rollouts: 128,
            sac_updates_per_epoch: 100,
            buffer_size: 200_000,
            ablation: Ablation::None,
            objective: Objective::Eq3,
            eval_every: 1,
            final_policy: FinalPolicy::Last,
            selection_horizon: 20,
            selection_starts: SelectionStarts::Rehearsal,
            selection_candidates: SelectionCandidates::All,
            generator: PpoConfig { lr: 1e-3, anneal_lr: false, update_epochs: 5, minibatches: 4, hidden: vec![64, 64], ..PpoConfig::default() },
        }
    }
}

impl RedmConfig {
    pub fn validate(&self, task: Task) -> Result<()> {
        let n = self.init_scale.len();
        if n != 1 && n != task.obs_dim() {
            bail!("key `redm.init_scale`: expected 1 or {} values for {task}, got {n}", task.obs_dim());
        }
        for (k, v) in [("horizon", self.horizon), ("planner_trajectories", self.planner_trajectories), ("planner_horizon", self.planner_horizon), ("generation_rollouts", self.generation_rollouts), ("policy_rollouts", self.policy_rollouts), ("rc_samples", self.rc_samples), ("rc_horizon", self.rc_horizon), ("selection_horizon", self.selection_horizon)] {
            if v < 1 {
                bail!("key `redm.{k}`: expected at least 1, got {v}");
            }
        }
        if self.e_total == 0 {
            bail!("key `redm.e_total`: expected at least 1 iteration");
        }
        self.generator.validate("redm.generator")?;
        // An online-only PPO key: refused rather than silently ignored.
        let steps = PpoConfig::default().rollout_steps;
        if self.generator.rollout_steps != steps {
            bail!("key `redm.generator.rollout_steps`: generation rolls out `redm.generation_rollouts` trajectories of `redm.horizon` steps per epoch; set those instead (got {}, expected the unused default {steps})", self.generator.rollout_steps);
        }
        let field = self.restoring_stiffness[..] != [0.0];
        let ranges = [("model_gain", &self.model_gain), ("kinematic_dt_scale", &self.kinematic_dt_scale), ("restoring_stiffness", &self.restoring_stiffness)];
        for (key, range) in ranges.into_iter().filter(|(key, _)| field || *key != "restoring_stiffness") {
            match range[..] {
                [g] if g > 0.0 => {}
                [lo, hi] if lo > 0.0 && hi >= lo => {}
                _ => bail!("key `redm.{key}`: expected [value] or [lo, hi] with 0 < lo <= hi, got {range:?}"),
            }
        }
        if self.kinematic_prior && task.kinematics().is_empty() {
            bail!("key `redm.kinematic_prior`: {task} observes no position/velocity pair, so there is no kinematic prior to add; set it to false");
        }
        if field && task.height_gradient().is_none() {
            bail!("key `redm.restoring_stiffness`: {task}'s goal is not a height, so there is no field to add; set it to [0.0]");
        }
        if self.open_loop_steps < 0 {
            bail!("key `redm.open_loop_steps`: expected 0 (off) or a number of steps, got {}", self.open_loop_steps);
        }
        // Zero rows: asks whether the task has start states without drawing from the generator
        // (validation must not shift the run's random stream).
        if task.start_states(0, Device::Cpu).is_none() {
            if self.open_loop_steps > 0 {
                bail!("key `redm.open_loop_steps`: {task}'s start states are not known to redm, so there is no open-loop test; set it to 0");
            }
            if self.selection_starts == SelectionStarts::Task {
                bail!("key `redm.selection_starts`: {task}'s start states are not known to redm; set it to \"rehearsal\"");
            }
            if self.policy_task_starts > 0.0 {
                bail!("key `redm.policy_task_starts`: {task}'s start states are not known to redm; set it to 0");
            }
        }
        if !(0.0..=1.0).contains(&self.policy_task_starts) {
            bail!("key `redm.policy_task_starts`: expected a fraction in [0, 1], got {}", self.policy_task_starts);
        }
        if !(0.0..=1.0).contains(&self.open_loop_max_success) {
            bail!("key `redm.open_loop_max_success`: expected a fraction in [0, 1], got {}", self.open_loop_max_success);
        }
        if field && !self.kinematic_prior {
            bail!("key `redm.restoring_stiffness`: the field's step is the kinematic prior's dt; set `redm.kinematic_prior = true` too");
        }
        twin_mirrors(task, self)?;
        Ok(())
    }
}

/// Start states of the open-loop test (`redm.open_loop_steps`) and the most draws it makes.
const OPEN_LOOP_STARTS: i64 = 128;
const OPEN_LOOP_MAX_DRAWS: usize = 1000;

/// A fresh candidate model ([`draw_candidate`]), drawn again while it fails the open-loop test
/// (`redm.open_loop_steps`).
pub fn new_candidate(task: Task, cfg: &RedmConfig, device: Device) -> Result<GaussianEnsemble> {
    Ok(new_candidate_counted(task, cfg, device)?.0)
}

/// [`new_candidate`] and the number of draws it took.
fn new_candidate_counted(task: Task, cfg: &RedmConfig, device: Device) -> Result<(GaussianEnsemble, usize)> {
    if cfg.open_loop_steps == 0 {
        return Ok((draw_candidate(task, cfg, device)?, 1));
    }
    let starts = task.start_states(OPEN_LOOP_STARTS, device).context("open-loop test without start states (validated)")?;
    let mut fewest = f64::INFINITY;
    for draws in 1..=OPEN_LOOP_MAX_DRAWS {
        let m = draw_candidate(task, cfg, device)?;
        let success = open_loop_success(&m, task, &starts, cfg.open_loop_steps);
        if success <= cfg.open_loop_max_success {
            return Ok((m, draws));
        }
        fewest = fewest.min(success);
    }
    bail!(
        "key `redm.open_loop_max_success`: in none of {OPEN_LOOP_MAX_DRAWS} fresh candidates did every constant action fail from more than {} of the start states (at best a constant action succeeded from {fewest:.2}); raise it, lower `redm.open_loop_steps` or change the candidate priors",
        cfg.open_loop_max_success
    )
}

/// The largest fraction of `starts` from which a constant action (−bound, 0, +bound on every
/// dimension) succeeds within `steps` steps of `model`'s mean (E = 1): reaches the goal where
/// [`Task::terminal_is_goal`], survives the steps otherwise.
fn open_loop_success(model: &GaussianEnsemble, task: Task, starts: &Tensor, steps: i64) -> f64 {
    let (n, device) = (starts.size()[0], starts.device());
    let b = task.action_bound();
    let actions = Tensor::from_slice(&[-b as f32, 0.0, b as f32]).to_device(device).repeat_interleave_self_int(n, 0, None).unsqueeze(-1).repeat([1, task.act_dim() as i64]);
    let s0 = starts.repeat([3, 1]);
    // Given actions cover the step after the last too (the rollout's bootstrap action).
    let given: Vec<Tensor> = (0..=steps).map(|_| actions.shallow_clone()).collect();
    let noise: Vec<Tensor> = (0..steps).map(|_| s0.zeros_like()).collect();
    let r = rollout(model, 3 * n, MemberDraw::PerTrajectory, Behaviour::Given(&given), task, steps, &s0, Some(&noise));
    success_by_block(&r, task, 3).max().double_value(&[])
}

/// The fraction of the trajectories in each of `blocks` equal, consecutive row blocks of `r` that
/// succeed by its last step: reach the goal where [`Task::terminal_is_goal`], survive otherwise.
/// `[blocks]`.
fn success_by_block(r: &Rollout, task: Task, blocks: i64) -> Tensor {
    let (alive, term) = (r.alive.last().expect("steps >= 1"), r.terminal.last().expect("steps >= 1"));
    let survived: Tensor = alive * (1.0 - term.to_kind(Kind::Float));
    let success = if task.terminal_is_goal() { 1.0 - survived } else { survived };
    success.view([blocks, -1]).mean_dim(1, false, Kind::Float)
}

/// A fresh candidate model (E = 1, Δs only) with the input scaler and output unit set from the
/// task's bounds, so that the same network size suits tasks whose states differ in scale by 1000x.
fn draw_candidate(task: Task, cfg: &RedmConfig, device: Device) -> Result<GaussianEnsemble> {
    let dcfg = DynamicsConfig { members: 1, elites: 1, hidden: cfg.model_hidden.clone(), weight_decay: vec![0.0; cfg.model_hidden.len() + 1], predict_reward: false, ..DynamicsConfig::default() };
    let mut m = GaussianEnsemble::new(task.obs_dim() as i64, task.act_dim() as i64, &dcfg, device)?;
    let (lo, hi) = task.state_bounds();
    let half: Vec<f32> = lo.iter().zip(&hi).map(|(l, h)| ((h - l) / 2.0) as f32).collect();
    let (mid, spread) = match cfg.model_input_scale {
        InputScale::Bounds => (
            Tensor::from_slice(&lo.iter().zip(&hi).map(|(l, h)| ((l + h) / 2.0) as f32).collect::<Vec<_>>()).to_device(device),
            Tensor::from_slice(&half).to_device(device),
        ),
        InputScale::Rehearsal => {
            let s = initial_states(task, cfg, 4096, device);
            (s.mean_dim(0, false, Kind::Float), s.std_dim(0, false, false).clamp_min(1e-3))
        }
    };
    let act = task.act_dim() as i64;
    let mu = Tensor::cat(&[mid, Tensor::zeros([act], (Kind::Float, device))], 0);
    let std = Tensor::cat(&[spread, Tensor::full([act], task.action_bound(), (Kind::Float, device))], 0);
    m.set_scaler(&mu, &std);
    // One value is fixed; [lo, hi] is log-uniform per candidate (drawn from LibTorch's stream, so
    // a fixed value leaves the stream as it was).
    let draw = |range: &[f64]| match range[..] {
        [lo, hi] => (lo.ln() + Tensor::rand([1], (Kind::Double, Device::Cpu)).double_value(&[0]) * (hi / lo).ln()).exp(),
        _ => range[0],
    };
    m.scale_mean_output(draw(&cfg.model_gain));
    let scale: Vec<f32> = half.iter().map(|h| h * cfg.delta_scale as f32).collect();
    m.set_target_scale(&Tensor::from_slice(&scale).to_device(device));
    m.set_max_std(cfg.model_max_std);
    if cfg.kinematic_prior {
        let k = draw(&cfg.kinematic_dt_scale);
        let links: Vec<_> = task.kinematics().iter().map(|l| l.scaled(k)).collect();
        m.set_kinematic_prior(&links, cfg.kinematic_semi_implicit);
        if let Some(gradient) = task.height_gradient().filter(|_| cfg.restoring_stiffness[..] != [0.0]) {
            m.set_restoring_field(&gradient, &links, draw(&cfg.restoring_stiffness))?;
        }
    }
    m.set_drift_free(!cfg.model_free_drift);
    Ok(m)
}

/// Rehearsal initial states: N(0, diag(init_scale²)) clipped to the state bounds, conditioned on
/// not being terminal (the terminal function is task knowledge: an episode cannot start in a
/// terminal state, and rollouts from one would end before the policy acts).
pub fn initial_states(task: Task, cfg: &RedmConfig, n: i64, device: Device) -> Tensor {
    let scale = if cfg.init_scale.len() == 1 { vec![cfg.init_scale[0] as f32; task.obs_dim()] } else { cfg.init_scale.iter().map(|&v| v as f32).collect() };
    let scale = Tensor::from_slice(&scale).to_device(device);
    let draw = || task.initial_states(n, &scale, device);
    let mut s = draw();
    // Bounded redraws: even a 4% acceptance rate leaves ~3e-4 of the rows terminal after 200.
    for _ in 0..200 {
        let bad = task.terminal(&s);
        if !bool::try_from(bad.any()).unwrap_or(false) {
            break;
        }
        s = s.where_self(&bad.logical_not().unsqueeze(-1), &draw());
    }
    s
}

/// Who acts in a rollout of a candidate model.
#[derive(Clone, Copy)]
enum Behaviour<'a> {
    /// The meta-policy with its context window.
    Policy(&'a Sac),
    /// Uniform random actions: the random-shooting planner. Of the `per_state` consecutive rows
    /// that branch from one state, row j draws from ±bound·min_scale^(j/(per_state−1)), log-spaced
    /// from the full range down to `min_scale` of it (1: plain uniform, as in the paper).
    Uniform { per_state: i64, min_scale: f64 },
    /// ReDM-o's planner π_b (noisy, so that N trajectories differ).
    Planner(&'a dyn Fn(&Tensor) -> Tensor),
    /// Actions drawn in advance, one `[R, a]` tensor per step (uniform draws of a chunked planner).
    Given(&'a [Tensor]),
}

impl Behaviour<'_> {
    /// The actions at step `t` from states `s`.
    fn act(self, task: Task, s: &Tensor, win: &ContextWindow, t: usize) -> Tensor {
        match self {
            Behaviour::Policy(sac) => sac.act(s, Some((&win.window, &win.valid)), false),
            Behaviour::Planner(f) => f(s),
            Behaviour::Given(actions) => actions[t].shallow_clone(),
            Behaviour::Uniform { per_state, min_scale } => uniform_actions(task, s.size()[0], per_state, min_scale, s.device()),
        }
    }
}

/// `rows` uniform actions of [`Behaviour::Uniform`].
fn uniform_actions(task: Task, rows: i64, per_state: i64, min_scale: f64, device: Device) -> Tensor {
    let u = (Tensor::rand([rows, task.act_dim() as i64], (Kind::Float, device)) * 2.0 - 1.0) * task.action_bound();
    if min_scale >= 1.0 {
        return u;
    }
    let j = Tensor::arange(rows, (Kind::Int64, device)).remainder(per_state).to_kind(Kind::Float) / (per_state - 1).max(1) as f64;
    u * (j * min_scale.ln()).exp().unsqueeze(-1)
}

/// Which member of a stacked ensemble steps each rollout row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MemberDraw {
    /// Trajectory b stays in member `b / per_model` for all H steps: ReDM's and MAPLE's candidate
    /// sets, where the context policy identifies the one model its trajectory runs in.
    PerTrajectory,
    /// A uniformly drawn member at every step, as MOPO's rollouts (OfflineRL-Kit
    /// `EnsembleDynamics.step`: `random_elite_idxs` per row and step). Drawn as a random
    /// permutation of the rows over the members, so each row's member is uniform and independent
    /// across steps while the batched forward keeps its `[members, per_model]` layout.
    PerStep,
}

/// One batch of H-step rollouts in candidate models; time-major lists of `[B, ·]` tensors.
/// Trajectory b runs in member `b / per_model` of the (stacked) models.
struct Rollout {
    obs: Vec<Tensor>,
    act: Vec<Tensor>,
    next_obs: Vec<Tensor>,
    /// The model's sampled output in its own units (its PPO "action") and its log-probability.
    y: Vec<Tensor>,
    model_log_prob: Vec<Tensor>,
    reward: Vec<Tensor>,
    terminal: Vec<Tensor>,
    /// 1 while the trajectory has not terminated before step t.
    alive: Vec<Tensor>,
    /// Policy windows before acting at s_{t+1} (for r^c) — index t holds the window after step t.
    windows_after: Vec<(Tensor, Tensor)>,
    /// The action at s_H (bootstraps the model's value at the horizon).
    final_action: Tensor,
}

impl Rollout {
    /// Undiscounted return of each trajectory, [B].
    fn returns(&self) -> Tensor {
        (Tensor::stack(&self.reward, 0) * Tensor::stack(&self.alive, 0)).sum_dim_intlist(0, false, Kind::Float)
    }

    /// The trajectories `idx` only.
    fn select(&self, idx: &Tensor) -> Rollout {
        let pick = |v: &Vec<Tensor>| v.iter().map(|t| t.index_select(0, idx)).collect();
        let windows_after = self.windows_after.iter().map(|(w, v)| (w.index_select(0, idx), v.index_select(0, idx))).collect();
        Rollout {
            obs: pick(&self.obs),
            act: pick(&self.act),
            next_obs: pick(&self.next_obs),
            y: pick(&self.y),
            model_log_prob: pick(&self.model_log_prob),
            reward: pick(&self.reward),
            terminal: pick(&self.terminal),
            alive: pick(&self.alive),
            windows_after,
            final_action: self.final_action.index_select(0, idx),
        }
    }
}

/// Rolls out `horizon` steps from `s0` ([members x per_model, o]). `noise[t]` ([B, o]), when
/// given, are the models' standard-normal draws at step t (shared with other rollouts).
#[allow(clippy::too_many_arguments)]
fn rollout(models: &GaussianEnsemble, per_model: i64, draw: MemberDraw, who: Behaviour, task: Task, horizon: i64, s0: &Tensor, noise: Option<&[Tensor]>) -> Rollout {
    tch::no_grad(|| {
        let device = s0.device();
        let m = models.members;
        let n = m * per_model;
        let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
        let context_len = if let Behaviour::Policy(sac) = who { sac.context_len } else { 0 };
        let mut s = s0.shallow_clone();
        let mut win = ContextWindow::new(n, context_len, 2 * o + a, device);
        let mut alive = Tensor::ones([n], (Kind::Float, device));
        let scale = models.delta_scale();
        let mut r = Rollout { obs: vec![], act: vec![], next_obs: vec![], y: vec![], model_log_prob: vec![], reward: vec![], terminal: vec![], alive: vec![], windows_after: vec![], final_action: Tensor::new() };
        for t in 0..horizon {
            let act = who.act(task, &s, &win, t as usize);
            // Row i of the model batch is trajectory perm[i]; `back` restores trajectory order.
            let perm = (draw == MemberDraw::PerStep).then(|| {
                let p = Tensor::randperm(n, (Kind::Int64, device));
                let inverse = p.argsort(0, false);
                (p, inverse)
            });
            let to_model = |x: &Tensor| perm.as_ref().map_or_else(|| x.shallow_clone(), |(p, _)| x.index_select(0, p));
            let back = |x: &Tensor| perm.as_ref().map_or_else(|| x.shallow_clone(), |(_, inv)| x.index_select(0, inv));
            let s_m = to_model(&s).view([m, per_model, o]);
            let (mean, logvar) = models.forward(&s_m, &to_model(&act).view([m, per_model, a]));
            let log_std = &logvar * 0.5;
            let eps = noise.map_or_else(|| mean.randn_like(), |z| to_model(&z[t as usize]).view([m, per_model, o]));
            let y = &mean + log_std.exp() * eps;
            let lp = back(&gaussian_log_prob(&y, &mean, &log_std).sum_dim_intlist(-1, false, Kind::Float).view([n]));
            let s_next = task.clip_to_bounds(&back(&(s_m + &y * &scale).view([n, o])));
            let y = back(&y.view([n, o]));
            let (rew, term) = task.outcome(&s, &act, &s_next);
            if context_len > 0 {
                win.push(&transition_features(&s, &act, &s_next));
            }
            r.obs.push(s.shallow_clone());
            r.act.push(act);
            r.next_obs.push(s_next.shallow_clone());
            r.y.push(y);
            r.model_log_prob.push(lp);
            r.reward.push(rew);
            r.terminal.push(term.shallow_clone());
            r.alive.push(alive.shallow_clone());
            r.windows_after.push((win.window.shallow_clone(), win.valid.shallow_clone()));
            alive = &alive * (1.0 - term.to_kind(Kind::Float));
            s = s_next;
        }
        r.final_action = who.act(task, &s, &win, horizon as usize);
        r
    })
}

/// Discounted return of branches from the rows of `s` [R, o] in `model` (E = 1) under the task's
/// reward and terminal functions, one step per entry of `noise` ([R, o] standard-normal draws of
/// the model at that step); rows where `live` is 0 (terminal starts) return 0.
fn branch_return(model: &GaussianEnsemble, task: Task, s: &Tensor, live: &Tensor, who: Behaviour, mut win: ContextWindow, noise: &[Tensor], gamma: f64) -> Tensor {
    let mut s = s.shallow_clone();
    let mut alive = live.shallow_clone();
    let mut ret = live.zeros_like();
    let mut disc = 1.0;
    for (t, eps) in noise.iter().enumerate() {
        let act = who.act(task, &s, &win, t);
        let sn = task.clip_to_bounds(&model.step_with_noise(&s, &act, eps).select(0, 0));
        let (rew, term) = task.outcome(&s, &act, &sn);
        ret += rew * &alive * disc;
        alive = &alive * term.logical_not().to_kind(Kind::Float);
        if matches!(who, Behaviour::Policy(_)) {
            win.push(&transition_features(&s, &act, &sn));
        }
        disc *= gamma;
        s = sn;
    }
    ret
}

/// Branch rows per chunk of planner work (BRANCH_CHUNK_ROWS / k states with their k branches): the
/// candidate's activations stay in cache (the planner's [N·H·B, 64] batch in one piece is
/// memory-bound, ~1.7x slower).
const BRANCH_CHUNK_ROWS: i64 = 8192;

/// Returns of `k` branches from each row of `s` [R, o] ([`branch_return`] on the rows repeated `k`
/// times, one chunk of rows at a time), [R, k]. Every branch from a row sees that row's model noise
/// `noise[t]` [R, o]; `window` holds the policy's context windows at `s` for policy branches.
/// Uniform actions are drawn for all rows, in the order one batch would draw them; then only the
/// live rows branch, since a terminal row's branches return 0 whatever they do (InvertedPendulum:
/// 95 % of the generated states of a first generation are terminal). Policy and π_b branches
/// draw their actions as they go, so skipping rows would change the run's random streams: there
/// every row branches.
#[allow(clippy::too_many_arguments)]
fn branch_returns(model: &GaussianEnsemble, task: Task, s: &Tensor, live: &Tensor, k: i64, who: Behaviour, window: Option<(&Tensor, &Tensor)>, noise: &[Tensor], gamma: f64) -> Tensor {
    let Behaviour::Uniform { per_state, min_scale } = who else {
        return branch_chunks(model, task, s, live, k, who, window, noise, gamma);
    };
    let rows = s.size()[0];
    let drawn: Vec<Tensor> = noise.iter().map(|_| uniform_actions(task, rows * k, per_state, min_scale, s.device()).view([rows, k, -1])).collect();
    let idx = live.gt(0.5).nonzero().squeeze_dim(-1);
    let n = idx.size()[0];
    let returns = Tensor::zeros([rows, k], (Kind::Float, s.device()));
    if n == 0 {
        return returns;
    }
    let pick = |t: &Tensor| t.index_select(0, &idx);
    let given: Vec<Tensor> = drawn.iter().map(|a| pick(a).view([n * k, -1])).collect();
    let eps: Vec<Tensor> = noise.iter().map(pick).collect();
    returns.index_copy(0, &idx, &branch_chunks(model, task, &pick(s), &pick(live), k, Behaviour::Given(&given), None, &eps, gamma))
}

/// [`branch_returns`] of every row, BRANCH_CHUNK_ROWS branch rows at a time (`Given` actions are
/// `[R·k, a]`, row-major over the rows' branches).
#[allow(clippy::too_many_arguments)]
fn branch_chunks(model: &GaussianEnsemble, task: Task, s: &Tensor, live: &Tensor, k: i64, who: Behaviour, window: Option<(&Tensor, &Tensor)>, noise: &[Tensor], gamma: f64) -> Tensor {
    let rows = s.size()[0];
    let per_chunk = (BRANCH_CHUNK_ROWS / k).max(1);
    let parts: Vec<Tensor> = (0..rows)
        .step_by(per_chunk as usize)
        .map(|start| {
            let n = per_chunk.min(rows - start);
            let part = |t: &Tensor| t.narrow(0, start, n).repeat_interleave_self_int(k, 0, None);
            let eps: Vec<Tensor> = noise.iter().map(part).collect();
            let given: Vec<Tensor>;
            let who = match who {
                Behaviour::Given(actions) => {
                    given = actions.iter().map(|a| a.narrow(0, start * k, n * k)).collect();
                    Behaviour::Given(&given)
                }
                other => other,
            };
            let win = window.map_or_else(|| ContextWindow::new(1, 0, 1, s.device()), |(w, v)| ContextWindow { window: part(w), valid: part(v) });
            branch_return(model, task, &part(s), &part(live), who, win, &eps, gamma).view([n, k])
        })
        .collect();
    Tensor::cat(&parts, 0)
}

/// Model-generation reward terms for every step of a rollout in `model` (E = 1).
struct ModelReward {
    /// r^c(s_{t+1}) and r^e(s_{t+1}), [H, B] (0 where s_{t+1} is terminal).
    rc: Tensor,
    re: Tensor,
}

/// r^c and r^e of Eq. 3 at every generated state s'. r^c is the policy's discounted return over
/// `rc_horizon` steps from s' in the model (1 step: E_{a'~π(·|s',z')} r(s', a', s''), Eq. 2 as
/// printed), averaged over `rc_samples` branches; r^e is the best of N uniform-random branches of
/// `planner_horizon` steps. Every branch from the same s' sees the same model noise (common random
/// numbers), so r^e - r^c measures what actions achieve, not which branch was lucky.
fn model_reward(model: &GaussianEnsemble, r: &Rollout, sac: &Sac, planner: Behaviour, task: Task, cfg: &RedmConfig) -> ModelReward {
    tch::no_grad(|| {
        let h = r.next_obs.len() as i64;
        let n = r.next_obs[0].size()[0];
        let o = task.obs_dim() as i64;
        let rows = h * n;
        let next = Tensor::stack(&r.next_obs, 0).view([rows, o]);
        let live = Tensor::stack(&r.terminal, 0).logical_not().view([rows]).to_kind(Kind::Float);
        let steps = cfg.rc_horizon.max(cfg.planner_horizon);
        let noise: Vec<Tensor> = (0..steps).map(|_| Tensor::randn([rows, o], (Kind::Float, next.device()))).collect();
        let branches = |k: i64, len: i64, who: Behaviour, window: Option<(&Tensor, &Tensor)>| branch_returns(model, task, &next, &live, k, who, window, &noise[..len as usize], cfg.planner_gamma);
        let stack = |i: usize| Tensor::stack(&r.windows_after.iter().map(|w| if i == 0 { w.0.shallow_clone() } else { w.1.shallow_clone() }).collect::<Vec<_>>(), 0);
        let (window, valid) = (stack(0), stack(1));
        let (window, valid) = (window.view([rows, window.size()[2], window.size()[3]]), valid.view([rows, valid.size()[2]]));
        let rc = branches(cfg.rc_samples, cfg.rc_horizon, Behaviour::Policy(sac), Some((&window, &valid))).mean_dim(1, false, Kind::Float);
        let re = cfg.eligibility.aggregate(&branches(cfg.planner_trajectories, cfg.planner_horizon, planner, None));
        ModelReward { rc: rc.view([h, n]), re: re.view([h, n]) }
    })
}

/// Statistics of one generated candidate.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GenerationStats {
    /// Eq3: mean r^c over generated states; Regret: the policy's mean H-step return in the model.
    pub rc_mean: f64,
    /// Eq3: mean r^e over generated states; Regret: the best random trajectory's mean return.
    pub re_mean: f64,
    /// Mean model reward per state (Eq3) or per start (Regret: λ·best − policy).
    pub model_reward_mean: f64,
    pub policy_reward_in_model: f64,
    pub ppo: ppo::PpoStats,
    /// ReDM-o: epochs the supervised pre-fit ran (Algorithm 5 line 2) before early stopping.
    pub pretrain_epochs: usize,
    /// ReDM-o: the candidate's data NLL loss after the pre-fit and after generation
    /// ([`OfflineGuide::probe_nll`]).
    pub data_nll_prefit: f64,
    pub data_nll: f64,
    /// With `normalize_reward`: the fraction of live steps whose scaled reward hit the ±10 clip,
    /// averaged over the E_model epochs.
    pub reward_clip_fraction: f64,
    /// Fresh candidates drawn until one passed the open-loop test (1 without it).
    pub candidate_draws: usize,
    pub seconds: f64,
}

/// The model's PPO experience from one rollout with per-step model rewards `reward` [H, B]:
/// observation (s, a, flag) where `flag` tells the critic (never the model, which only reads
/// (s, a)) who acted, so one value function serves both kinds of trajectory.
fn model_experience(r: &Rollout, reward: &Tensor, flag: f64, value: &Mlp, gcfg: &PpoConfig) -> PpoBatch {
    let h = r.obs.len() as i64;
    let n = r.obs[0].size()[0];
    let device = reward.device();
    let tag = |t: Tensor| Tensor::cat(&[&t, &t.narrow(-1, 0, 1).full_like(flag)], -1);
    let alive = Tensor::stack(&r.alive, 0);
    let obs = tag(Tensor::cat(&[Tensor::stack(&r.obs, 0), Tensor::stack(&r.act, 0)], -1));
    let mut next_act: Vec<Tensor> = r.act[1..].iter().map(|t| t.shallow_clone()).collect();
    next_act.push(r.final_action.shallow_clone());
    let next_obs = tag(Tensor::cat(&[Tensor::stack(&r.next_obs, 0), Tensor::stack(&next_act, 0)], -1));
    let terminated = Tensor::stack(&r.terminal, 0).to_kind(Kind::Float);
    let last = Tensor::zeros([h, n], (Kind::Float, device));
    let _ = last.get(h - 1).fill_(1.0);
    let dones = terminated.maximum(&last);
    let (values, next_values) = tch::no_grad(|| (value.forward(&obs).squeeze_dim(-1), value.forward(&next_obs).squeeze_dim(-1)));
    let (adv, ret) = ppo::gae(reward, &values, &next_values, &terminated, &dones, gcfg.gamma, gcfg.gae_lambda);
    // Only steps before a terminal state are the model's experience.
    let keep = alive.view([-1]).gt(0.5).nonzero().squeeze_dim(-1);
    let flat = |t: &Tensor| t.reshape([h * n, -1]).index_select(0, &keep);
    PpoBatch {
        obs: flat(&obs),
        actions: flat(&Tensor::stack(&r.y, 0)),
        log_probs: flat(&Tensor::stack(&r.model_log_prob, 0)).squeeze_dim(-1),
        advantages: flat(&adv).squeeze_dim(-1),
        returns: flat(&ret).squeeze_dim(-1),
        values: flat(&values).squeeze_dim(-1),
    }
}

/// One PPO batch from rollouts with their per-step model rewards [H, B] and critic flags (see
/// [`model_experience`]); with `norm`, the rewards are scaled by the running return scale after
/// all of this epoch's returns are recorded, so every part of the batch shares one scale. Also
/// returns the fraction of live steps the scaling clips, averaged over the parts (0 without `norm`).
fn experiences(parts: &[(&Rollout, Tensor, f64)], mut norm: Option<&mut ReturnNormalizer>, value: &Mlp, gcfg: &PpoConfig) -> (PpoBatch, f64) {
    let clipped = norm.as_deref_mut().map_or(0.0, |n| {
        let alive: Vec<Tensor> = parts.iter().map(|(r, _, _)| Tensor::stack(&r.alive, 0)).collect();
        for ((_, reward, _), alive) in parts.iter().zip(&alive) {
            n.observe(reward, alive);
        }
        parts.iter().zip(&alive).map(|((_, reward, _), alive)| n.clipped_fraction(reward, alive)).sum::<f64>() / parts.len().max(1) as f64
    });
    let batches: Vec<PpoBatch> = parts.iter().map(|(r, reward, flag)| model_experience(r, &norm.as_deref().map_or_else(|| reward.shallow_clone(), |n| n.apply(reward)), *flag, value, gcfg)).collect();
    let cat = |f: &dyn Fn(&PpoBatch) -> &Tensor| Tensor::cat(&batches.iter().map(f).collect::<Vec<_>>(), 0);
    (PpoBatch { obs: cat(&|b| &b.obs), actions: cat(&|b| &b.actions), log_probs: cat(&|b| &b.log_probs), advantages: cat(&|b| &b.advantages), returns: cat(&|b| &b.returns), values: cat(&|b| &b.values) }, clipped)
}

/// What Algorithm 5 (ReDM-o, paper Section 3.4 and Appendix B) adds to Algorithm 2.
pub struct OfflineGuide<'a> {
    /// Offline transitions: rollout starts, the pre-fit and the likelihood term of Eq. 4.
    pub data: &'a OfflineTensors,
    /// π_b, the eligibility planner pretrained on the data (noisy actions).
    pub planner: &'a dyn Fn(&Tensor) -> Tensor,
    /// α*: weight of the generation objective against the data log-likelihood (Table 3: 0.01).
    pub alpha_star: f64,
    /// Supervised pre-fit of each new candidate ("fit T_μ with the offline data for several epochs").
    pub pretrain: DynamicsConfig,
    /// Data rows per PPO minibatch for the likelihood term.
    pub nll_batch: i64,
    /// The likelihood term only pulls the candidate back to its pre-fit's data NLL, never past
    /// it ([`likelihood_term`]).
    pub likelihood_floor: bool,
    pub seed: u64,
}

impl OfflineGuide<'_> {
    /// `n` states drawn uniformly from the data.
    pub fn starts(&self, n: i64) -> Tensor {
        let rows = self.data.obs.size()[0];
        self.data.obs.index_select(0, &Tensor::randint(rows, [n], (Kind::Int64, self.data.obs.device())))
    }

    /// `model`'s NLL loss on the data rows `idx`.
    fn nll_at(&self, model: &GaussianEnsemble, idx: &Tensor) -> Tensor {
        let (s, a, s2) = (self.data.obs.index_select(0, idx), self.data.actions.index_select(0, idx), self.data.next_obs.index_select(0, idx));
        model.nll_loss(&s.unsqueeze(0), &a.unsqueeze(0), &((s2 - &s) / model.delta_scale()).unsqueeze(0))
    }

    /// The data NLL that [`GenerationStats`] reports and the floor of [`likelihood_term`]: every
    /// row, or [`NLL_PROBE_ROWS`] evenly spaced ones of a larger dataset (a small forward), without
    /// gradients and without drawing random numbers (the run's streams stay those of Eq. 4 alone).
    fn probe_nll(&self, model: &GaussianEnsemble) -> Result<f64> {
        let rows = self.data.obs.size()[0];
        let step = (rows + NLL_PROBE_ROWS - 1) / NLL_PROBE_ROWS;
        let idx = Tensor::arange_start_step(0, rows, step.max(1), (Kind::Int64, self.data.obs.device()));
        Ok(f64::try_from(tch::no_grad(|| self.nll_at(model, &idx)))?)
    }
}

/// Rows of the data NLL probe (the pre-fit's floor and the reported NLL after generation).
const NLL_PROBE_ROWS: i64 = 8192;

/// Eq. 4's likelihood term for a minibatch NLL `nll`. Without a floor: `nll` itself, as Eq. 4.
/// With the pre-fit's data NLL as `floor`: max(0, nll − floor), so the term stops where the
/// early-stopped pre-fit stopped. Eq. 4's plain term keeps fitting a few hundred transitions
/// past that point (hopper-random-200: NLL −2.6 → −4.0 in five generation epochs, PPO KLs of
/// 100–400; session 35). Measured against Eq. 4 (session 36): no better on halfcheetah-random-200,
/// worse on hopper-random-200, because that extra fitting is what fits the early-stopped pre-fits;
/// hence off by default (results/limited_data).
pub fn likelihood_term(nll: Tensor, floor: Option<f64>) -> Tensor {
    match floor {
        Some(f) => (nll - f).relu(),
        None => nll,
    }
}

/// Algorithm 2 (zero data, `guide` None) or Algorithm 5 (ReDM-o): trains a new candidate model
/// by PPO against the current meta-policy, with the objective chosen by `cfg.objective`.
pub fn generate_candidate(task: Task, cfg: &RedmConfig, sac: &Sac, guide: Option<&OfflineGuide>, device: Device) -> Result<(GaussianEnsemble, GenerationStats)> {
    let start = Instant::now();
    let (mut model, draws) = new_candidate_counted(task, cfg, device)?;
    let mut stats = GenerationStats { candidate_draws: draws, ..GenerationStats::default() };
    if let Some(g) = guide {
        let mut rng = crate::run::seed_everything(g.seed);
        stats.pretrain_epochs = model.fit(&g.data.obs, &g.data.actions, &g.data.next_obs, None, &g.pretrain, &mut rng, None)?.epochs;
        stats.data_nll_prefit = g.probe_nll(&model)?;
    }
    let model = model;
    let floor = guide.filter(|g| g.likelihood_floor).map(|_| stats.data_nll_prefit);
    let planner = guide.map_or(Behaviour::Uniform { per_state: cfg.planner_trajectories, min_scale: cfg.planner_min_scale }, |g| Behaviour::Planner(g.planner));
    if cfg.ablation == Ablation::RandomModels {
        stats.seconds = start.elapsed().as_secs_f64();
        return Ok((model, stats));
    }
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    let gcfg = &cfg.generator;
    let vvs = tnn::VarStore::new(device);
    let value: Mlp = ppo::value_net(vvs.root(), o + a + 1, &gcfg.hidden);
    // One Adam over the candidate and its critic: one global gradient norm (CleanRL's PPO).
    let mut opt = Adam::for_stores(&[&model.vs, &vvs], AdamConfig::lr(gcfg.lr).eps(1e-5))?;
    let (use_rc, use_re) = match cfg.ablation {
        Ablation::NoDiversity => (false, true),
        Ablation::NoEligibility => (true, false),
        _ => (true, true),
    };
    let n = cfg.generation_rollouts;
    let h = cfg.horizon;
    // One return scale per candidate, as its critic is fresh (CleanRL's NormalizeReward).
    let mut ret_norm = gcfg.normalize_reward.then(|| ReturnNormalizer::new(gcfg.gamma));
    for epoch in 0..cfg.e_model {
        if gcfg.anneal_lr {
            let lr = gcfg.lr * (1.0 - epoch as f64 / cfg.e_model as f64);
            opt.set_lr(lr);
        }
        let s0 = guide.map_or_else(|| initial_states(task, cfg, n, device), |g| g.starts(n));
        // Regret: every trajectory from a start shares the model's noise (common random numbers).
        let noise: Vec<Tensor> = match cfg.objective {
            Objective::Regret => (0..h).map(|_| Tensor::randn([n, o], (Kind::Float, device))).collect(),
            Objective::Eq3 => Vec::new(),
        };
        let r = rollout(&model, n, MemberDraw::PerTrajectory, Behaviour::Policy(sac), task, h, &s0, (!noise.is_empty()).then_some(&noise[..]));
        let alive = Tensor::stack(&r.alive, 0);
        let live_n = f64::try_from(alive.sum(Kind::Float))?.max(1.0);
        let masked_mean = |t: &Tensor| f64::try_from((t * &alive).sum(Kind::Float)).unwrap_or(f64::NAN) / live_n;
        let ((batch, clipped), rc_mean, re_mean, reward_mean) = match cfg.objective {
            Objective::Eq3 => {
                let mr = model_reward(&model, &r, sac, planner, task, cfg);
                let reward = -&mr.rc * f64::from(u8::from(use_rc)) + &mr.re * (cfg.lambda * f64::from(u8::from(use_re)));
                let reward_mean = masked_mean(&reward);
                (experiences(&[(&r, reward, 0.0)], ret_norm.as_mut(), &value, gcfg), masked_mean(&mr.rc), masked_mean(&mr.re), reward_mean)
            }
            Objective::Regret => {
                // N uniform-random trajectories from each start; the best (or a uniformly drawn
                // one, an unbiased sample of their mean) stands for the planner.
                let np = cfg.planner_trajectories;
                let rep: Vec<Tensor> = noise.iter().map(|e| e.repeat_interleave_self_int(np, 0, None)).collect();
                let random = rollout(&model, n * np, MemberDraw::PerTrajectory, planner, task, h, &s0.repeat_interleave_self_int(np, 0, None), Some(&rep));
                let pick = cfg.eligibility.pick(&random.returns().view([n, np]));
                let best = random.select(&(pick + Tensor::arange(n, (Kind::Int64, device)) * np));
                let (pr, br) = (Tensor::stack(&r.reward, 0), Tensor::stack(&best.reward, 0));
                let mut parts = Vec::new();
                if use_rc {
                    parts.push((&r, -pr, 0.0));
                }
                if use_re {
                    parts.push((&best, br * cfg.lambda, 1.0));
                }
                let (p_ret, b_ret) = (f64::try_from(r.returns().mean(Kind::Float))?, f64::try_from(best.returns().mean(Kind::Float))?);
                (experiences(&parts, ret_norm.as_mut(), &value, gcfg), p_ret, b_ret, cfg.lambda * b_ret - p_ret)
            }
        };
        let value_fn = |x: &Tensor| value.forward(x);
        // Eq. 4: α* (generation objective) - log-likelihood of a data minibatch under the model.
        let aux = || guide.map_or_else(|| Tensor::zeros([], (Kind::Float, device)), |g| likelihood_term(g.nll_at(&model, &Tensor::randint(g.data.obs.size()[0], [g.nll_batch], (Kind::Int64, device))), floor));
        let reg = guide.map(|g| ppo::Regulariser { pg_weight: g.alpha_star, aux: &aux });
        let st = ppo::update_regularised(&model as &dyn GaussianPolicy, &value_fn, &mut opt, &batch, gcfg, reg.as_ref());
        stats.reward_clip_fraction += clipped / cfg.e_model as f64;
        if epoch + 1 == cfg.e_model {
            stats.rc_mean = rc_mean;
            stats.re_mean = re_mean;
            stats.model_reward_mean = reward_mean;
            stats.policy_reward_in_model = masked_mean(&Tensor::stack(&r.reward, 0));
            stats.ppo = st;
        }
    }
    if let Some(g) = guide {
        stats.data_nll = g.probe_nll(&model)?;
    }
    stats.seconds = start.elapsed().as_secs_f64();
    Ok((model, stats))
}

/// What one round of policy optimisation measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PolicyStats {
    /// Mean undiscounted H-step return of the policy in each candidate (last epoch).
    pub return_per_model: Vec<f64>,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub seconds: f64,
}

/// At least `n` starts of the policy's rehearsal rollouts, rounded up to a multiple of `members`
/// so that every candidate gets the same number of trajectories in [`add_model_rollouts`]: the
/// rehearsal initial states, each replaced by a real start state with probability
/// `policy_task_starts`.
pub fn starts_for(task: Task, cfg: &RedmConfig, members: i64, n: i64, device: Device) -> Tensor {
    let n = members * ((n + members - 1) / members);
    let rehearsal = initial_states(task, cfg, n, device);
    if cfg.policy_task_starts == 0.0 {
        // No draws beyond the paper's, so runs without the option keep their random stream.
        return rehearsal;
    }
    let real = task.start_states(n, device).expect("validated: policy_task_starts needs the task's start states");
    let pick = Tensor::rand([n, 1], (Kind::Float, device)).lt(cfg.policy_task_starts);
    real.where_self(&pick, &rehearsal)
}

/// Rows per chunk of [`Penalty::uncertainty`]'s full-ensemble forward.
const PENALTY_CHUNK_ROWS: i64 = 8192;

/// MOPO's uncertainty penalty (Yu et al. 2020), used by MOPO, MAPLE and ReDM-o: synthetic rewards
/// become r - `coef` · min(max_i ||σ_i(s, a)||₂, `max`) over the members of a supervised ensemble,
/// then clipped to `clip` (MAPLE's reward clip; MOPO has neither cap nor clip).
pub struct Penalty<'a> {
    pub ensemble: &'a GaussianEnsemble,
    pub coef: f64,
    pub max: f64,
    pub clip: Option<(f64, f64)>,
}

impl Penalty<'_> {
    /// u(s, a) for rows `s` [B, o], `a` [B, a]: [B], capped at `max`. The full ensemble runs on
    /// [`PENALTY_CHUNK_ROWS`] rows at a time: all B·H rows of a rollout batch at once would hold
    /// members × rows × width activations (0.8 GB a layer for MAPLE's 20 members at 2500 × 20 rows).
    pub fn uncertainty(&self, s: &Tensor, a: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let (o, scale) = (self.ensemble.obs_dim, self.ensemble.delta_scale());
            // `split` yields at least one (possibly empty) chunk, so `cat` always has an input.
            let chunks: Vec<Tensor> = s
                .split(PENALTY_CHUNK_ROWS, 0)
                .iter()
                .zip(a.split(PENALTY_CHUNK_ROWS, 0).iter())
                .map(|(s, a)| {
                    let (_, logvar) = self.ensemble.forward(s, a);
                    let std = (logvar.narrow(-1, 0, o) * 0.5).exp() * &scale;
                    std.square().sum_dim_intlist(-1, false, Kind::Float).sqrt().amax(&[0i64][..], false)
                })
                .collect();
            Tensor::cat(&chunks, 0).clamp_max(self.max)
        })
    }

    /// Penalised rewards of rows `s`, `a` with task rewards `r` (all [B, ·] / [B]).
    pub fn apply(&self, r: &Tensor, s: &Tensor, a: &Tensor) -> Tensor {
        let r = r - self.uncertainty(s, a) * self.coef;
        match self.clip {
            Some((lo, hi)) => r.clamp(lo, hi),
            None => r,
        }
    }
}

/// Rolls out the meta-policy for `horizon` steps from `starts` ([n, o]) in `candidates`
/// (trajectories spread evenly over them, at least one each: with fewer starts than candidates
/// the starts are reused in turn; each step's member drawn as `draw` says) and stores each one's
/// steps before termination as an episode in `buffer`, rewards penalised by `penalty` if given.
#[allow(clippy::too_many_arguments)]
pub fn add_model_rollouts(task: Task, sac: &Sac, buffer: &mut ReplayBuffer, candidates: &GaussianEnsemble, draw: MemberDraw, starts: &Tensor, horizon: i64, penalty: Option<&Penalty>) -> CandidateReturns {
    let m = candidates.members;
    let n = starts.size()[0];
    let per_model = (n / m).max(1);
    let starts = starts.index_select(0, &Tensor::arange(m * per_model, (Kind::Int64, starts.device())).remainder(n));
    let r = rollout(candidates, per_model, draw, Behaviour::Policy(sac), task, horizon, &starts, None);
    // [B, H, ·] per trajectory.
    let bt = |v: &Vec<Tensor>| Tensor::stack(v, 1);
    let (obs, act, next, mut rew, term, alive) = (bt(&r.obs), bt(&r.act), bt(&r.next_obs), bt(&r.reward), bt(&r.terminal).to_kind(Kind::Float), bt(&r.alive));
    if let Some(p) = penalty {
        let (b, h) = (m * per_model, horizon);
        rew = p.apply(&rew.view([b * h]), &obs.view([b * h, -1]), &act.view([b * h, -1])).view([b, h]);
    }
    let lengths: Vec<i64> = Vec::try_from(alive.sum_dim_intlist(1, false, Kind::Int64)).unwrap_or_default();
    for (i, &len) in lengths.iter().enumerate() {
        if len == 0 {
            continue;
        }
        let i = i as i64;
        let cut = |t: &Tensor| t.get(i).narrow(0, 0, len);
        buffer.push(&cut(&obs), &cut(&act), &cut(&rew), &cut(&next), &cut(&term), true);
    }
    let per_candidate = |x: Tensor| Vec::<f64>::try_from(x.view([m, per_model]).mean_dim(1, false, Kind::Float).to_kind(Kind::Double)).unwrap_or_default();
    CandidateReturns { task: per_candidate(r.returns()), trained: per_candidate((rew * alive).sum_dim_intlist(1, false, Kind::Float)) }
}

/// Mean undiscounted return per candidate of the rollouts [`add_model_rollouts`] stored (with
/// [`MemberDraw::PerStep`]: per group of trajectories that started in that member's share).
pub struct CandidateReturns {
    /// With the task's reward.
    pub task: Vec<f64>,
    /// With the reward SAC trains on: penalised and clipped where a [`Penalty`] is given.
    pub trained: Vec<f64>,
}

/// Algorithm 3: context-SAC on rollouts in the candidate set, trajectories spread evenly over
/// the candidates.
pub fn optimize_policy(task: Task, cfg: &RedmConfig, sac: &mut Sac, buffer: &mut ReplayBuffer, candidates: &GaussianEnsemble, device: Device) -> Result<PolicyStats> {
    let start = Instant::now();
    let mut stats = PolicyStats::default();
    for _ in 0..cfg.e_policy {
        let starts = starts_for(task, cfg, candidates.members, cfg.policy_rollouts, device);
        stats.return_per_model = add_model_rollouts(task, sac, buffer, candidates, MemberDraw::PerTrajectory, &starts, cfg.horizon, None).task;
        if sac.updates == 0 {
            // Once, on the first rehearsal data (kept from then on, and across a resume).
            sac.fit_context_scaler(buffer);
        }
        for _ in 0..cfg.sac_updates_per_epoch {
            let st = sac.update(buffer);
            stats.critic_loss = st.critic_loss;
            stats.alpha = st.alpha;
            if let Some(l) = st.actor_loss {
                stats.actor_loss = l;
            }
        }
    }
    stats.seconds = start.elapsed().as_secs_f64();
    Ok(stats)
}

/// Mean undiscounted `steps`-step return of the policy in each member of `models`, every member
/// starting from the same states `starts` [n, o] (paper Figure 6 compares these with the real env).
pub fn returns_in_models(models: &GaussianEnsemble, sac: &Sac, task: Task, starts: &Tensor, steps: i64) -> Vec<f64> {
    let m = models.members;
    let n = starts.size()[0];
    let r = rollout(models, n, MemberDraw::PerTrajectory, Behaviour::Policy(sac), task, steps, &starts.repeat([m, 1]), None);
    let total = (Tensor::stack(&r.reward, 1) * Tensor::stack(&r.alive, 1)).sum_dim_intlist(1, false, Kind::Float);
    Vec::try_from(total.view([m, n]).mean_dim(1, false, Kind::Float).to_kind(Kind::Double)).unwrap_or_default()
}

/// Minimal model error Δ (paper Section 4.2): mean over real transitions of
/// min_M ||M(s, a) - s'||² with M's mean prediction.
pub fn minimal_model_error(models: &GaussianEnsemble, transitions: &[(Vec<f32>, Vec<f32>, Vec<f32>)], task: Task, device: Device) -> f64 {
    if transitions.is_empty() {
        return f64::NAN;
    }
    let n = transitions.len() as i64;
    let flat = |f: &dyn Fn(&(Vec<f32>, Vec<f32>, Vec<f32>)) -> &Vec<f32>| {
        let v: Vec<f32> = transitions.iter().flat_map(|t| f(t).iter().copied()).collect();
        Tensor::from_slice(&v).to_device(device).view([n, -1])
    };
    let (s, a, s2) = (flat(&|t| &t.0), flat(&|t| &t.1), flat(&|t| &t.2));
    tch::no_grad(|| {
        let (pred, _) = models.sample(&s, &a, true);
        let pred = task.clip_to_bounds(&pred.view([-1, task.obs_dim() as i64])).view([models.members, n, -1]);
        let err = (pred - s2).square().sum_dim_intlist(-1, false, Kind::Float);
        f64::try_from(err.amin(&[0i64][..], false).mean(Kind::Float)).unwrap_or(f64::NAN)
    })
}

/// Version of the checkpoint layout (`checkpoints/state.json` + safetensors files).
pub const CHECKPOINT_FORMAT: u32 = 1;

/// Progress of a ReDM run, saved with every checkpoint.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainState {
    pub format: u32,
    /// Iterations completed (candidates in the set); epochs completed for an offline run.
    pub iterations: usize,
    pub redm_version: String,
    pub seed: u64,
    /// Hash of the run's resolved config ([`Config::hash`]).
    pub config_hash: String,
    /// The architecture keys of the config ([`Config::architecture`]).
    pub architecture: std::collections::BTreeMap<String, serde_json::Value>,
}

impl TrainState {
    pub(crate) fn new(config: &Config) -> TrainState {
        TrainState { format: CHECKPOINT_FORMAT, iterations: 0, redm_version: env!("CARGO_PKG_VERSION").into(), seed: config.run.seed, config_hash: config.hash(), architecture: config.architecture() }
    }

    /// Refuses a checkpoint of another format or architecture, naming the differing keys.
    pub(crate) fn check(&self, config: &Config, path: &Path) -> Result<()> {
        if self.format != CHECKPOINT_FORMAT {
            bail!("{}: checkpoint format {} (redm {}), this redm reads format {CHECKPOINT_FORMAT}", path.display(), self.format, self.redm_version);
        }
        let now = config.architecture();
        let keys: std::collections::BTreeSet<&String> = now.keys().chain(self.architecture.keys()).collect();
        let differ: Vec<String> = keys
            .into_iter()
            .filter(|k| now.get(*k) != self.architecture.get(*k))
            .map(|k| format!("{k} (checkpoint {}, config {})", self.architecture.get(k).map_or("absent".into(), |v| v.to_string()), now.get(k).map_or("absent".into(), |v| v.to_string())))
            .collect();
        if !differ.is_empty() {
            bail!("{}: checkpoint was written with another architecture; differing keys: {}", path.display(), differ.join(", "));
        }
        Ok(())
    }
}

fn save_checkpoint(dir: &Path, sac: &Sac, buffer: &ReplayBuffer, models: &[GaussianEnsemble], random_models: &[GaussianEnsemble], state: &TrainState) -> Result<()> {
    let ck = dir.join("checkpoints");
    std::fs::create_dir_all(ck.join("models"))?;
    std::fs::create_dir_all(ck.join("random_models"))?;
    // Models are written once; the policy and the state are replaced atomically, state last.
    for (sub, set) in [("models", models), ("random_models", random_models)] {
        for (i, m) in set.iter().enumerate() {
            let p = ck.join(sub).join(format!("model_{i:03}.safetensors"));
            if !p.exists() {
                m.save(&p)?;
            }
        }
    }
    buffer.save(&ck.join("buffer.safetensors"))?;
    sac.save(&ck.join("policy.safetensors"))?;
    write_atomic(&ck.join("state.json"), serde_json::to_string_pretty(state)?.as_bytes())
}

fn load_models(dir: &Path, n: usize, task: Task, cfg: &RedmConfig, device: Device) -> Result<Vec<GaussianEnsemble>> {
    (0..n)
        .map(|i| {
            let mut m = new_candidate(task, cfg, device)?;
            m.load(&dir.join(format!("model_{i:03}.safetensors")))?;
            Ok(m)
        })
        .collect()
}

/// The policy of a checkpoint a run resumes from, optimiser states included where the file has
/// them (older checkpoints lack them: their Adam restarts, and a line says so).
pub(crate) fn resume_policy(sac: &mut Sac, path: &Path) -> Result<()> {
    if !sac.load(path)? {
        eprintln!("{}: no optimiser state in this checkpoint (written by an older redm); Adam restarts", path.display());
    }
    Ok(())
}

/// The replay buffer of a checkpoint a run resumes from (`checkpoints/buffer.safetensors`); older
/// checkpoints have none, and their buffer restarts empty (a line says so).
pub(crate) fn resume_buffer(buffer: &mut ReplayBuffer, ck: &Path) -> Result<()> {
    let path = ck.join("buffer.safetensors");
    if path.exists() {
        buffer.load(&path)
    } else {
        eprintln!("{}: no replay buffer in this checkpoint (written by an older redm); it restarts empty", ck.display());
        Ok(())
    }
}

pub(crate) fn load_state(ck: &Path) -> Result<TrainState> {
    let path = ck.join("state.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: no checkpoint", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a redm train state", path.display()))
}

/// Which candidate set of a run.
#[derive(Clone, Copy, Debug)]
pub enum CandidateSet {
    /// The generated candidates (`checkpoints/models`).
    Generated,
    /// M^random of the same size (`checkpoints/random_models`).
    Random,
}

impl CandidateSet {
    pub fn dir_name(self) -> &'static str {
        match self {
            CandidateSet::Generated => "models",
            CandidateSet::Random => "random_models",
        }
    }
}

/// A candidate set of a ReDM run directory's last checkpoint.
pub fn load_candidates(run_dir: &Path, config: &Config, set: CandidateSet, device: Device) -> Result<Vec<GaussianEnsemble>> {
    let ck = run_dir.join("checkpoints");
    let state = load_state(&ck)?;
    load_models(&ck.join(set.dir_name()), state.iterations, config.run.task, &config.redm, device)
}

/// What `train` returns.
pub struct Trained {
    pub sac: Sac,
    pub models: Vec<GaussianEnsemble>,
    pub run: RunDir,
}

/// Builds the meta-policy (context SAC) of a ReDM run.
/// The context-conditioned SAC of Algorithm 3, or plain SAC for an offline MOPO run (the one
/// learner here without context), so that every command rebuilds a run's policy the same way.
pub fn new_policy(config: &Config, device: Device) -> Result<Sac> {
    let task = config.run.task;
    let plain = !config.offline.dataset.is_empty() && config.offline.algo == crate::offline::OfflineAlgo::Mopo;
    Sac::new(task.obs_dim() as i64, task.act_dim() as i64, task.action_bound(), &config.sac, (!plain).then_some(&config.encoder), device)?.with_mirror(task)
}

/// The final policy of a finished run directory (`checkpoints/policy.safetensors`), built by
/// [`new_policy`] from the run's config: the deployed one (averaged with `sac.average_tau`).
pub fn load_policy(config: &Config, run_dir: &Path, device: Device) -> Result<Sac> {
    let mut sac = new_policy(config, device)?;
    sac.load(&run_dir.join("checkpoints").join("policy.safetensors"))?;
    sac.adopt_average();
    Ok(sac)
}

/// Algorithm 4. `resume`: continue the run in that directory from its last checkpoint.
pub fn train(config: &Config, run: RunDir, resume: bool, device: Device) -> Result<Trained> {
    let task = config.run.task;
    let cfg = &config.redm;
    cfg.validate(task)?;
    let mut sac = new_policy(config, device)?;
    let ck = run.path.join("checkpoints");
    let mut state = TrainState::new(config);
    let (mut models, mut random_models) = (Vec::new(), Vec::new());
    if resume {
        state = load_state(&ck)?;
        state.check(config, &ck.join("state.json"))?;
        run.record_resume(config)?;
        // The iteration in progress when the run died may have logged metrics: drop them.
        crate::run::prune_metrics(&run.path, "iteration", state.iterations as f64)?;
        // The final selection is redone at the end.
        crate::run::prune_metrics(&run.path, "snapshot", -1.0)?;
        resume_policy(&mut sac, &ck.join("policy.safetensors"))?;
        models = load_models(&ck.join("models"), state.iterations, task, cfg, device)?;
        random_models = load_models(&ck.join("random_models"), state.iterations, task, cfg, device)?;
        // A kill between the checkpoint and its snapshot leaves that snapshot missing.
        let snap = snapshot_path(&run.path, state.iterations);
        if state.iterations > 0 && !snap.exists() {
            write_snapshot(&ck, &snap)?;
        }
        eprintln!("resuming {} after iteration {}", run.path.display(), state.iterations);
    }
    let mut buffer = ReplayBuffer::new(cfg.buffer_size, task.obs_dim() as i64, task.act_dim() as i64, device);
    if resume {
        resume_buffer(&mut buffer, &ck)?;
    }
    let mut metrics: MetricsWriter = run.metrics()?;
    let mut eval_env = if cfg.eval_every > 0 { Some(GymEnv::for_task(task, config.run.param)?) } else { None };
    let bar = crate::run::progress(cfg.e_total as u64, "redm");
    bar.set_position(state.iterations as u64);
    let start = Instant::now();
    for k in state.iterations..cfg.e_total {
        // Reproducible per iteration, also across a resume.
        tch::manual_seed((config.run.seed as i64) * 1_000_003 + k as i64);
        let (model, gen) = generate_candidate(task, cfg, &sac, None, device)?;
        models.push(model);
        random_models.push(new_candidate(task, cfg, device)?);
        let stacked = rehearsal_set(&models, task, cfg)?;
        let pol = optimize_policy(task, cfg, &mut sac, &mut buffer, &stacked, device)?;
        crate::rl::ensure_finite("critic_loss", pol.critic_loss, &format!("iteration {}", k + 1))?;
        let mut rec = record! {
            "iteration" => k + 1, "models" => models.len(),
            "rc_mean" => gen.rc_mean, "re_mean" => gen.re_mean, "model_reward_mean" => gen.model_reward_mean,
            "policy_reward_in_new_model" => gen.policy_reward_in_model, "gen_policy_loss" => gen.ppo.policy_loss, "gen_value_loss" => gen.ppo.value_loss, "gen_explained_var" => gen.ppo.explained_variance,
            "gen_approx_kl" => gen.ppo.approx_kl, "gen_lr" => gen.ppo.lr, "gen_reward_clip_fraction" => gen.reward_clip_fraction, "gen_seconds" => gen.seconds, "gen_candidate_draws" => gen.candidate_draws,
            "model_return_mean" => mean(&pol.return_per_model), "model_return_min" => pol.return_per_model.iter().copied().fold(f64::INFINITY, f64::min),
            "model_return_max" => pol.return_per_model.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            "critic_loss" => pol.critic_loss, "actor_loss" => pol.actor_loss, "alpha" => pol.alpha, "policy_seconds" => pol.seconds,
        };
        if let Some(env) = eval_env.as_mut().filter(|_| (k + 1) % cfg.eval_every == 0 || k + 1 == cfg.e_total) {
            let (res, transitions) = sac.with_average(|sac| -> Result<_> {
                let mut actor = ContextActor::new(sac, task, device);
                Ok((evaluate(env, &mut actor, config.eval.episodes, config.run.seed + 10_000)?, actor.transitions))
            })?;
            let random_stack = rehearsal_set(&random_models, task, cfg)?;
            rec.insert("real_return_mean".into(), res.mean.into());
            rec.insert("real_return_std".into(), res.std.into());
            rec.insert("min_model_error".into(), minimal_model_error(&stacked, &transitions, task, device).into());
            rec.insert("min_model_error_random".into(), minimal_model_error(&random_stack, &transitions, task, device).into());
            bar.set_message(format!("real return {:.1}", res.mean));
        }
        rec.insert("wall_s".into(), start.elapsed().as_secs_f64().into());
        rec.insert("peak_rss_mib".into(), crate::run::peak_rss_mib().into());
        metrics.log("iteration", &rec)?;
        metrics.log("model_returns", &record! {"iteration" => k + 1, "returns" => pol.return_per_model})?;
        state.iterations = k + 1;
        state.config_hash = config.hash();
        save_checkpoint(&run.path, &sac, &buffer, &models, &random_models, &state)?;
        let snap = snapshot_path(&run.path, k + 1);
        write_snapshot(&ck, &snap)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    select_final_policy(config, &mut sac, &models, &run, &mut metrics, device)?;
    sac.adopt_average();
    plot_curves(&run.path);
    Ok(Trained { sac, models, run })
}

/// A run's curves per iteration: `plots/returns.png` (real return at `run.param` and the mean
/// return in the candidates) and `plots/min_model_error.png` (the generated set against M^random,
/// paper Figure 2).
fn plot_curves(dir: &Path) {
    use crate::run::{plot_metrics, Curve};
    let curve = |label, y| Curve { label, stream: "iteration", x: "iteration", y };
    plot_metrics(dir, "returns", "ReDM: return per iteration", ("iteration (candidate models)", "return"), false, &[curve("real env", "real_return_mean"), curve("in the candidates (H steps)", "model_return_mean")]);
    plot_metrics(dir, "min_model_error", "minimal model error on the policy's real transitions", ("iteration (candidate models)", "min_M ||M(s,a) - s'||^2"), true, &[curve("generated set", "min_model_error"), curve("M^random", "min_model_error_random")]);
}

/// The set the policy rehearses in (and is scored and fine-tuned in): the candidates stacked,
/// followed by their twins under each reflection of [`twin_mirrors`], one block per reflection.
pub fn rehearsal_set(models: &[GaussianEnsemble], task: Task, cfg: &RedmConfig) -> Result<GaussianEnsemble> {
    let mut twins = vec![];
    for m in twin_mirrors(task, cfg)? {
        for model in models {
            twins.push(model.reflected(&m)?);
        }
    }
    GaussianEnsemble::stack(&models.iter().chain(&twins).collect::<Vec<_>>())
}

/// The reflections besides the identity that the rehearsal set holds every candidate under:
/// a ↦ −a (`redm.mirror_actions`), the task's mirror (`redm.mirror_states`), and with both their
/// composition, so that the set is closed under each.
fn twin_mirrors(task: Task, cfg: &RedmConfig) -> Result<Vec<Mirror>> {
    let actions = Mirror::negated_actions(task);
    let states = match (cfg.mirror_states, task.mirror()) {
        (false, _) => None,
        (true, Some(m)) => Some(m),
        (true, None) => bail!("key `redm.mirror_states`: task {task} has no mirror symmetry (Task::mirror: inverted-pendulum and acrobot have one); set it to false"),
    };
    Ok(match (cfg.mirror_actions, states) {
        (false, None) => vec![],
        (true, None) => vec![actions],
        (false, Some(m)) => vec![m],
        (true, Some(m)) => vec![actions.clone(), m.clone(), actions.then(&m)],
    })
}

/// Copies the checkpoint's policy (in `ck`) to `snap` atomically: a kill leaves no partial file.
fn write_snapshot(ck: &Path, snap: &Path) -> Result<()> {
    std::fs::create_dir_all(snap.parent().expect("snapshots dir"))?;
    let src = ck.join("policy.safetensors");
    crate::checkpoint::replace_atomically(snap, &snap.with_extension("tmp"), |tmp| {
        std::fs::copy(&src, tmp).map(drop).with_context(|| format!("copying {} to {}", src.display(), tmp.display()))
    })
}

/// The policy after iteration `k` (1-based) of the run in `dir`.
fn snapshot_path(dir: &Path, k: usize) -> std::path::PathBuf {
    dir.join("checkpoints").join("snapshots").join(format!("policy_{k:03}.safetensors"))
}

/// The start states of the rollouts that score the snapshots (`redm.selection_starts`).
fn selection_starts(task: Task, cfg: &RedmConfig, device: Device) -> Result<Tensor> {
    let n = cfg.policy_rollouts.max(64);
    Ok(match cfg.selection_starts {
        SelectionStarts::Rehearsal => initial_states(task, cfg, n, device),
        SelectionStarts::Task => task.start_states(n, device).context("selection from start states (validated)")?,
    })
}

/// Scores every iteration's policy on the final candidate set, or on its members that random
/// actions fail (`selection_candidates`; mean and worst per-candidate return from the same
/// starts, [`selection_starts`]; rows of `selection.csv`) and, for
/// `final_policy = best-in-candidates`, loads the best one into `sac` and the checkpoint.
fn select_final_policy(config: &Config, sac: &mut Sac, models: &[GaussianEnsemble], run: &RunDir, metrics: &mut MetricsWriter, device: Device) -> Result<()> {
    let (task, cfg) = (config.run.task, &config.redm);
    let set = rehearsal_set(models, task, cfg)?;
    tch::manual_seed(config.run.seed as i64 * 1_000_003 - 2);
    let starts = selection_starts(task, cfg, device)?;
    let set = match cfg.selection_candidates {
        SelectionCandidates::All => set,
        SelectionCandidates::RandomFails => {
            let success = random_success(&set, task, &starts, cfg.selection_horizon);
            let kept: Vec<i64> = (0..set.members).filter(|&i| success[i as usize] <= cfg.open_loop_max_success).collect();
            metrics.log("selection_candidates", &record! {"members" => set.members, "kept" => kept.clone(), "random_success" => success})?;
            if kept.is_empty() {
                eprintln!("selection: random actions succeed in every candidate, so all {} score the policies", set.members);
                set
            } else {
                set.select(&kept)?
            }
        }
    };
    let mut best = (f64::NEG_INFINITY, cfg.e_total);
    let mut candidate = new_policy(config, device)?;
    for k in 1..=cfg.e_total {
        let path = snapshot_path(&run.path, k);
        if !path.exists() {
            continue; // a run started before snapshots existed
        }
        candidate.load(&path)?;
        candidate.adopt_average();
        tch::manual_seed(config.run.seed as i64 * 1_000_003 - 3);
        let returns = returns_in_models(&set, &candidate, task, &starts, cfg.selection_horizon);
        let mean_return = mean(&returns);
        if mean_return > best.0 {
            best = (mean_return, k);
        }
        metrics.log("selection", &record! {"snapshot" => k, "final_set_return_mean" => mean_return, "final_set_return_min" => returns.iter().copied().fold(f64::INFINITY, f64::min)})?;
    }
    if cfg.final_policy == FinalPolicy::BestInCandidates && best.1 != cfg.e_total {
        eprintln!("final policy: iteration {} (mean return {:.2} over the final candidate set)", best.1, best.0);
        let path = snapshot_path(&run.path, best.1);
        sac.load(&path)?;
        std::fs::copy(&path, run.path.join("checkpoints").join("policy.safetensors"))?;
    }
    Ok(())
}

/// Per member of `set`, the fraction of `starts` from which uniform random actions succeed within
/// `steps` steps ([`success_by_block`]), with the scoring rollouts' sampled noise.
fn random_success(set: &GaussianEnsemble, task: Task, starts: &Tensor, steps: i64) -> Vec<f64> {
    let (m, n) = (set.members, starts.size()[0]);
    let r = rollout(set, n, MemberDraw::PerTrajectory, Behaviour::Uniform { per_state: 1, min_scale: 1.0 }, task, steps, &starts.repeat([m, 1]), None);
    Vec::try_from(success_by_block(&r, task, m).to_kind(Kind::Double)).unwrap_or_default()
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rehearsal_initial_states_are_in_bounds_and_not_terminal() {
        let cfg = RedmConfig::default();
        for task in [Task::InvertedPendulum, Task::MountainCar, Task::Acrobot] {
            let s = initial_states(task, &cfg, 4096, Device::Cpu);
            assert!(!bool::try_from(task.terminal(&s).any()).unwrap(), "{task}");
            assert!(bool::try_from(task.clip_to_bounds(&s).eq_tensor(&s).all()).unwrap(), "{task}");
        }
    }

    /// r − c·min(u, max), then MAPLE's clip: checked against the uncapped uncertainty by hand.
    #[test]
    fn penalty_caps_the_uncertainty_and_clips_the_reward() {
        tch::manual_seed(5);
        let m = new_candidate(Task::Hopper, &RedmConfig::default(), Device::Cpu).unwrap();
        let (s, a) = (Tensor::randn([32, 11], (Kind::Float, Device::Cpu)), Tensor::rand([32, 3], (Kind::Float, Device::Cpu)));
        let r = Tensor::randn([32], (Kind::Float, Device::Cpu)) * 3.0;
        let free = Penalty { ensemble: &m, coef: 0.5, max: f64::INFINITY, clip: None };
        let u = free.uncertainty(&s, &a);
        let cap = f64::try_from(u.median()).unwrap();
        assert!(f64::try_from(u.min()).unwrap() < cap, "the cap must bind on some rows only");
        let capped = Penalty { max: cap, ..free };
        assert!(bool::try_from(capped.uncertainty(&s, &a).allclose(&u.clamp_max(cap), 1e-6, 1e-6, false)).unwrap());
        assert!(bool::try_from(free.apply(&r, &s, &a).allclose(&(&r - &u * 0.5), 1e-6, 1e-6, false)).unwrap());
        let clipped = Penalty { clip: Some((-1.0, 0.5)), ..capped };
        let want = (&r - u.clamp_max(cap) * 0.5).clamp(-1.0, 0.5);
        assert!(bool::try_from(clipped.apply(&r, &s, &a).allclose(&want, 1e-6, 1e-6, false)).unwrap());
    }

    #[test]
    fn candidates_predict_in_units_of_the_state_bounds() {
        let cfg = RedmConfig::default();
        let m = new_candidate(Task::MountainCar, &cfg, Device::Cpu).unwrap();
        let scale: Vec<f32> = Vec::try_from(m.delta_scale()).unwrap();
        // half-ranges 0.9 and 0.07 times delta_scale 0.1
        assert!((scale[0] - 0.09).abs() < 1e-6 && (scale[1] - 0.007).abs() < 1e-6, "{scale:?}");
    }

    #[test]
    fn model_gain_scales_a_fresh_candidates_mean_and_input_scale_follows_the_rehearsal_states() {
        let task = Task::InvertedPendulum;
        let s = Tensor::randn([64, 4], (Kind::Float, Device::Cpu)) * 0.1;
        let a = Tensor::randn([64, 1], (Kind::Float, Device::Cpu));
        let fresh = |cfg: &RedmConfig| {
            tch::manual_seed(11);
            new_candidate(task, cfg, Device::Cpu).unwrap()
        };
        let plain = fresh(&RedmConfig::default());
        let strong = fresh(&RedmConfig { model_gain: vec![7.0], ..RedmConfig::default() });
        let (m1, v1) = plain.forward(&s, &a);
        let (m7, v7) = strong.forward(&s, &a);
        assert!(bool::try_from((m1 * 7.0).allclose(&m7, 1e-5, 1e-6, false)).unwrap());
        assert!(bool::try_from(v1.allclose(&v7, 1e-6, 1e-6, false)).unwrap(), "the noise head is left alone");
        // A range draws one gain per candidate inside it.
        let ranged = fresh(&RedmConfig { model_gain: vec![2.0, 3.0], ..RedmConfig::default() });
        let ratio = f64::try_from(ranged.forward(&s, &a).0.abs().sum(Kind::Double) / plain.forward(&s, &a).0.abs().sum(Kind::Double)).unwrap();
        assert!((2.0..=3.0).contains(&ratio), "gain {ratio}");
        assert!(RedmConfig { model_gain: vec![3.0, 2.0], ..RedmConfig::default() }.validate(task).is_err());
        // Bounds: the pole angle is scaled by its half-range 0.5; rehearsal: by the std of the
        // non-terminal starts (|angle| < 0.2, about 0.115).
        let std = |m: &GaussianEnsemble| Vec::<f32>::try_from(m.scaler().1).unwrap();
        assert!((std(&plain)[1] - 0.5).abs() < 1e-6);
        let rehearsal = fresh(&RedmConfig { model_input_scale: InputScale::Rehearsal, ..RedmConfig::default() });
        assert!((std(&rehearsal)[1] - 0.115).abs() < 0.01, "{:?}", std(&rehearsal));
        assert_eq!(std(&rehearsal)[4], 3.0, "actions keep their bound");
    }

    /// `restoring_stiffness` is refused where the goal is no height or the kinematic prior is off,
    /// and otherwise gives each candidate its field.
    #[test]
    fn restoring_stiffness_is_validated_and_set() {
        let on = RedmConfig { kinematic_prior: true, restoring_stiffness: vec![0.2, 0.6], ..RedmConfig::default() };
        on.validate(Task::Acrobot).unwrap();
        for (task, cfg) in [(Task::InvertedPendulum, on.clone()), (Task::Acrobot, RedmConfig { kinematic_prior: false, ..on.clone() }), (Task::Acrobot, RedmConfig { restoring_stiffness: vec![-1.0], ..on.clone() })] {
            let err = format!("{:#}", cfg.validate(task).unwrap_err());
            assert!(err.contains("redm.restoring_stiffness"), "{err}");
        }
        tch::manual_seed(0);
        let m = new_candidate(Task::Acrobot, &on, Device::Cpu).unwrap();
        assert!(m.vs.variables().contains_key("restoring_field"));
        let off = new_candidate(Task::Acrobot, &RedmConfig { kinematic_prior: true, ..RedmConfig::default() }, Device::Cpu).unwrap();
        assert!(!off.vs.variables().contains_key("restoring_field"));
    }

    /// `open_loop_success` is the largest fraction of starts from which a constant action
    /// succeeds, against a step-by-step loop over the candidate's mean for each constant; the
    /// filter keeps the first draw that passes and rejects every one before it (replayed from the
    /// same seed: start states first, then the draws); bad values are refused by name.
    #[test]
    fn open_loop_test_rejects_candidates_a_constant_action_solves() {
        let task = Task::Acrobot;
        // The M^random Acrobot priors of configs/acrobot_random_models.toml with the restoring
        // field of session 49: a quarter of the draws let a constant torque (or none) swing up from
        // rest (16 of 60 in results/open_loop_filter/; 3 of these 6).
        let cfg = RedmConfig { model_gain: vec![10.0, 30.0], model_max_std: 0.1, kinematic_prior: true, kinematic_dt_scale: vec![0.5, 2.5], kinematic_semi_implicit: true, restoring_stiffness: vec![0.2, 0.6], model_free_drift: false, ..RedmConfig::default() };
        let steps = 60;
        let by_hand = |m: &GaussianEnsemble, starts: &Tensor| {
            let n = starts.size()[0];
            [-1.0f64, 0.0, 1.0]
                .iter()
                .map(|&c| {
                    let (mut s, mut reached) = (starts.shallow_clone(), Tensor::zeros([n], (Kind::Bool, Device::Cpu)));
                    let a = Tensor::full([n, 1], c, (Kind::Float, Device::Cpu));
                    for _ in 0..steps {
                        s = task.clip_to_bounds(&m.step_with_noise(&s, &a, &s.zeros_like()).select(0, 0));
                        reached = reached.logical_or(&task.terminal(&s));
                    }
                    reached.to_kind(Kind::Float).mean(Kind::Float).double_value(&[])
                })
                .fold(0.0, f64::max)
        };
        tch::manual_seed(3);
        let starts = task.start_states(128, Device::Cpu).unwrap();
        let successes: Vec<f64> = (0..6)
            .map(|_| {
                let m = draw_candidate(task, &cfg, Device::Cpu).unwrap();
                let s = open_loop_success(&m, task, &starts, steps);
                assert!((s - by_hand(&m, &starts)).abs() < 1e-6, "{s} vs {}", by_hand(&m, &starts));
                s
            })
            .collect();
        assert!(successes.iter().any(|&s| s > 0.5) && successes.contains(&0.0), "{successes:?}");

        let on = RedmConfig { open_loop_steps: steps, open_loop_max_success: 0.1, ..cfg.clone() };
        on.validate(task).unwrap();
        let mut rejected = 0;
        for seed in 0..4 {
            tch::manual_seed(seed);
            let (kept, draws) = new_candidate_counted(task, &on, Device::Cpu).unwrap();
            tch::manual_seed(seed);
            let starts = task.start_states(OPEN_LOOP_STARTS, Device::Cpu).unwrap();
            for k in 1..=draws {
                let m = draw_candidate(task, &cfg, Device::Cpu).unwrap();
                let s = open_loop_success(&m, task, &starts, steps);
                assert_eq!(s <= 0.1, k == draws, "seed {seed}, draw {k} of {draws}: success {s}");
                if k == draws {
                    let same = kept.vs.variables().iter().all(|(name, t)| t.equal(&m.vs.variables()[name]));
                    assert!(same, "seed {seed}: the kept candidate is not the passing draw");
                }
            }
            rejected += draws - 1;
        }
        assert!(rejected > 0, "no draw was rejected: the test does not exercise the filter");

        // Surviving one step of InvertedPendulum from its ±0.01 starts is certain: nothing passes.
        let never = RedmConfig { open_loop_steps: 1, open_loop_max_success: 0.0, ..RedmConfig::default() };
        let err = format!("{:#}", new_candidate(Task::InvertedPendulum, &never, Device::Cpu).err().expect("no candidate passes"));
        assert!(err.contains("redm.open_loop_max_success") && err.contains("1000"), "{err}");
        for (t, bad) in [(task, RedmConfig { open_loop_steps: -1, ..cfg.clone() }), (task, RedmConfig { open_loop_max_success: 1.5, ..cfg.clone() }), (Task::Hopper, RedmConfig { open_loop_steps: 10, ..RedmConfig::default() })] {
            let err = format!("{:#}", bad.validate(t).unwrap_err());
            assert!(err.contains("redm.open_loop_"), "{err}");
        }
    }

    /// `selection_starts = "task"` scores from the real start states (Acrobot: every angle and
    /// velocity within ±0.1 of hanging at rest), `"rehearsal"` from N(0, I); validation draws
    /// nothing from the generator (it would shift the run's random stream) and refuses a task
    /// without start states by key.
    #[test]
    fn selection_starts_follow_the_key_and_validation_draws_nothing() {
        let task = Task::Acrobot;
        let angle_and_speed = |s: &Tensor| {
            let th = s.select(1, 1).atan2(&s.select(1, 0)).abs().max().double_value(&[]);
            (th, s.narrow(1, 4, 2).abs().max().double_value(&[]))
        };
        let real = RedmConfig { selection_starts: SelectionStarts::Task, ..RedmConfig::default() };
        let (th, speed) = angle_and_speed(&selection_starts(task, &real, Device::Cpu).unwrap());
        assert!(th <= 0.1 + 1e-6 && speed <= 0.1 + 1e-6, "task starts: |θ| {th}, |θ̇| {speed}");
        let (th, speed) = angle_and_speed(&selection_starts(task, &RedmConfig::default(), Device::Cpu).unwrap());
        assert!(th > 1.0 && speed > 1.0, "rehearsal starts: |θ| {th}, |θ̇| {speed}");
        assert_eq!(selection_starts(task, &real, Device::Cpu).unwrap().size(), [128, 6]);

        let next_draw = |validate: bool| {
            tch::manual_seed(11);
            if validate {
                RedmConfig { open_loop_steps: 10, ..real.clone() }.validate(task).unwrap();
            }
            Tensor::rand([4], (Kind::Float, Device::Cpu))
        };
        assert!(next_draw(true).equal(&next_draw(false)), "validation moved the generator");
        let err = format!("{:#}", real.validate(Task::Walker2d).unwrap_err());
        assert!(err.contains("redm.selection_starts") && err.contains("rehearsal"), "{err}");
    }

    /// `policy_task_starts` replaces that fraction of the policy's starts, row by row, with the
    /// task's real start states (InvertedPendulum: every coordinate within ±0.01, which N(0, I)
    /// rows essentially never are); 0 draws exactly the rehearsal initial states, nothing more.
    #[test]
    fn policy_task_starts_mix_in_the_real_start_states() {
        let task = Task::InvertedPendulum;
        let base = RedmConfig::default();
        let at_rest = |s: &Tensor| s.abs().amax([1i64].as_slice(), false).le(0.01 + 1e-6).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        tch::manual_seed(5);
        let plain = starts_for(task, &base, 4, 4000, Device::Cpu);
        tch::manual_seed(5);
        assert!(plain.equal(&initial_states(task, &base, 4000, Device::Cpu)), "fraction 0 changed the draws");
        assert_eq!(at_rest(&plain), 0.0);
        for f in [0.3, 1.0] {
            let mixed = starts_for(task, &RedmConfig { policy_task_starts: f, ..base.clone() }, 4, 3998, Device::Cpu);
            assert_eq!(mixed.size(), [4000, 4]);
            let got = at_rest(&mixed);
            assert!((got - f).abs() < 0.03, "fraction {f}: {got} of the starts at rest");
        }
        for (cfg, t) in [(RedmConfig { policy_task_starts: 1.5, ..base.clone() }, task), (RedmConfig { policy_task_starts: 0.5, ..base.clone() }, Task::Walker2d)] {
            let err = format!("{:#}", cfg.validate(t).unwrap_err());
            assert!(err.contains("redm.policy_task_starts"), "{err}");
        }
    }

    /// `random_success` gives every member of a stacked set its own fraction of starts from which
    /// uniform random torque swings it up: against a step-by-step Monte Carlo of each candidate
    /// alone (its own draws, so within sampling error), on candidates that differ (session 49's
    /// field priors: random torque swings some up from rest and not others).
    #[test]
    fn random_success_is_each_members_own() {
        let task = Task::Acrobot;
        let cfg = RedmConfig { model_gain: vec![10.0, 30.0], model_max_std: 0.1, kinematic_prior: true, kinematic_dt_scale: vec![0.5, 2.5], kinematic_semi_implicit: true, restoring_stiffness: vec![0.2, 0.6], model_free_drift: false, ..RedmConfig::default() };
        let (steps, n) = (100, 256);
        tch::manual_seed(5);
        let starts = task.start_states(n, Device::Cpu).unwrap();
        let models: Vec<GaussianEnsemble> = (0..6).map(|_| draw_candidate(task, &cfg, Device::Cpu).unwrap()).collect();
        let set = GaussianEnsemble::stack(&models.iter().collect::<Vec<_>>()).unwrap();
        let batch = random_success(&set, task, &starts, steps);
        assert_eq!(batch.len(), 6);
        for (k, (m, &p)) in models.iter().zip(&batch).enumerate() {
            let (mut s, mut reached) = (starts.shallow_clone(), Tensor::zeros([n], (Kind::Bool, Device::Cpu)));
            for _ in 0..steps {
                let a = Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
                s = task.clip_to_bounds(&m.step_with_noise(&s, &a, &s.randn_like()).select(0, 0));
                reached = reached.logical_or(&task.terminal(&s));
            }
            let by_hand = reached.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
            // Two independent estimates of one fraction from 256 starts each: SE of the
            // difference at most 0.044.
            assert!((p - by_hand).abs() < 0.15, "member {k}: {p} in the set, {by_hand} alone");
        }
        let (lo, hi) = batch.iter().fold((1.0f64, 0.0f64), |(lo, hi), &p| (lo.min(p), hi.max(p)));
        assert!(lo < 0.05 && hi > 0.4, "the test needs candidates that differ by more than the tolerance: {batch:?}");
    }

    /// `kinematic_dt_scale = [lo, hi]` gives each candidate one step multiple inside the range,
    /// applied to every kinematic link; a bad range is refused by name.
    #[test]
    fn kinematic_dt_scale_draws_one_step_per_candidate() {
        let task = Task::InvertedPendulum;
        let s = Tensor::randn([16, 4], (Kind::Float, Device::Cpu)) * 0.1;
        let a = Tensor::randn([16, 1], (Kind::Float, Device::Cpu));
        // The step multiple of each link of a candidate drawn with `seed`: its prior in state
        // units (the same network without the prior subtracted) over 0.04 · velocity.
        let ks = |seed: i64, scale: Vec<f64>| {
            let fresh = |cfg: &RedmConfig| {
                tch::manual_seed(seed);
                new_candidate(task, cfg, Device::Cpu).unwrap()
            };
            let plain = fresh(&RedmConfig::default());
            let m = fresh(&RedmConfig { kinematic_prior: true, kinematic_dt_scale: scale, ..RedmConfig::default() });
            let fixed = (m.forward(&s, &a).0 - plain.forward(&s, &a).0).select(0, 0) * m.delta_scale();
            [(0, 2), (1, 3)].map(|(p, v)| f64::try_from((fixed.select(-1, p) / (s.select(-1, v) * 0.04)).mean(Kind::Double)).unwrap())
        };
        let [kx, kt] = ks(5, vec![1.0]);
        assert!((kx - 1.0).abs() < 1e-3 && (kt - 1.0).abs() < 1e-3, "{kx} {kt}");
        let (first, second) = (ks(5, vec![2.0, 3.0]), ks(6, vec![2.0, 3.0]));
        for [kx, kt] in [first, second] {
            assert!((kx - kt).abs() < 1e-3 && (2.0..=3.0).contains(&kx), "{kx} {kt}");
        }
        assert!((first[0] - second[0]).abs() > 1e-4, "each candidate draws its own step");
        let err = format!("{:#}", RedmConfig { kinematic_dt_scale: vec![0.0], ..RedmConfig::default() }.validate(task).unwrap_err());
        assert!(err.contains("redm.kinematic_dt_scale"), "{err}");
    }

    #[test]
    fn eligibility_takes_the_best_or_the_mean_of_the_planner_branches() {
        let r = Tensor::from_slice(&[1.0f32, 5.0, 3.0, 2.0, 0.0, 4.0]).view([2, 3]);
        assert_eq!(Vec::<f32>::try_from(Eligibility::BestOfN.aggregate(&r)).unwrap(), [5.0, 4.0]);
        assert_eq!(Vec::<f32>::try_from(Eligibility::Mean.aggregate(&r)).unwrap(), [3.0, 2.0]);
        assert_eq!(Vec::<i64>::try_from(Eligibility::BestOfN.pick(&r)).unwrap(), [1, 2]);
        // Uniform picks: every branch is drawn about equally often.
        let picks = Eligibility::Mean.pick(&Tensor::zeros([30000, 3], (Kind::Float, Device::Cpu)));
        let counts: Vec<i64> = Vec::try_from(picks.bincount::<Tensor>(None, 3)).unwrap();
        assert!(counts.iter().all(|&c| (c - 10000).abs() < 500), "{counts:?}");
    }

    #[test]
    fn branches_share_noise_and_mask_terminal_starts() {
        let cfg = RedmConfig::default();
        let task = Task::InvertedPendulum;
        let m = new_candidate(task, &cfg, Device::Cpu).unwrap();
        let s = Tensor::zeros([6, 4], (Kind::Float, Device::Cpu));
        let live = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 0.0, 1.0, 0.0]);
        // Zero noise: one step from upright stays near upright (IP reward 1), dead rows give 0.
        let eps = [Tensor::zeros([6, 4], (Kind::Float, Device::Cpu))];
        let ret: Vec<f32> = Vec::try_from(branch_return(&m, task, &s, &live, Behaviour::Uniform { per_state: 3, min_scale: 0.1 }, ContextWindow::new(6, 0, 1, Device::Cpu), &eps, 0.99)).unwrap();
        assert_eq!(ret, [1.0, 1.0, 1.0, 0.0, 1.0, 0.0]);
        // A huge shared draw pushes every branch past the angle limit whatever the action: all 0.
        let eps = [Tensor::full([6, 4], 50.0, (Kind::Float, Device::Cpu))];
        let ret: Vec<f32> = Vec::try_from(branch_return(&m, task, &s, &live, Behaviour::Uniform { per_state: 3, min_scale: 0.1 }, ContextWindow::new(6, 0, 1, Device::Cpu), &eps, 0.99)).unwrap();
        assert_eq!(ret, [0.0; 6]);
        // step_with_noise is the mean plus σ ε in the candidate's units.
        let a = Tensor::zeros([6, 1], (Kind::Float, Device::Cpu));
        let (mean, logvar) = m.forward(&s, &a);
        let e = Tensor::randn([6, 4], (Kind::Float, Device::Cpu));
        let want = (mean + (logvar * 0.5).exp() * &e) * m.delta_scale() + &s;
        assert!(bool::try_from(m.step_with_noise(&s, &a, &e).allclose(&want, 1e-6, 1e-6, false)).unwrap());
    }

    /// The rehearsal set is the candidates followed by one block of twins per reflection
    /// (`mirror_actions`: member i + n answers (s, a) as member i answers (s, −a);
    /// `mirror_states`: as M_s times member i at (M_s s, M_a a); both: those and their
    /// composition). With the candidates' fixed parts of configs/inverted_pendulum_symmetric.toml
    /// and configs/acrobot_field.toml (kinematic prior, semi-implicit, restoring field, free
    /// drift), which must commute with the task's mirror for the twin to be its image; a task
    /// without a mirror refuses `mirror_states` by name.
    #[test]
    fn rehearsal_set_appends_reflected_twins() {
        tch::manual_seed(0);
        let ip = RedmConfig { model_gain: vec![10.0, 100.0], model_max_std: 0.1, kinematic_prior: true, kinematic_semi_implicit: true, ..RedmConfig::default() };
        let acrobot = RedmConfig { model_gain: vec![5.0, 20.0], model_max_std: 0.1, model_free_drift: false, kinematic_prior: true, kinematic_dt_scale: vec![0.5, 2.5], kinematic_semi_implicit: true, restoring_stiffness: vec![0.2, 0.6], ..RedmConfig::default() };
        let row = |v: &[f64]| Tensor::from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>());
        for (task, cfg) in [(Task::InvertedPendulum, ip), (Task::Acrobot, acrobot)] {
            let n = 3;
            let models: Vec<GaussianEnsemble> = (0..n).map(|_| new_candidate(task, &cfg, Device::Cpu).unwrap()).collect();
            let plain = GaussianEnsemble::stack(&models.iter().collect::<Vec<_>>()).unwrap();
            let (o, d) = (task.obs_dim() as i64, task.act_dim() as i64);
            let s = Tensor::randn([5, o], (Kind::Float, Device::Cpu)) * 0.3;
            let a = Tensor::rand([5, d], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let mirror = task.mirror().unwrap();
            let actions = Mirror::negated_actions(task);
            for (actions_on, states_on, blocks) in [(false, false, vec![]), (true, false, vec![&actions]), (false, true, vec![&mirror]), (true, true, vec![&actions, &mirror, &actions.then(&mirror)])] {
                let c = RedmConfig { mirror_actions: actions_on, mirror_states: states_on, ..cfg.clone() };
                c.validate(task).unwrap();
                let set = rehearsal_set(&models, task, &c).unwrap();
                assert_eq!(set.members, n * (1 + blocks.len() as i64));
                let (here, logvar) = set.forward(&s, &a);
                let close = |x: &Tensor, y: &Tensor| bool::try_from(x.allclose(y, 1e-4, 1e-5, false)).unwrap();
                assert!(close(&here.narrow(0, 0, n), &plain.forward(&s, &a).0));
                for (b, m) in blocks.iter().enumerate() {
                    let (ms, ma) = (row(&m.obs), row(&m.act));
                    let (want, want_logvar) = plain.forward(&(&s * &ms), &(&a * &ma));
                    let block = 1 + b as i64;
                    assert!(close(&here.narrow(0, block * n, n), &(want * &ms)), "{task}, reflection {m:?}");
                    assert!(close(&logvar.narrow(0, block * n, n), &want_logvar));
                    assert!(!close(&here.narrow(0, block * n, n), &here.narrow(0, 0, n)), "{task}: the twin must differ");
                }
            }
        }
        let err = format!("{:#}", RedmConfig { mirror_states: true, ..RedmConfig::default() }.validate(Task::MountainCar).unwrap_err());
        assert!(err.contains("redm.mirror_states"), "{err}");
    }

    /// The PPO batch of a rollout holds the candidate's own log-probabilities: before any update,
    /// `dist` of the batch's observations gives them back (ratio 1), with the gain, the kinematic
    /// prior and the small noise bound of configs/inverted_pendulum_kinematic.toml.
    #[test]
    fn generation_batch_log_probs_are_the_candidates_own() {
        let task = Task::InvertedPendulum;
        let cfg = RedmConfig { model_gain: vec![50.0], model_max_std: 0.1, kinematic_prior: true, ..RedmConfig::default() };
        let m = new_candidate(task, &cfg, Device::Cpu).unwrap();
        let (n, h) = (64i64, 8i64);
        let s0 = Tensor::randn([n, 4], (Kind::Float, Device::Cpu)) * 0.05;
        let actions: Vec<Tensor> = (0..=h).map(|_| Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 6.0 - 3.0).collect();
        let r = rollout(&m, n, MemberDraw::PerTrajectory, Behaviour::Given(&actions), task, h, &s0, None);
        let vs = tnn::VarStore::new(Device::Cpu);
        let value = ppo::value_net(vs.root(), 6, &[8]);
        let reward = Tensor::zeros([h, n], (Kind::Float, Device::Cpu));
        let b = model_experience(&r, &reward, 0.0, &value, &cfg.generator);
        let (mean, log_std) = tch::no_grad(|| m.dist(&b.obs));
        let lp = ppo::log_prob(&b.actions, &mean, &log_std);
        let gap = f64::try_from((&lp - &b.log_probs).abs().max()).unwrap();
        assert!(b.obs.size()[0] > n && gap < 1e-3, "{} rows, max |log-prob gap| {gap}", b.obs.size()[0]);
    }

    /// The floored term is Eq. 4's NLL above the floor, with its gradient, and nothing (no
    /// gradient either) below it.
    #[test]
    fn likelihood_floor_cuts_the_term_and_its_gradient_below_the_pre_fit() {
        let x = Tensor::from_slice(&[1.5f32]).set_requires_grad(true);
        let nll = || (&x * &x).sum(Kind::Float);
        let grad = |loss: Tensor| f64::try_from(&Tensor::run_backward(&[loss], &[&x], false, false)[0]).unwrap();
        assert_eq!(f64::try_from(likelihood_term(nll(), None)).unwrap(), 2.25);
        assert_eq!(grad(likelihood_term(nll(), None)), 3.0);
        assert!((f64::try_from(likelihood_term(nll(), Some(2.0))).unwrap() - 0.25).abs() < 1e-6);
        assert_eq!(grad(likelihood_term(nll(), Some(2.0))), 3.0);
        assert_eq!(f64::try_from(likelihood_term(nll(), Some(3.0))).unwrap(), 0.0);
        assert_eq!(grad(likelihood_term(nll(), Some(3.0))), 0.0);
    }

    /// Algorithm 5's generation with only the likelihood term (α* = 0) on 200 transitions of a
    /// linear system: Eq. 4 as written fits the candidate far past its short pre-fit; with the
    /// floor the data NLL stays near where the pre-fit left it.
    #[test]
    fn likelihood_floor_stops_generation_fitting_past_the_pre_fit() {
        let task = Task::InvertedPendulum;
        let config = Config::shipped(task, &[]).unwrap();
        let sac = new_policy(&config, Device::Cpu).unwrap();
        let cfg = RedmConfig { e_model: 4, generation_rollouts: 16, planner_trajectories: 4, ..config.redm.clone() };
        let f = (Kind::Float, Device::Cpu);
        tch::manual_seed(3);
        let (obs, actions) = (Tensor::randn([200, 4], f) * 0.1, Tensor::rand([200, 1], f) * 6.0 - 3.0);
        let next_obs = &obs * 0.98 + actions.repeat([1, 4]) * 0.01 + Tensor::randn([200, 4], f) * 0.002;
        let zeros = Tensor::zeros([200], f);
        let data = OfflineTensors { obs, actions, next_obs, rewards: zeros.copy(), terminals: zeros.copy(), timeouts: zeros };
        let planner = |s: &Tensor| Tensor::zeros([s.size()[0], 1], (Kind::Float, s.device()));
        let drop = |likelihood_floor: bool| {
            let pretrain = DynamicsConfig { members: 1, elites: 1, max_epochs: 2, predict_reward: false, ..config.dynamics.clone() };
            let guide = OfflineGuide { data: &data, planner: &planner, alpha_star: 0.0, pretrain, nll_batch: 64, likelihood_floor, seed: 1 };
            tch::manual_seed(4);
            let (_, stats) = generate_candidate(task, &cfg, &sac, Some(&guide), Device::Cpu).unwrap();
            assert!(stats.data_nll_prefit.is_finite() && stats.data_nll.is_finite(), "{stats:?}");
            stats.data_nll_prefit - stats.data_nll
        };
        let (free, floored) = (drop(false), drop(true));
        assert!(free > 1.0 && floored < 0.2 * free, "NLL fell by {free} without the floor, {floored} with it");
    }

    /// `k` fresh candidates with mean-output gain `gain`, stacked into one rollout ensemble.
    fn candidate_set(task: Task, gain: f64, k: usize) -> GaussianEnsemble {
        let cfg = RedmConfig { model_gain: vec![gain], ..RedmConfig::default() };
        let models: Vec<GaussianEnsemble> = (0..k).map(|_| new_candidate(task, &cfg, Device::Cpu).unwrap()).collect();
        GaussianEnsemble::stack(&models.iter().collect::<Vec<_>>()).unwrap()
    }

    /// Fewer starts than candidates (MAPLE's 14 elites plus generated ones against a small
    /// rollout batch): every candidate still gets a trajectory, the starts reused in turn.
    #[test]
    fn every_candidate_is_rolled_out_even_with_fewer_starts() {
        let task = Task::InvertedPendulum;
        let set = candidate_set(task, 20.0, 5);
        let config = Config::shipped(task, &[]).unwrap();
        let sac = new_policy(&config, Device::Cpu).unwrap();
        let mut buf = ReplayBuffer::new(1000, 4, 1, Device::Cpu);
        let starts = Tensor::randn([3, 4], (Kind::Float, Device::Cpu)) * 0.01;
        let returns = add_model_rollouts(task, &sac, &mut buf, &set, MemberDraw::PerTrajectory, &starts, 2, None);
        assert_eq!(returns.task.len(), 5);
        assert!(returns.task.iter().all(|r| r.is_finite()), "{:?}", returns.task);
        assert!(buf.len() >= 5, "one trajectory per candidate, got {} transitions", buf.len());
        // One trajectory per candidate: the stored rewards sum to the trained returns, which are
        // the task's returns less the penalty on the stored (s, a).
        assert_eq!(returns.trained, returns.task);
        let mut buf = ReplayBuffer::new(1000, 4, 1, Device::Cpu);
        let penalty = Penalty { ensemble: &set, coef: 0.5, max: f64::INFINITY, clip: None };
        let returns = add_model_rollouts(task, &sac, &mut buf, &set, MemberDraw::PerTrajectory, &starts, 2, Some(&penalty));
        let (obs, act, rew, _, _) = buf.contents();
        let sum = |v: &[f64]| v.iter().sum::<f64>();
        assert!((sum(&returns.trained) - f64::try_from(rew.sum(Kind::Double)).unwrap()).abs() < 1e-4, "{:?} vs {rew:?}", returns.trained);
        let u = f64::try_from(penalty.uncertainty(&obs, &act).sum(Kind::Double)).unwrap();
        assert!(u > 0.0 && (sum(&returns.task) - 0.5 * u - sum(&returns.trained)).abs() < 1e-4, "{:?} {:?} {u}", returns.task, returns.trained);
    }

    /// Per trajectory, row b follows member b / per_model at every step; per step, every
    /// transition is one member's (noise-free) prediction, and each group of rows is stepped by
    /// both members.
    #[test]
    fn members_are_drawn_per_trajectory_or_per_step() {
        let task = Task::InvertedPendulum;
        let set = candidate_set(task, 30.0, 2);
        let (n, per, h, o) = (64i64, 32i64, 6i64, 4i64);
        let s0 = Tensor::randn([n, o], (Kind::Float, Device::Cpu)) * 0.02;
        let actions: Vec<Tensor> = (0..=h).map(|_| Tensor::rand([n, 1], (Kind::Float, Device::Cpu)) * 6.0 - 3.0).collect();
        let noise: Vec<Tensor> = (0..h).map(|_| Tensor::zeros([n, o], (Kind::Float, Device::Cpu))).collect();
        // Member k's noise-free next state from every row: [2, n, o].
        let predict = |s: &Tensor, a: &Tensor| {
            let (mean, _) = set.forward(&Tensor::stack(&[s, s], 0), &Tensor::stack(&[a, a], 0));
            task.clip_to_bounds(&(Tensor::stack(&[s, s], 0) + mean * set.delta_scale()))
        };
        let own = Tensor::arange(n, (Kind::Int64, Device::Cpu)).divide_scalar_mode(per, "floor");
        for draw in [MemberDraw::PerTrajectory, MemberDraw::PerStep] {
            let r = rollout(&set, per, draw, Behaviour::Given(&actions), task, h, &s0, Some(&noise));
            let (mut foreign, mut live) = (0i64, 0i64);
            for t in 0..h as usize {
                let p = predict(&r.obs[t], &r.act[t]);
                // [2, n]: does row b's s' equal member k's prediction?
                let hit = (&p - r.next_obs[t].unsqueeze(0)).abs().amax(&[-1i64][..], false).le(1e-5);
                let rows = r.alive[t].gt(0.5);
                assert!(bool::try_from((hit.any_dim(0, false).logical_or(&rows.logical_not())).all()).unwrap(), "{draw:?} step {t}: a transition no member predicts");
                let by_own = hit.gather(0, &own.unsqueeze(0), false).squeeze_dim(0);
                foreign += i64::try_from(by_own.logical_not().logical_and(&rows).sum(Kind::Int64)).unwrap();
                live += i64::try_from(rows.sum(Kind::Int64)).unwrap();
            }
            match draw {
                MemberDraw::PerTrajectory => assert_eq!(foreign, 0, "a trajectory left its member"),
                MemberDraw::PerStep => assert!(foreign > live / 4 && foreign < 3 * live / 4, "{foreign} of {live} transitions by the other member"),
            }
        }
    }

    /// The planner's branches, chunked and from the live rows only, are those of one batch over
    /// every row (where a terminal row's branches return 0).
    #[test]
    fn chunked_planner_branches_of_live_rows_equal_one_batch() {
        let cfg = RedmConfig { model_gain: vec![20.0], ..RedmConfig::default() };
        let task = Task::InvertedPendulum;
        let m = new_candidate(task, &cfg, Device::Cpu).unwrap();
        // 400 states x 50 branches, ~300 of them live: two chunks of live rows.
        let (rows, k) = (400, 50);
        let s = Tensor::randn([rows, 4], (Kind::Float, Device::Cpu)) * 0.05;
        let live = Tensor::rand([rows], (Kind::Float, Device::Cpu)).gt(0.25).to_kind(Kind::Float);
        let noise: Vec<Tensor> = (0..3).map(|_| Tensor::randn([rows, 4], (Kind::Float, Device::Cpu))).collect();
        let who = Behaviour::Uniform { per_state: k, min_scale: 0.1 };
        tch::manual_seed(7);
        let chunked = branch_returns(&m, task, &s, &live, k, who, None, &noise, 0.99);
        tch::manual_seed(7);
        let actions: Vec<Tensor> = noise.iter().map(|_| uniform_actions(task, rows * k, k, 0.1, Device::Cpu)).collect();
        let rep = |t: &Tensor| t.repeat_interleave_self_int(k, 0, None);
        let eps: Vec<Tensor> = noise.iter().map(rep).collect();
        let whole = branch_return(&m, task, &rep(&s), &rep(&live), Behaviour::Given(&actions), ContextWindow::new(1, 0, 1, Device::Cpu), &eps, 0.99).view([rows, k]);
        assert_eq!(chunked.size(), [rows, k]);
        assert!(bool::try_from(chunked.allclose(&whole, 1e-5, 1e-5, false)).unwrap());
        // The returns vary across the live rows' branches (the comparison is not of constants).
        let alive_rows = live.gt(0.5).nonzero().squeeze_dim(-1);
        assert!(f64::try_from(whole.index_select(0, &alive_rows).std(true)).unwrap() > 0.1);
        // No live row: every return is 0, in the same shape.
        let none = branch_returns(&m, task, &s, &live.zeros_like(), k, who, None, &noise, 0.99);
        assert_eq!(none.size(), [rows, k]);
        assert_eq!(f64::try_from(none.abs().sum(Kind::Float)).unwrap(), 0.0);
    }

    /// Two chunks and a remainder of rows give what one forward of the ensemble over all rows
    /// gives: the max over members of the norm of the std of Δs in state units.
    #[test]
    fn chunked_penalty_equals_one_batch() {
        tch::manual_seed(3);
        let dcfg = DynamicsConfig { members: 4, elites: 2, hidden: vec![16], weight_decay: vec![0.0, 0.0], ..DynamicsConfig::default() };
        let ens = GaussianEnsemble::new(3, 1, &dcfg, Device::Cpu).unwrap();
        let rows = 2 * PENALTY_CHUNK_ROWS + 5;
        let s = Tensor::randn([rows, 3], (Kind::Float, Device::Cpu)) * 3.0;
        let a = Tensor::rand([rows, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let p = Penalty { ensemble: &ens, coef: 1.0, max: f64::INFINITY, clip: None };
        let chunked = p.uncertainty(&s, &a);
        let (_, logvar) = tch::no_grad(|| ens.forward(&s, &a));
        let whole = ((logvar.narrow(-1, 0, 3) * 0.5).exp() * ens.delta_scale()).square().sum_dim_intlist(-1, false, Kind::Float).sqrt().amax(&[0i64][..], false);
        assert_eq!(chunked.size(), [rows]);
        assert!(bool::try_from(chunked.allclose(&whole, 1e-6, 1e-6, false)).unwrap());
        assert!(f64::try_from(whole.std(true)).unwrap() > 1e-3, "u varies across rows");
        assert_eq!(Penalty { max: 0.5, ..p }.uncertainty(&s, &a).max().double_value(&[]), 0.5f64.min(whole.max().double_value(&[])));
        assert_eq!(p.uncertainty(&s.narrow(0, 0, 0), &a.narrow(0, 0, 0)).size(), [0], "no rows, no penalties");
    }

    #[test]
    fn planner_ranges_are_log_spaced_per_state() {
        let task = Task::InvertedPendulum;
        let s = Tensor::zeros([4000, 4], (Kind::Float, Device::Cpu));
        let none = ContextWindow::new(1, 0, 1, Device::Cpu);
        let a = Behaviour::Uniform { per_state: 4, min_scale: 0.001 }.act(task, &s, &none, 0).view([1000, 4]).abs();
        let max: Vec<f32> = Vec::try_from(a.amax(&[0i64][..], false)).unwrap();
        // Ranges 3, 0.3, 0.03, 0.003: each column's largest |a| is just under its range.
        for (j, m) in max.iter().enumerate() {
            let range = 3.0 * 0.1f32.powi(j as i32);
            assert!(*m <= range * 1.0001 && *m > 0.9 * range, "row {j}: max |a| {m}, range {range}");
        }
        // min_scale 1: every row uses the full range (the paper's random policy).
        let full: Vec<f32> = Vec::try_from(Behaviour::Uniform { per_state: 4, min_scale: 1.0 }.act(task, &s, &none, 0).view([1000, 4]).abs().amax(&[0i64][..], false)).unwrap();
        assert!(full.iter().all(|m| *m > 2.7), "{full:?}");
    }

    #[test]
    fn windows_keep_the_last_k_transitions() {
        let mut w = ContextWindow::new(2, 3, 1, Device::Cpu);
        for i in 1..=4 {
            w.push(&Tensor::full([2, 1], i as f64, (Kind::Float, Device::Cpu)));
        }
        let v: Vec<f32> = Vec::try_from(w.window.get(0).view([-1])).unwrap();
        assert_eq!(v, [2.0, 3.0, 4.0]);
        assert!(bool::try_from(w.valid.all()).unwrap());
        let mut w = ContextWindow::new(1, 3, 1, Device::Cpu);
        w.push(&Tensor::ones([1, 1], (Kind::Float, Device::Cpu)));
        let valid: Vec<bool> = Vec::try_from(w.valid.view([-1])).unwrap();
        assert_eq!(valid, [false, false, true]);
    }
}
