//! Gaussian dynamics models. One module serves both as a single ReDM candidate model (E = 1) and
//! as a supervised ensemble (MAPLE / MOPO, E = 7 or 20), following OfflineRL-Kit
//! (`modules/dynamics_module.py`, `dynamics/ensemble_dynamics.py`):
//! inputs [s, a] standardised by a scaler saved with the weights, swish MLP of [`EnsembleLinear`]
//! layers, outputs the mean and log-variance of [Δs, r] (r only where the task asks for it), the
//! log-variance soft-clamped between learnable bounds.

use crate::nn::EnsembleLinear;
use crate::optim::{Adam, AdamConfig};
use crate::rl::ppo::GaussianPolicy;
use crate::tasks::{GradientTerm, Link, Mirror};
use anyhow::{bail, Context, Result};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::nn;
use tch::{Device, Kind, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// Ensemble members (OfflineRL-Kit: 7; MAPLE: 20; a ReDM candidate: 1).
    pub members: i64,
    /// Members kept as elites by holdout MSE (OfflineRL-Kit: 5; MAPLE: 14).
    pub elites: i64,
    /// Hidden widths (OfflineRL-Kit: 4 x 200).
    pub hidden: Vec<i64>,
    /// L2 coefficient per layer, hidden layers then output (OfflineRL-Kit's values).
    pub weight_decay: Vec<f64>,
    /// Also predict the reward (tasks whose reward is not fully known, see `Task::forward_proxy`).
    pub predict_reward: bool,
    pub lr: f64,
    pub batch_size: i64,
    /// Holdout fraction, capped at `max_holdout` samples.
    pub holdout_ratio: f64,
    pub max_holdout: i64,
    /// Stop after this many epochs without a >1% holdout improvement of any member.
    pub max_epochs_since_update: usize,
    /// Hard cap on epochs (0 = none).
    pub max_epochs: usize,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        DynamicsConfig {
            members: 7,
            elites: 5,
            hidden: vec![200, 200, 200, 200],
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            predict_reward: true,
            lr: 1e-3,
            batch_size: 256,
            holdout_ratio: 0.2,
            max_holdout: 1000,
            max_epochs_since_update: 5,
            max_epochs: 0,
        }
    }
}

/// Gaussian ensemble over Δs (and r). Owns its VarStore so it saves and loads as one file.
pub struct GaussianEnsemble {
    pub vs: nn::VarStore,
    layers: Vec<EnsembleLinear>,
    max_logvar: Tensor,
    min_logvar: Tensor,
    scaler_mu: Tensor,
    scaler_std: Tensor,
    /// Outputs are predicted in units of this scale (1 unless set, e.g. from the task's bounds).
    target_scale: Tensor,
    /// Fixed linear part of the mean Δs in state units, Δs += K s, one [o, o] per member
    /// (`set_kinematic_prior`); None: the network alone.
    prior: Option<Tensor>,
    /// Fixed rotation of (cos, sin) pairs, one [2, o, o] per member: rates R (φ = R s, the turn
    /// of each cos/sin coordinate in one step) and signed partners P, Δs += s ⊙ (cos φ − 1) +
    /// (P s) ⊙ sin φ (`set_kinematic_prior` with [`Link::Angle`]); None: no angle links.
    rotation: Option<Tensor>,
    /// Per member [E, 1, 1]: 1 where positions integrate the *next* velocity (semi-implicit Euler,
    /// φ = dt · (θ̇ + Δθ̇) with the network's Δθ̇), 0 where the current one (explicit Euler);
    /// None: explicit for every member (`set_kinematic_prior`).
    next_velocity: Option<Tensor>,
    /// Fixed restoring field, one [o, o + o²] per member: Δs += W [s, vec(s sᵀ)] in state units,
    /// −(κ/dt)·∂h/∂q on the velocity coordinates (`set_restoring_field`); None: no field.
    restoring: Option<Tensor>,
    /// The network moves the state only through the action: its mean output at a = 0 is taken
    /// off (`set_drift_free`), so the free motion is the fixed parts' alone.
    drift_free: bool,
    elite_mask: Tensor,
    pub obs_dim: i64,
    pub act_dim: i64,
    pub members: i64,
    pub predict_reward: bool,
    weight_decay: Vec<f64>,
}

/// What `fit` measured.
#[derive(Clone, Debug, Serialize)]
pub struct FitReport {
    pub epochs: usize,
    pub train_samples: i64,
    pub holdout_samples: i64,
    /// Per member: holdout MSE of the mean on raw targets (OfflineRL-Kit's elite criterion).
    pub holdout_mse: Vec<f64>,
    /// Elite members' holdout MSE of Δs standardised by the data's Δs std.
    pub holdout_mse_standardised: f64,
    /// Elite members' holdout Gaussian NLL per dimension.
    pub holdout_nll: f64,
    pub elites: Vec<i64>,
    /// The `dynamics_epoch` records, one per epoch, as they were logged.
    pub epoch_records: Vec<serde_json::Map<String, serde_json::Value>>,
}

impl FitReport {
    /// Training loss per epoch (mean over batches).
    pub fn train_loss(&self) -> Vec<f64> {
        self.epoch_records.iter().filter_map(|r| r["train_loss"].as_f64()).collect()
    }
}

impl GaussianEnsemble {
    pub fn new(obs_dim: i64, act_dim: i64, cfg: &DynamicsConfig, device: Device) -> Result<GaussianEnsemble> {
        if cfg.weight_decay.len() != cfg.hidden.len() + 1 {
            bail!(
                "dynamics.weight_decay has {} entries, expected one per layer ({} hidden + output)",
                cfg.weight_decay.len(),
                cfg.hidden.len()
            );
        }
        if cfg.elites < 1 || cfg.elites > cfg.members {
            bail!("dynamics.elites = {} must be between 1 and dynamics.members = {}", cfg.elites, cfg.members);
        }
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let out = obs_dim + cfg.predict_reward as i64;
        let mut dims = vec![obs_dim + act_dim];
        dims.extend(&cfg.hidden);
        let mut layers: Vec<EnsembleLinear> = (0..cfg.hidden.len())
            .map(|i| EnsembleLinear::new(&root / "backbones" / i, cfg.members, dims[i], dims[i + 1]))
            .collect();
        layers.push(EnsembleLinear::new(&root / "output_layer", cfg.members, dims[cfg.hidden.len()], 2 * out));
        let max_logvar = root.var("max_logvar", &[1, out], nn::Init::Const(0.5));
        let min_logvar = root.var("min_logvar", &[1, out], nn::Init::Const(-10.0));
        let scaler_mu = (&root / "scaler").zeros_no_train("mu", &[obs_dim + act_dim]);
        let scaler_std = (&root / "scaler").ones_no_train("std", &[obs_dim + act_dim]);
        let target_scale = root.ones_no_train("target_scale", &[out]);
        let elite_mask = root.ones_no_train("elite_mask", &[cfg.members]);
        Ok(GaussianEnsemble {
            vs,
            layers,
            max_logvar,
            min_logvar,
            scaler_mu,
            scaler_std,
            target_scale,
            prior: None,
            rotation: None,
            next_velocity: None,
            restoring: None,
            drift_free: false,
            elite_mask,
            obs_dim,
            act_dim,
            members: cfg.members,
            predict_reward: cfg.predict_reward,
            weight_decay: cfg.weight_decay.clone(),
        })
    }

    /// Stacks models into one ensemble whose members are all of theirs, for batched rollouts
    /// across candidates: member-specific scalers, scales and log-variance bounds become
    /// `[E, 1, ·]` tensors. The stack is a copy (no gradients flow back).
    pub fn stack(models: &[&GaussianEnsemble]) -> Result<GaussianEnsemble> {
        let Some(first) = models.first() else { bail!("cannot stack zero dynamics models") };
        if models.iter().any(|m| m.obs_dim != first.obs_dim || m.act_dim != first.act_dim || m.predict_reward != first.predict_reward || m.layers.len() != first.layers.len()) {
            bail!("cannot stack dynamics models of different shapes");
        }
        if models.iter().any(|m| m.drift_free != first.drift_free) {
            bail!("cannot stack drift-free dynamics models with others");
        }
        let vs = nn::VarStore::new(first.vs.device());
        let root = vs.root();
        let members: i64 = models.iter().map(|m| m.members).sum();
        // Per-member copies of a per-model tensor: [E_m, 1, d] for each model, concatenated (a
        // stacked or selected model already holds one row per member).
        let per_member = |f: &dyn Fn(&GaussianEnsemble) -> Tensor| {
            let parts: Vec<Tensor> = models.iter().map(|m| { let t = f(m); if t.dim() == 3 { t } else { t.reshape([1, 1, -1]).expand([m.members, 1, -1], false) } }).collect();
            Tensor::cat(&parts, 0).detach().copy()
        };
        let cat = |f: &dyn Fn(&GaussianEnsemble) -> Tensor| Tensor::cat(&models.iter().map(|m| f(m)).collect::<Vec<_>>(), 0).detach().copy();
        let n = first.layers.len();
        let layers = (0..n)
            .map(|i| {
                let p = if i + 1 == n { &root / "output_layer" } else { &root / "backbones" / i };
                EnsembleLinear { weight: p.var_copy("weight", &cat(&|m| m.layers[i].weight.shallow_clone())), bias: p.var_copy("bias", &cat(&|m| m.layers[i].bias.shallow_clone())) }
            })
            .collect();
        let var = |name: &str, t: Tensor| root.var_copy(name, &t);
        Ok(GaussianEnsemble {
            layers,
            max_logvar: var("max_logvar", per_member(&|m| m.max_logvar.shallow_clone())),
            min_logvar: var("min_logvar", per_member(&|m| m.min_logvar.shallow_clone())),
            scaler_mu: var("scaler_mu", per_member(&|m| m.scaler_mu.shallow_clone())),
            scaler_std: var("scaler_std", per_member(&|m| m.scaler_std.shallow_clone())),
            target_scale: var("target_scale", per_member(&|m| m.target_scale.shallow_clone())),
            prior: models.iter().any(|m| m.prior.is_some()).then(|| {
                let o = first.obs_dim;
                var("kinematic_prior", cat(&|m| m.prior.as_ref().map_or_else(|| Tensor::zeros([m.members, o, o], (Kind::Float, m.vs.device())), |k| k.shallow_clone())))
            }),
            rotation: models.iter().any(|m| m.rotation.is_some()).then(|| {
                let o = first.obs_dim;
                var("kinematic_rotation", cat(&|m| m.rotation.as_ref().map_or_else(|| Tensor::zeros([m.members, 2, o, o], (Kind::Float, m.vs.device())), |k| k.shallow_clone())))
            }),
            next_velocity: models.iter().any(|m| m.next_velocity.is_some()).then(|| {
                var("kinematic_next_velocity", cat(&|m| m.next_velocity.as_ref().map_or_else(|| Tensor::zeros([m.members, 1, 1], (Kind::Float, m.vs.device())), |k| k.shallow_clone())))
            }),
            restoring: models.iter().any(|m| m.restoring.is_some()).then(|| {
                let o = first.obs_dim;
                var("restoring_field", cat(&|m| m.restoring.as_ref().map_or_else(|| Tensor::zeros([m.members, o, o + o * o], (Kind::Float, m.vs.device())), |k| k.shallow_clone())))
            }),
            drift_free: first.drift_free,
            elite_mask: var("elite_mask", Tensor::ones([members], (Kind::Float, first.vs.device()))),
            obs_dim: first.obs_dim,
            act_dim: first.act_dim,
            members,
            predict_reward: first.predict_reward,
            weight_decay: first.weight_decay.clone(),
            vs,
        })
    }

    /// Sets the input standardisation (mean, std over [s, a]).
    pub fn set_scaler(&mut self, mu: &Tensor, std: &Tensor) {
        tch::no_grad(|| {
            let _ = self.scaler_mu.copy_(mu);
            let _ = self.scaler_std.copy_(std);
        });
    }

    /// The input standardisation (mean, std over [s, a]).
    pub fn scaler(&self) -> (Tensor, Tensor) {
        (self.scaler_mu.shallow_clone(), self.scaler_std.shallow_clone())
    }

    /// Sets the unit in which outputs are predicted ([Δs] or [Δs, r]).
    pub fn set_target_scale(&mut self, scale: &Tensor) {
        tch::no_grad(|| {
            let _ = self.target_scale.copy_(scale);
        });
    }

    /// An independent copy holding only the members `idx` (e.g. the elites as a candidate set).
    pub fn select(&self, idx: &[i64]) -> Result<GaussianEnsemble> {
        if idx.is_empty() || idx.iter().any(|&i| i < 0 || i >= self.members) {
            bail!("members {idx:?} out of range for an ensemble of {}", self.members);
        }
        // Stacking a single ensemble makes every per-member tensor [E, 1, d].
        let full = GaussianEnsemble::stack(&[self])?;
        let i = Tensor::from_slice(idx).to_device(self.vs.device());
        tch::no_grad(|| -> Result<GaussianEnsemble> {
            let pick = |t: &Tensor| t.index_select(0, &i);
            let vs = nn::VarStore::new(self.vs.device());
            let root = vs.root();
            let n = full.layers.len();
            let layers = full
                .layers
                .iter()
                .enumerate()
                .map(|(k, l)| {
                    let p = if k + 1 == n { &root / "output_layer" } else { &root / "backbones" / k };
                    EnsembleLinear { weight: p.var_copy("weight", &pick(&l.weight)), bias: p.var_copy("bias", &pick(&l.bias)) }
                })
                .collect();
            let var = |name: &str, t: &Tensor| root.var_copy(name, &pick(t));
            Ok(GaussianEnsemble {
                layers,
                max_logvar: var("max_logvar", &full.max_logvar),
                min_logvar: var("min_logvar", &full.min_logvar),
                scaler_mu: var("scaler_mu", &full.scaler_mu),
                scaler_std: var("scaler_std", &full.scaler_std),
                target_scale: var("target_scale", &full.target_scale),
                prior: full.prior.as_ref().map(|k| var("kinematic_prior", k)),
                rotation: full.rotation.as_ref().map(|k| var("kinematic_rotation", k)),
                next_velocity: full.next_velocity.as_ref().map(|k| var("kinematic_next_velocity", k)),
                restoring: full.restoring.as_ref().map(|k| var("restoring_field", k)),
                drift_free: self.drift_free,
                elite_mask: root.var_copy("elite_mask", &Tensor::ones([idx.len() as i64], (Kind::Float, self.vs.device()))),
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
                members: idx.len() as i64,
                predict_reward: self.predict_reward,
                weight_decay: self.weight_decay.clone(),
                vs,
            })
        })
    }

    /// Sets the (learnable) upper bound of the output std, in output units, for every member.
    pub fn set_max_std(&mut self, std: f64) {
        tch::no_grad(|| {
            let _ = self.max_logvar.fill_(2.0 * std.ln());
        });
    }

    /// Multiplies the weights of the mean outputs by `gain` (a prior on how strongly a fresh model
    /// responds to its inputs; biases start at zero, so the model's output at the scaler's centre
    /// is unchanged).
    pub fn scale_mean_output(&mut self, gain: f64) {
        let out = self.obs_dim + self.predict_reward as i64;
        let w = &self.layers[self.layers.len() - 1].weight;
        tch::no_grad(|| {
            let _ = w.narrow(-1, 0, out).g_mul_scalar_(gain);
        });
    }

    /// A copy in which every member is reflected by `m`, T'(s'|s, a) = M_s T(M_s s' | M_s s, M_a a)
    /// (the mean Δs in M_s ⊙ Δs, the variance kept): the input rows of the first layer and the
    /// input scaler's mean take the signs of (M_s, M_a), the mean Δs columns of the output layer
    /// those of M_s. The fixed parts (kinematic prior, restoring field) are kept: they commute
    /// with a mirror of the task they come from (tested for both tasks that have one).
    /// [`Mirror::negated_actions`] gives T(s, −a).
    pub fn reflected(&self, m: &Mirror) -> Result<GaussianEnsemble> {
        let (o, a) = (self.obs_dim as usize, self.act_dim as usize);
        if m.obs.len() != o || m.act.len() != a {
            bail!("a mirror of {} observation and {} action signs cannot reflect a model of dims {o} and {a}", m.obs.len(), m.act.len());
        }
        let mut twin = self.select(&(0..self.members).collect::<Vec<_>>())?;
        let device = self.vs.device();
        let signs = |v: Vec<f64>| Tensor::from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>()).to_device(device);
        let input = signs(m.obs.iter().chain(&m.act).copied().collect());
        // [Δs | r] mean columns then the same for the log-variance: only the mean Δs turns.
        let out = o + self.predict_reward as usize;
        let output = signs(m.obs.iter().copied().chain(std::iter::repeat(1.0).take(out + out - o)).collect());
        let last = twin.layers.len() - 1;
        tch::no_grad(|| {
            let _ = twin.layers[0].weight.g_mul_(&input.view([1, -1, 1]));
            let _ = twin.scaler_mu.g_mul_(&input);
            let _ = twin.layers[last].weight.g_mul_(&output);
            let _ = twin.layers[last].bias.g_mul_(&output);
        });
        Ok(twin)
    }

    /// Adds the fixed kinematic part of each [`Link`] ([`crate::tasks::Task::kinematics`]) to
    /// every member's mean Δs, before the network's own output: Δpos += dt · vel for a position,
    /// and for an angle observed as (cos θ, sin θ) the turn by φ = dt · θ̇,
    /// Δcos = cos θ (cos φ − 1) − sin θ sin φ, Δsin = sin θ (cos φ − 1) + cos θ sin φ. A fresh
    /// candidate thus moves its positions as its velocities say, as any physical system does.
    /// `next_velocity`: vel is the velocity after the step, vel + the network's Δvel
    /// (semi-implicit Euler, as MuJoCo and gymnasium's MountainCar integrate; it keeps an
    /// oscillation's energy bounded where explicit Euler adds to it every step); otherwise the
    /// current one (explicit Euler). Not trainable, saved with the model.
    pub fn set_kinematic_prior(&mut self, links: &[Link], next_velocity: bool) {
        let o = self.obs_dim as usize;
        let (mut k, mut rate, mut partner) = (vec![0f32; o * o], vec![0f32; o * o], vec![0f32; o * o]);
        for &link in links {
            match link {
                Link::Linear { pos, vel, dt } => k[pos * o + vel] = dt as f32,
                Link::Angle { cos, sin, vel, dt } => {
                    rate[cos * o + vel] = dt as f32;
                    rate[sin * o + vel] = dt as f32;
                    partner[cos * o + sin] = -1.0;
                    partner[sin * o + cos] = 1.0;
                }
            }
        }
        let (e, od) = (self.members, self.obs_dim);
        let per_member = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).view(shape).unsqueeze(0).expand([&[e][..], shape].concat(), false);
        let root = self.vs.root();
        let var = self.prior.get_or_insert_with(|| root.zeros_no_train("kinematic_prior", &[e, od, od]));
        tch::no_grad(|| {
            let _ = var.copy_(&per_member(&k, &[od, od]));
        });
        if links.iter().any(|l| matches!(l, Link::Angle { .. })) {
            let var = self.rotation.get_or_insert_with(|| root.zeros_no_train("kinematic_rotation", &[e, 2, od, od]));
            let both: Vec<f32> = rate.iter().chain(&partner).copied().collect();
            tch::no_grad(|| {
                let _ = var.copy_(&per_member(&both, &[2, od, od]));
            });
        }
        if next_velocity || self.next_velocity.is_some() {
            let var = self.next_velocity.get_or_insert_with(|| root.zeros_no_train("kinematic_next_velocity", &[e, 1, 1]));
            tch::no_grad(|| {
                let _ = var.fill_(if next_velocity { 1.0 } else { 0.0 });
            });
        }
    }

    /// Adds a restoring field to every member's mean Δs, as gravity pulls a pendulum's tip down:
    /// Δvel = −(κ / dt) · ∂h/∂q(s) for each velocity coordinate of `gradient`
    /// ([`crate::tasks::Task::height_gradient`]), dt that velocity's step in `links` (the kinematic
    /// prior's), κ = G·dt² the stiffness per step. It is added before the kinematic prior, so with
    /// `next_velocity` the positions integrate it as well. Not trainable, saved with the model.
    pub fn set_restoring_field(&mut self, gradient: &[GradientTerm], links: &[Link], stiffness: f64) -> Result<()> {
        let o = self.obs_dim as usize;
        let width = o + o * o;
        let mut w = vec![0f32; o * width];
        for t in gradient {
            let Some((_, dt)) = links.iter().map(|l| l.velocity()).find(|&(v, _)| v == t.vel) else {
                bail!("the restoring field acts on velocity {} but no kinematic link integrates it", t.vel);
            };
            let col = t.b.map_or(t.a, |b| o + t.a * o + b);
            w[t.vel * width + col] -= (stiffness / dt) as f32;
        }
        let (e, od, wd) = (self.members, self.obs_dim, width as i64);
        let root = self.vs.root();
        let var = self.restoring.get_or_insert_with(|| root.zeros_no_train("restoring_field", &[e, od, wd]));
        tch::no_grad(|| {
            let _ = var.copy_(&Tensor::from_slice(&w).view([od, wd]).unsqueeze(0).expand([e, od, wd], false));
        });
        Ok(())
    }

    /// See the `drift_free` field: with it, T(s, 0) moves the state by the fixed parts only.
    pub fn set_drift_free(&mut self, on: bool) {
        self.drift_free = on;
    }

    /// Scale of the Δs outputs.
    pub fn delta_scale(&self) -> Tensor {
        self.target_scale.narrow(-1, 0, self.obs_dim)
    }

    /// Mean and log-variance of [Δs, r] in units of `target_scale`: `obs` [B, o] or [E, B, o],
    /// `act` likewise; out [E, B, out].
    pub fn forward(&self, obs: &Tensor, act: &Tensor) -> (Tensor, Tensor) {
        let h = self.network(obs, act);
        let out = h.size()[h.dim() - 1] / 2;
        let mut mean = h.narrow(-1, 0, out);
        if self.drift_free {
            mean = mean - self.network(obs, &act.zeros_like()).narrow(-1, 0, out);
        }
        if let Some(f) = &self.restoring {
            let features = Tensor::cat(&[obs.shallow_clone(), (obs.unsqueeze(-1) * obs.unsqueeze(-2)).flatten(-2, -1)], -1);
            mean = self.add_to_delta(&mean, &(features.matmul(&f.transpose(1, 2)) / self.delta_scale()));
        }
        // `set_kinematic_prior` always sets the linear part, so a rotation never comes without it.
        if let Some(k) = &self.prior {
            let o = self.obs_dim;
            // The state whose velocities the positions integrate: K and R read velocity columns only.
            let vel_from = match &self.next_velocity {
                Some(c) => obs + mean.narrow(-1, 0, o) * self.delta_scale() * c,
                None => obs.shallow_clone(),
            };
            // [B, o] or [E, B, o] @ [E, o, o]ᵀ -> [E, B, o], in state units.
            let mut fixed = vel_from.matmul(&k.transpose(1, 2));
            if let Some(r) = &self.rotation {
                let phi = vel_from.matmul(&r.select(1, 0).transpose(1, 2));
                fixed = fixed + obs * (phi.cos() - 1.0) + obs.matmul(&r.select(1, 1).transpose(1, 2)) * phi.sin();
            }
            mean = self.add_to_delta(&mean, &(fixed / self.delta_scale()));
        }
        let logvar = h.narrow(-1, out, out);
        // Soft clamp (PETS / OfflineRL-Kit): differentiable bounds that are learned.
        let logvar = &self.max_logvar - (&self.max_logvar - logvar).softplus();
        let logvar = &self.min_logvar + (logvar - &self.min_logvar).softplus();
        (mean, logvar)
    }

    /// `mean` [.., Δs | r] with `delta` [.., Δs] added to its Δs columns.
    fn add_to_delta(&self, mean: &Tensor, delta: &Tensor) -> Tensor {
        if self.predict_reward {
            let o = self.obs_dim;
            Tensor::cat(&[&(mean.narrow(-1, 0, o) + delta), &mean.narrow(-1, o, 1)], -1)
        } else {
            mean + delta
        }
    }

    /// The MLP on standardised [s, a]: [mean | logvar] before the fixed parts and the clamp.
    fn network(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let mut h = (Tensor::cat(&[obs, act], -1) - &self.scaler_mu) / &self.scaler_std;
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i + 1 < n {
                h = h.silu();
            }
        }
        h
    }

    /// Samples s' (and r when predicted) from every member: returns ([E, B, o], Option<[E, B]>).
    pub fn sample(&self, obs: &Tensor, act: &Tensor, deterministic: bool) -> (Tensor, Option<Tensor>) {
        let (mean, logvar) = self.forward(obs, act);
        let y = if deterministic { mean } else { &mean + (logvar * 0.5).exp() * mean.randn_like() };
        let y = y * &self.target_scale;
        let next = y.narrow(-1, 0, self.obs_dim) + obs;
        let reward = self.predict_reward.then(|| y.select(-1, self.obs_dim));
        (next, reward)
    }

    /// s' = s + (μ + σ ε) · scale for given standard-normal draws `noise` (same shape as the Δs
    /// part of the output), so that several rollouts can share one noise sequence: [E, B, o].
    pub fn step_with_noise(&self, obs: &Tensor, act: &Tensor, noise: &Tensor) -> Tensor {
        let (mean, logvar) = self.forward(obs, act);
        let o = self.obs_dim;
        let y = mean.narrow(-1, 0, o) + (logvar.narrow(-1, 0, o) * 0.5).exp() * noise;
        y * self.delta_scale() + obs
    }

    /// Indices of the elite members.
    pub fn elites(&self) -> Vec<i64> {
        let mask: Vec<f32> = Vec::try_from(&self.elite_mask).unwrap_or_default();
        mask.iter().enumerate().filter(|(_, &m)| m > 0.5).map(|(i, _)| i as i64).collect()
    }

    /// OfflineRL-Kit's training loss on [E, B, ·] batches:
    /// Σ_e mean((μ - y)² e^{-logvar}) + Σ_e mean(logvar) + 0.01 Σ max_logvar - 0.01 Σ min_logvar + L2.
    pub fn nll_loss(&self, obs: &Tensor, act: &Tensor, target: &Tensor) -> Tensor {
        let (mean, logvar) = self.forward(obs, act);
        let inv_var = (-&logvar).exp();
        let mse_inv = ((&mean - target).square() * inv_var).mean_dim([1, 2].as_slice(), false, Kind::Float);
        let var_loss = logvar.mean_dim([1, 2].as_slice(), false, Kind::Float);
        let mut loss = mse_inv.sum(Kind::Float) + var_loss.sum(Kind::Float);
        loss = loss + self.max_logvar.sum(Kind::Float) * 0.01 - self.min_logvar.sum(Kind::Float) * 0.01;
        for (l, wd) in self.layers.iter().zip(&self.weight_decay) {
            loss = loss + l.weight.square().sum(Kind::Float) * (0.5 * wd);
        }
        loss
    }

    /// Sets the input scaler from data (std floored at 1e-12 → 1, as OfflineRL-Kit).
    fn fit_scaler(&mut self, inputs: &Tensor) {
        let (mu, std) = crate::nn::mean_std(inputs, 1e-12);
        self.set_scaler(&mu, &std);
    }

    /// Supervised fit on (s, a, s', r): holdout split, a bootstrap resample per member, early stopping on
    /// >1% holdout improvements, per-member best snapshots restored at the end, elites by holdout MSE.
    /// `log`: where each epoch's losses go as they happen (stream `dynamics_epoch`), so that a long
    /// fit on a large dataset shows its progress in the metrics too.
    pub fn fit(&mut self, obs: &Tensor, act: &Tensor, next_obs: &Tensor, reward: Option<&Tensor>, cfg: &DynamicsConfig, rng: &mut StdRng, mut log: Option<&mut crate::run::MetricsWriter>) -> Result<FitReport> {
        let n = obs.size()[0];
        let delta = next_obs - obs;
        let target = match (self.predict_reward, reward) {
            (true, Some(r)) => Tensor::cat(&[&delta, &r.view([-1, 1])], -1),
            (true, None) => bail!("this dynamics model predicts rewards but no rewards were given"),
            (false, _) => delta.shallow_clone(),
        } / &self.target_scale;
        let holdout = ((n as f64 * cfg.holdout_ratio) as i64).min(cfg.max_holdout);
        if n - holdout < 2 || holdout < 1 {
            bail!("dynamics fit needs at least a few transitions, got {n}");
        }
        let mut perm: Vec<i64> = (0..n).collect();
        perm.shuffle(rng);
        let device = obs.device();
        let perm = Tensor::from_slice(&perm).to_device(device);
        let (tr, ho) = (perm.narrow(0, holdout, n - holdout), perm.narrow(0, 0, holdout));
        let (tr_obs, tr_act, tr_y) = (obs.index_select(0, &tr), act.index_select(0, &tr), target.index_select(0, &tr));
        let (ho_obs, ho_act, ho_y) = (obs.index_select(0, &ho), act.index_select(0, &ho), target.index_select(0, &ho));
        self.fit_scaler(&Tensor::cat(&[&tr_obs, &tr_act], -1));
        let delta_std = (delta.std_dim(0, false, false) / self.delta_scale()).clamp_min(1e-6);

        let mut opt = Adam::for_stores(&[&self.vs], AdamConfig::lr(cfg.lr)).context("building Adam")?;
        let n_train = n - holdout;
        let e = self.members;
        let bootstrap = Tensor::randint(n_train, [e, n_train], (Kind::Int64, device));
        let mut best = vec![1e10; e as usize];
        let mut snapshot = self.snapshot();
        let (mut since_update, mut epochs, mut epoch_records) = (0, 0, Vec::new());
        let bar = crate::run::progress(cfg.max_epochs.max(1) as u64, "dynamics");
        let started = std::time::Instant::now();
        loop {
            // Each member trains on its own bootstrap resample, reshuffled every epoch.
            let shuffle = Tensor::stack(&(0..e).map(|_| Tensor::randperm(n_train, (Kind::Int64, device))).collect::<Vec<_>>(), 0);
            let order = bootstrap.gather(1, &shuffle, false);
            let (mut sum, mut batches) = (0.0, 0);
            for start in (0..n_train).step_by(cfg.batch_size as usize) {
                let len = cfg.batch_size.min(n_train - start);
                let idx = order.narrow(1, start, len).reshape([-1]);
                let shape = |t: &Tensor| t.index_select(0, &idx).view([e, len, -1]);
                let loss = self.nll_loss(&shape(&tr_obs), &shape(&tr_act), &shape(&tr_y));
                opt.backward_step(&loss);
                sum += f64::try_from(&loss)?;
                batches += 1;
            }
            epochs += 1;
            let new = self.holdout_mse(&ho_obs, &ho_act, &ho_y);
            let improved: Vec<usize> = (0..e as usize).filter(|&i| (best[i] - new[i]) / best[i] > 0.01).collect();
            for &i in &improved {
                best[i] = new[i];
                for (s, (_, v)) in snapshot.iter_mut().zip(self.member_vars()) {
                    tch::no_grad(|| s.get(i as i64).copy_(&v.get(i as i64)));
                }
            }
            since_update = if improved.is_empty() { since_update + 1 } else { 0 };
            let holdout_mse = crate::bench::median(&new);
            bar.inc(1);
            bar.set_message(format!("train loss {:.4} holdout mse {holdout_mse:.5}", sum / batches as f64));
            let rec = crate::record! {"epoch" => epochs, "train_loss" => sum / batches as f64, "holdout_mse_median" => holdout_mse, "members_improved" => improved.len(), "epochs_since_update" => since_update, "wall_s" => started.elapsed().as_secs_f64()};
            if let Some(w) = log.as_deref_mut() {
                w.log("dynamics_epoch", &rec)?;
            }
            epoch_records.push(rec);
            if since_update >= cfg.max_epochs_since_update || (cfg.max_epochs > 0 && epochs >= cfg.max_epochs) {
                break;
            }
        }
        bar.finish_and_clear();
        for (s, (_, mut v)) in snapshot.iter().zip(self.member_vars()) {
            tch::no_grad(|| v.copy_(s));
        }
        let mut ranked: Vec<usize> = (0..e as usize).collect();
        ranked.sort_by(|&a, &b| best[a].total_cmp(&best[b]));
        let elites: Vec<i64> = ranked[..cfg.elites as usize].iter().map(|&i| i as i64).collect();
        tch::no_grad(|| {
            let _ = self.elite_mask.fill_(0.0);
            for &i in &elites {
                let _ = self.elite_mask.get(i).fill_(1.0);
            }
        });
        let (mse_std, nll) = tch::no_grad(|| {
            let (mean, logvar) = self.forward(&ho_obs, &ho_act);
            let el = Tensor::from_slice(&elites).to_device(device);
            let (mean, logvar) = (mean.index_select(0, &el), logvar.index_select(0, &el));
            let o = self.obs_dim;
            let z = (mean.narrow(-1, 0, o) - ho_y.narrow(-1, 0, o)) / &delta_std;
            let nll = (&logvar + (&mean - &ho_y).square() * (-&logvar).exp() + (2.0 * std::f64::consts::PI).ln()) * 0.5;
            (f64::try_from(z.square().mean(Kind::Float)), f64::try_from(nll.mean(Kind::Float)))
        });
        Ok(FitReport {
            epochs,
            train_samples: n_train,
            holdout_samples: holdout,
            holdout_mse: best,
            holdout_mse_standardised: mse_std?,
            holdout_nll: nll?,
            elites,
            epoch_records,
        })
    }

    /// Per-member holdout MSE of the mean on raw targets.
    fn holdout_mse(&self, obs: &Tensor, act: &Tensor, target: &Tensor) -> Vec<f64> {
        tch::no_grad(|| {
            let (mean, _) = self.forward(obs, act);
            let mse = (mean - target).square().mean_dim([1, 2].as_slice(), false, Kind::Float);
            Vec::<f64>::try_from(mse.to_kind(Kind::Double)).unwrap_or_default()
        })
    }

    /// The per-member (leading dim E) layer weights and biases.
    fn member_vars(&self) -> Vec<(String, Tensor)> {
        self.layers.iter().flat_map(|l| [("w".to_string(), l.weight.shallow_clone()), ("b".to_string(), l.bias.shallow_clone())]).collect()
    }

    fn snapshot(&self) -> Vec<Tensor> {
        self.member_vars().iter().map(|(_, v)| v.detach().copy()).collect()
    }

    /// Saves weights, log-variance bounds, scaler and elites as safetensors, atomically (temp
    /// file, fsync, rename), so a kill leaves the previous file or none.
    pub fn save(&self, path: &Path) -> Result<()> {
        // tch picks the format by extension: the temp file must end in .safetensors too.
        crate::checkpoint::replace_atomically(path, &path.with_extension("tmp.safetensors"), |tmp| {
            self.vs.save(tmp).with_context(|| format!("saving dynamics model to {}", tmp.display()))
        })
    }

    /// Loads what `save` wrote into a model built with the same config.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.vs.load(path).with_context(|| format!("loading dynamics model from {} (is it a redm dynamics checkpoint of the same shape?)", path.display()))
    }
}

/// A candidate model as a PPO agent (paper Algorithm 2): observation [s, a], action Δs, Gaussian
/// with the model's mean and std = exp(logvar / 2). Uses member 0 (a candidate has E = 1).
impl GaussianPolicy for GaussianEnsemble {
    fn dist(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let s = obs.narrow(-1, 0, self.obs_dim);
        let a = obs.narrow(-1, self.obs_dim, self.act_dim);
        let (mean, logvar) = self.forward(&s, &a);
        let (mean, logvar) = (mean.select(0, 0), logvar.select(0, 0));
        (mean.narrow(-1, 0, self.obs_dim), logvar.narrow(-1, 0, self.obs_dim) * 0.5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::ppo::{self, PpoBatch, PpoConfig};
    use tch::nn::Module;
    use rand::SeedableRng;

    #[test]
    fn selected_members_predict_like_the_originals() {
        let mut m = GaussianEnsemble::new(3, 1, &small_cfg(), Device::Cpu).unwrap();
        m.set_scaler(&Tensor::from_slice(&[0.5f32, -1.0, 2.0, 0.0]), &Tensor::from_slice(&[2.0f32, 1.0, 0.5, 3.0]));
        let (s, a) = (Tensor::randn([5, 3], (Kind::Float, Device::Cpu)), Tensor::randn([5, 1], (Kind::Float, Device::Cpu)));
        let (mean, logvar) = m.forward(&s, &a);
        let sub = m.select(&[2, 0]).unwrap();
        assert_eq!(sub.members, 2);
        let (m2, l2) = sub.forward(&s, &a);
        let want = Tensor::from_slice(&[2i64, 0]);
        assert!(bool::try_from(m2.allclose(&mean.index_select(0, &want), 1e-6, 1e-6, false)).unwrap());
        assert!(bool::try_from(l2.allclose(&logvar.index_select(0, &want), 1e-6, 1e-6, false)).unwrap());
        assert!(m.select(&[3]).is_err());
        // A selection stacks with other models like any model.
        let st = GaussianEnsemble::stack(&[&sub, &m]).unwrap();
        let (m3, _) = st.forward(&s, &a);
        assert!(bool::try_from(m3.narrow(0, 0, 2).allclose(&m2, 1e-6, 1e-6, false)).unwrap());
        assert!(bool::try_from(m3.narrow(0, 2, 3).allclose(&mean, 1e-6, 1e-6, false)).unwrap());
    }

    /// The kinematic prior adds exactly dt · velocity to the position's mean Δs (in state units,
    /// whatever the output unit), leaves the other outputs alone, and survives stacking,
    /// selecting and save/load.
    #[test]
    fn kinematic_prior_integrates_positions_from_velocities() {
        let cfg = small_cfg();
        let mut m = GaussianEnsemble::new(3, 1, &cfg, Device::Cpu).unwrap();
        m.set_target_scale(&Tensor::from_slice(&[0.5f32, 2.0, 4.0, 1.0]));
        let (s, a) = (Tensor::randn([6, 3], (Kind::Float, Device::Cpu)), Tensor::randn([6, 1], (Kind::Float, Device::Cpu)));
        let (plain, plain_lv) = m.forward(&s, &a);
        let (d, d2) = (0.04, 0.5);
        m.set_kinematic_prior(&[Link::Linear { pos: 0, vel: 2, dt: d }, Link::Linear { pos: 1, vel: 2, dt: d2 }], false);
        let (with, with_lv) = m.forward(&s, &a);
        // Output units: Δs / scale, so the fixed part is dt · v / scale per position.
        let v = s.select(-1, 2);
        let want0 = plain.select(-1, 0) + &v * (d / 0.5);
        let want1 = plain.select(-1, 1) + &v * (d2 / 2.0);
        assert!(bool::try_from(with.select(-1, 0).allclose(&want0, 1e-5, 1e-5, false)).unwrap());
        assert!(bool::try_from(with.select(-1, 1).allclose(&want1, 1e-5, 1e-5, false)).unwrap());
        assert!(bool::try_from(with.narrow(-1, 2, 2).allclose(&plain.narrow(-1, 2, 2), 0.0, 0.0, false)).unwrap());
        assert!(bool::try_from(with_lv.allclose(&plain_lv, 0.0, 0.0, false)).unwrap());
        // Deterministic s' in state units: Δx = dt · v on top of the network's Δx.
        let (next, _) = m.sample(&s, &a, true);
        let net_dx = plain.select(-1, 0) * 0.5;
        assert!(bool::try_from((next.select(-1, 0) - s.select(-1, 0)).allclose(&(net_dx + &v * d), 1e-5, 1e-5, false)).unwrap());
        // Stacked with a plain model, each keeps its own prior; a selection keeps it too.
        let other = GaussianEnsemble::new(3, 1, &cfg, Device::Cpu).unwrap();
        let st = GaussianEnsemble::stack(&[&m, &other]).unwrap();
        let (sm, _) = st.forward(&s, &a);
        assert!(bool::try_from(sm.narrow(0, 0, 3).allclose(&with, 1e-5, 1e-5, false)).unwrap());
        assert!(bool::try_from(sm.narrow(0, 3, 3).allclose(&other.forward(&s, &a).0, 1e-5, 1e-5, false)).unwrap());
        let sel = m.select(&[1]).unwrap();
        assert!(bool::try_from(sel.forward(&s, &a).0.allclose(&with.narrow(0, 1, 1), 1e-5, 1e-5, false)).unwrap());
        // Saved with the model: a copy with a prior slot loads it back.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("k.safetensors");
        m.save(&p).unwrap();
        let mut back = GaussianEnsemble::new(3, 1, &cfg, Device::Cpu).unwrap();
        back.set_kinematic_prior(&[], false);
        back.load(&p).unwrap();
        assert!(bool::try_from(back.forward(&s, &a).0.allclose(&with, 0.0, 0.0, false)).unwrap());
    }

    /// An angle link turns the (cos, sin) pair by dt · θ̇ on top of the network's Δs: a point on
    /// the unit circle stays on it when the network adds nothing, the other outputs are left
    /// alone, and stacking and save/load keep the rotation.
    #[test]
    fn kinematic_prior_turns_angle_pairs() {
        let cfg = small_cfg();
        // obs [cos θ, sin θ, θ̇, x, ẋ]: one angle and one linear link.
        let mut m = GaussianEnsemble::new(5, 1, &cfg, Device::Cpu).unwrap();
        m.set_target_scale(&Tensor::from_slice(&[0.5f32, 2.0, 4.0, 1.0, 3.0, 1.0]));
        let n = 8;
        let theta = Tensor::rand([n], (Kind::Float, Device::Cpu)) * 6.0 - 3.0;
        let (w, x, xd) = (Tensor::randn([n], (Kind::Float, Device::Cpu)) * 3.0, Tensor::randn([n], (Kind::Float, Device::Cpu)), Tensor::randn([n], (Kind::Float, Device::Cpu)));
        let s = Tensor::stack(&[theta.cos(), theta.sin(), w.shallow_clone(), x, xd.shallow_clone()], -1);
        let a = Tensor::randn([n, 1], (Kind::Float, Device::Cpu));
        let (plain, plain_lv) = m.forward(&s, &a);
        let dt = 0.2;
        m.set_kinematic_prior(&[Link::Angle { cos: 0, sin: 1, vel: 2, dt }, Link::Linear { pos: 3, vel: 4, dt: 0.05 }], false);
        let (with, with_lv) = m.forward(&s, &a);
        assert!(bool::try_from(with_lv.allclose(&plain_lv, 0.0, 0.0, false)).unwrap());
        // In state units: the fixed part is the turned pair minus the pair, and dt · ẋ for x.
        let fixed = (&with - &plain).narrow(-1, 0, 5) * m.delta_scale();
        // The reward output (last) has no kinematic part.
        assert!(bool::try_from(with.select(-1, 5).allclose(&plain.select(-1, 5), 0.0, 0.0, false)).unwrap());
        let turned = &theta + &w * dt;
        let want = Tensor::stack(&[turned.cos() - theta.cos(), turned.sin() - theta.sin(), w.zeros_like(), &xd * 0.05, xd.zeros_like()], -1).unsqueeze(0);
        assert!(bool::try_from(fixed.allclose(&want, 1e-4, 1e-4, false)).unwrap(), "{fixed} vs {want}");
        // With the network's part removed the next pair lies on the unit circle.
        let next = &s + &fixed.select(0, 0);
        let radius = next.select(-1, 0).square() + next.select(-1, 1).square();
        assert!(bool::try_from(radius.allclose(&radius.ones_like(), 1e-4, 1e-4, false)).unwrap());
        // Stacked with a plain model and saved/loaded, the rotation stays with its member.
        let other = GaussianEnsemble::new(5, 1, &cfg, Device::Cpu).unwrap();
        let st = GaussianEnsemble::stack(&[&other, &m]).unwrap();
        assert!(bool::try_from(st.forward(&s, &a).0.narrow(0, 3, 3).allclose(&with, 1e-5, 1e-5, false)).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.safetensors");
        m.save(&p).unwrap();
        let mut back = GaussianEnsemble::new(5, 1, &cfg, Device::Cpu).unwrap();
        back.set_kinematic_prior(&[Link::Angle { cos: 0, sin: 1, vel: 2, dt: 1.0 }], false);
        back.load(&p).unwrap();
        assert!(bool::try_from(back.forward(&s, &a).0.allclose(&with, 0.0, 0.0, false)).unwrap());
    }

    /// Semi-implicit Euler: positions integrate the velocity after the step, v + the network's
    /// Δv (a linear link: Δx = dt · (v + Δv) on top of the network's Δx; an angle link: the pair
    /// turned by dt · (θ̇ + Δθ̇)), velocities as without the prior; each member keeps its mode when
    /// stacked with an explicit one, and save/load keeps it.
    #[test]
    fn semi_implicit_prior_integrates_the_next_velocity() {
        let cfg = small_cfg();
        // obs [cos θ, sin θ, θ̇, x, ẋ].
        let mut m = GaussianEnsemble::new(5, 1, &cfg, Device::Cpu).unwrap();
        m.set_target_scale(&Tensor::from_slice(&[0.5f32, 2.0, 4.0, 1.0, 3.0, 1.0]));
        m.scale_mean_output(30.0);
        let n = 8;
        let theta = Tensor::rand([n], (Kind::Float, Device::Cpu)) * 6.0 - 3.0;
        let (w, x, xd) = (Tensor::randn([n], (Kind::Float, Device::Cpu)), Tensor::randn([n], (Kind::Float, Device::Cpu)), Tensor::randn([n], (Kind::Float, Device::Cpu)));
        let s = Tensor::stack(&[theta.cos(), theta.sin(), w.shallow_clone(), x, xd.shallow_clone()], -1);
        let a = Tensor::randn([n, 1], (Kind::Float, Device::Cpu));
        let net = m.forward(&s, &a).0.narrow(-1, 0, 5) * m.delta_scale();
        let links = [Link::Angle { cos: 0, sin: 1, vel: 2, dt: 0.2 }, Link::Linear { pos: 3, vel: 4, dt: 0.05 }];
        let mut explicit = GaussianEnsemble::stack(&[&m]).unwrap();
        explicit.set_kinematic_prior(&links, false);
        m.set_kinematic_prior(&links, true);
        let with = m.forward(&s, &a).0.narrow(-1, 0, 5) * m.delta_scale();
        let (dw, dxd) = (net.select(-1, 2).select(0, 0), net.select(-1, 4).select(0, 0));
        assert!(f64::try_from(dw.abs().mean(Kind::Float)).unwrap() > 0.05, "the network must move the velocity");
        let turned = &theta + (&w + &dw) * 0.2;
        let net0 = net.select(0, 0);
        let want = Tensor::stack(&[net0.select(-1, 0) + turned.cos() - theta.cos(), net0.select(-1, 1) + turned.sin() - theta.sin(), net0.select(-1, 2), net0.select(-1, 3) + (&xd + &dxd) * 0.05, net0.select(-1, 4)], -1);
        assert!(bool::try_from(with.select(0, 0).allclose(&want, 1e-4, 1e-4, false)).unwrap(), "{with} vs {want}");
        // Explicit differs exactly by the network's Δv in the position step.
        let ex = explicit.forward(&s, &a).0.narrow(-1, 0, 5) * explicit.delta_scale();
        let gap = (&with - &ex).select(0, 0).select(-1, 3);
        assert!(bool::try_from(gap.allclose(&(&dxd * 0.05), 1e-4, 1e-4, false)).unwrap());
        // Stacked: each member keeps its own integrator; saved and loaded, the mode comes back.
        let st = GaussianEnsemble::stack(&[&explicit, &m]).unwrap();
        let both = st.forward(&s, &a).0;
        assert!(bool::try_from(both.narrow(0, 3, 3).allclose(&m.forward(&s, &a).0, 1e-5, 1e-5, false)).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("semi.safetensors");
        m.save(&p).unwrap();
        let mut back = GaussianEnsemble::new(5, 1, &cfg, Device::Cpu).unwrap();
        back.set_kinematic_prior(&links, true);
        back.load(&p).unwrap();
        assert!(bool::try_from(back.forward(&s, &a).0.allclose(&m.forward(&s, &a).0, 0.0, 0.0, false)).unwrap());
        // Set again without it, the member integrates explicitly.
        m.set_kinematic_prior(&links, false);
        assert!(bool::try_from(m.forward(&s, &a).0.allclose(&explicit.forward(&s, &a).0, 1e-6, 1e-6, false)).unwrap());
    }

    /// The restoring field adds −(κ/dt)·∂h/∂q of Acrobot's tip height to the velocity Δs (dt from
    /// the links), and with the semi-implicit prior the angles turn by it too; a drift-free
    /// network moves nothing at a = 0 and is the plain network's response to a beyond that;
    /// stacking keeps each member's field and save/load brings it back.
    #[test]
    fn restoring_field_and_drift_free_network() {
        use crate::tasks::Task;
        let cfg = DynamicsConfig { predict_reward: false, ..small_cfg() };
        let mut m = GaussianEnsemble::new(6, 1, &cfg, Device::Cpu).unwrap();
        m.set_target_scale(&Tensor::from_slice(&[0.2f32, 0.2, 0.2, 0.2, 1.3, 2.8]));
        m.scale_mean_output(30.0);
        let n = 16;
        let q = Tensor::rand([n, 2], (Kind::Float, Device::Cpu)) * 6.0 - 3.0;
        let w = Tensor::randn([n, 2], (Kind::Float, Device::Cpu));
        let (q1, q2) = (q.select(1, 0), q.select(1, 1));
        let s = Tensor::stack(&[q1.cos(), q1.sin(), q2.cos(), q2.sin(), w.select(1, 0), w.select(1, 1)], -1);
        let a = Tensor::randn([n, 1], (Kind::Float, Device::Cpu));
        let delta = |model: &GaussianEnsemble, a: &Tensor| model.forward(&s, a).0 * model.delta_scale();
        let plain = GaussianEnsemble::stack(&[&m]).unwrap();
        let links: Vec<Link> = Task::Acrobot.kinematics().iter().map(|l| l.scaled(1.5)).collect();
        let (k, dt) = (0.6, 0.3);
        m.set_restoring_field(&Task::Acrobot.height_gradient().unwrap(), &links, k).unwrap();
        let s12 = (&q1 + &q2).sin();
        let zero = s12.zeros_like();
        let want = Tensor::stack(&[&zero, &zero, &zero, &zero, &((q1.sin() + &s12) * (-k / dt)), &(&s12 * (-k / dt))], -1);
        let pull = delta(&m, &a) - delta(&plain, &a);
        assert!(bool::try_from(pull.allclose(&want.unsqueeze(0).expand_as(&pull), 1e-4, 1e-4, false)).unwrap(), "{pull} vs {want}");
        // Semi-implicit: the field's Δθ̇ also turns the angles.
        let mut semi = GaussianEnsemble::stack(&[&m]).unwrap();
        let mut semi_plain = GaussianEnsemble::stack(&[&plain]).unwrap();
        semi.set_kinematic_prior(&links, true);
        semi_plain.set_kinematic_prior(&links, true);
        let pull = delta(&semi, &a) - delta(&semi_plain, &a);
        assert!(bool::try_from(pull.narrow(-1, 4, 2).allclose(&want.narrow(-1, 4, 2).unsqueeze(0).expand([3, n, 2], false), 1e-4, 1e-4, false)).unwrap());
        assert!(f64::try_from(pull.narrow(-1, 0, 4).abs().max()).unwrap() > 1e-3, "the angles must integrate the field");
        // Stacked with a model without it, each member keeps its own; saved and loaded, it comes back.
        let st = GaussianEnsemble::stack(&[&plain, &m]).unwrap();
        assert!(bool::try_from(st.forward(&s, &a).0.narrow(0, 3, 3).allclose(&m.forward(&s, &a).0, 1e-5, 1e-5, false)).unwrap());
        assert!(bool::try_from(st.forward(&s, &a).0.narrow(0, 0, 3).allclose(&plain.forward(&s, &a).0, 1e-5, 1e-5, false)).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("field.safetensors");
        m.save(&p).unwrap();
        let mut back = GaussianEnsemble::new(6, 1, &cfg, Device::Cpu).unwrap();
        back.set_restoring_field(&Task::Acrobot.height_gradient().unwrap(), &links, 1.0).unwrap();
        back.load(&p).unwrap();
        assert!(bool::try_from(back.forward(&s, &a).0.allclose(&m.forward(&s, &a).0, 0.0, 0.0, false)).unwrap());
        // Drift-free: nothing moves at a = 0, and the response to a is the plain network's.
        let mut free = GaussianEnsemble::stack(&[&plain]).unwrap();
        free.set_drift_free(true);
        let a0 = a.zeros_like();
        assert!(f64::try_from(delta(&plain, &a0).abs().max()).unwrap() > 1e-2, "the plain network must drift");
        assert!(f64::try_from(delta(&free, &a0).abs().max()).unwrap() < 1e-6);
        assert!(bool::try_from(delta(&free, &a).allclose(&(delta(&plain, &a) - delta(&plain, &a0)), 1e-5, 1e-5, false)).unwrap());
        assert!(GaussianEnsemble::stack(&[&free, &plain]).is_err());
        assert!(free.select(&[1]).unwrap().drift_free);
        // A field on a velocity no link integrates is refused.
        assert!(m.set_restoring_field(&Task::Acrobot.height_gradient().unwrap(), &links[..1], k).is_err());
    }

    /// A reflected model answers (s, a) with M_s times what the model answers at (M_s s, M_a a),
    /// the same variance: for mixed signs without fixed parts, and for negated actions with a
    /// kinematic prior (which a mirror keeping the observation leaves alone); a mirror of other
    /// dims is refused; the original is left alone.
    #[test]
    fn reflected_models_are_the_mirror_image() {
        let cfg = small_cfg();
        let mut m = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        m.set_scaler(&Tensor::from_slice(&[0.1f32, -0.2, 0.3, 0.5, -0.7]), &Tensor::from_slice(&[1.0f32, 2.0, 0.5, 1.5, 3.0]));
        let (s, a) = (Tensor::randn([7, 3], (Kind::Float, Device::Cpu)), Tensor::randn([7, 2], (Kind::Float, Device::Cpu)));
        let mixed = Mirror { obs: vec![-1.0, 1.0, -1.0], act: vec![1.0, -1.0] };
        let negated = Mirror { obs: vec![1.0; 3], act: vec![-1.0; 2] };
        let row = |v: &[f64]| Tensor::from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>());
        for (mirror, prior) in [(&mixed, false), (&negated, true)] {
            if prior {
                m.set_kinematic_prior(&[Link::Linear { pos: 0, vel: 2, dt: 0.05 }], false);
            }
            let (ms, ma) = (row(&mirror.obs), row(&mirror.act));
            let before = m.forward(&s, &a).0;
            let (mean, logvar) = m.reflected(mirror).unwrap().forward(&s, &a);
            assert!(bool::try_from(m.forward(&s, &a).0.allclose(&before, 0.0, 0.0, false)).unwrap(), "the original is left alone");
            let (want_mean, want_logvar) = m.forward(&(&s * &ms), &(&a * &ma));
            // [Δs | r]: Δs reflected, the reward as it is.
            let want_mean = want_mean * Tensor::cat(&[ms.shallow_clone(), Tensor::ones([1], (Kind::Float, Device::Cpu))], 0);
            assert!(bool::try_from(mean.allclose(&want_mean, 1e-5, 1e-5, false)).unwrap());
            assert!(bool::try_from(logvar.allclose(&want_logvar, 1e-5, 1e-5, false)).unwrap());
            assert!(!bool::try_from(mean.allclose(&before, 1e-3, 1e-3, false)).unwrap(), "the reflection must matter");
        }
        assert!(m.reflected(&Mirror { obs: vec![1.0; 4], act: vec![1.0; 2] }).is_err());
    }

    fn small_cfg() -> DynamicsConfig {
        DynamicsConfig { members: 3, elites: 2, hidden: vec![32, 32], weight_decay: vec![2.5e-5, 5e-5, 1e-4], predict_reward: true, max_epochs: 60, ..DynamicsConfig::default() }
    }

    /// s' = A s + B a + 0.01 ε, r = s·1: the fit must beat predicting zero change by far.
    #[test]
    fn nll_training_fits_a_known_linear_system_and_loss_decreases() {
        tch::manual_seed(0);
        let mut rng = StdRng::seed_from_u64(0);
        let (n, o, a) = (2000, 3, 2);
        let opts = (Kind::Float, Device::Cpu);
        let s = Tensor::randn([n, o], opts);
        let act = Tensor::rand([n, a], opts) * 2.0 - 1.0;
        let am = Tensor::from_slice(&[0.9f32, 0.1, 0.0, -0.1, 0.8, 0.2, 0.0, 0.0, 1.0]).view([3, 3]);
        let bm = Tensor::from_slice(&[0.5f32, 0.0, 0.0, 0.3, 0.2, 0.2]).view([2, 3]);
        let s_next = s.matmul(&am) + act.matmul(&bm) + Tensor::randn([n, o], opts) * 0.01;
        let r = s.sum_dim_intlist(-1, false, Kind::Float);
        let cfg = small_cfg();
        let mut m = GaussianEnsemble::new(o, a, &cfg, Device::Cpu).unwrap();
        let rep = m.fit(&s, &act, &s_next, Some(&r), &cfg, &mut rng, None).unwrap();
        let train_loss = rep.train_loss();
        assert!(train_loss.last().unwrap() < &(train_loss[0] - 1.0), "{train_loss:?}");
        assert!(rep.holdout_mse_standardised < 0.02, "{rep:?}");
        assert_eq!(rep.elites.len(), 2);
        assert_eq!(m.elites(), { let mut e = rep.elites.clone(); e.sort(); e });
        // Deterministic prediction of s' close to the truth on fresh data.
        let s2 = Tensor::randn([200, o], opts);
        let a2 = Tensor::rand([200, a], opts) * 2.0 - 1.0;
        let truth = s2.matmul(&am) + a2.matmul(&bm);
        let (pred, rew) = tch::no_grad(|| m.sample(&s2, &a2, true));
        let err = f64::try_from((pred.get(rep.elites[0]) - &truth).square().mean(Kind::Float)).unwrap();
        assert!(err < 5e-3, "prediction error {err}");
        assert_eq!(rew.unwrap().size(), [3, 200]);
    }

    #[test]
    fn save_load_gives_identical_outputs_and_scaler() {
        let cfg = small_cfg();
        let m = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        tch::no_grad(|| {
            let _ = m.scaler_mu.shallow_clone().fill_(0.3);
        });
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("dyn.safetensors");
        m.save(&p).unwrap();
        let mut m2 = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        m2.load(&p).unwrap();
        let s = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
        let (m1, l1) = m.forward(&s, &a);
        let (m2o, l2) = m2.forward(&s, &a);
        assert!(bool::try_from(m1.allclose(&m2o, 0.0, 0.0, false)).unwrap());
        assert!(bool::try_from(l1.allclose(&l2, 0.0, 0.0, false)).unwrap());
        // A file of another shape is refused with the path in the message.
        let other = GaussianEnsemble::new(4, 2, &cfg, Device::Cpu).unwrap();
        let q = d.path().join("other.safetensors");
        other.save(&q).unwrap();
        let err = format!("{:#}", m2.load(&q).unwrap_err());
        assert!(err.contains("other.safetensors"), "{err}");
    }

    /// PPO with the model as the agent: reward -(Δs - 0.5)² pulls the predicted mean towards 0.5.
    #[test]
    fn ppo_trains_a_candidate_model_as_its_policy() {
        tch::manual_seed(3);
        let cfg = DynamicsConfig { members: 1, elites: 1, hidden: vec![32, 32], weight_decay: vec![0.0, 0.0, 0.0], predict_reward: false, ..DynamicsConfig::default() };
        let model = GaussianEnsemble::new(2, 1, &cfg, Device::Cpu).unwrap();
        let vvs = nn::VarStore::new(Device::Cpu);
        let value = ppo::value_net(vvs.root(), 3, &[32]);
        let mut opt = Adam::for_stores(&[&model.vs, &vvs], AdamConfig::lr(3e-3)).unwrap();
        let pcfg = PpoConfig { minibatches: 4, ..Default::default() };
        let opts = (Kind::Float, Device::Cpu);
        let obs = Tensor::randn([256, 3], opts);
        let before = f64::try_from(model.dist(&obs).0.mean(Kind::Float)).unwrap();
        for _ in 0..40 {
            let obs = Tensor::randn([256, 3], opts);
            let (act, lp) = tch::no_grad(|| {
                let (m, ls) = model.dist(&obs);
                let a = &m + ls.exp() * m.randn_like();
                let lp = ppo::log_prob(&a, &m, &ls);
                (a, lp)
            });
            let r = -(&act - 0.5).square().sum_dim_intlist(-1, false, Kind::Float);
            let v = tch::no_grad(|| value.forward(&obs).view([-1]));
            let batch = PpoBatch { obs, actions: act, log_probs: lp, advantages: &r - &v, returns: r, values: v };
            ppo::update(&model, &|x: &Tensor| value.forward(x), &mut opt, &batch, &pcfg);
        }
        let after = f64::try_from(model.dist(&obs).0.mean(Kind::Float)).unwrap();
        assert!((after - 0.5).abs() < 0.15 && (before - 0.5).abs() > 0.3, "mean Δs {before} -> {after}");
    }

    #[test]
    fn stacked_models_predict_what_each_model_predicts() {
        let cfg = DynamicsConfig { members: 1, elites: 1, hidden: vec![8], weight_decay: vec![0.0, 0.0], predict_reward: false, ..DynamicsConfig::default() };
        let mut a = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        let b = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        a.set_target_scale(&Tensor::from_slice(&[0.1f32, 2.0, 1.0]));
        a.set_scaler(&Tensor::from_slice(&[0.5f32, 0.0, 0.0, 0.0, 0.0]), &Tensor::from_slice(&[2.0f32, 1.0, 1.0, 1.0, 3.0]));
        let st = GaussianEnsemble::stack(&[&a, &b]).unwrap();
        assert_eq!(st.members, 2);
        let s = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let act = Tensor::randn([5, 2], (Kind::Float, Device::Cpu));
        let (ns, _) = st.sample(&s, &act, true);
        for (i, m) in [&a, &b].iter().enumerate() {
            let (nm, _) = m.sample(&s, &act, true);
            assert!(bool::try_from(ns.get(i as i64).allclose(&nm.get(0), 1e-5, 1e-6, false)).unwrap(), "member {i}");
        }
        // Per-member inputs [E, B, ·] also work.
        let (ns2, _) = st.sample(&s.unsqueeze(0).repeat([2, 1, 1]), &act.unsqueeze(0).repeat([2, 1, 1]), true);
        assert!(bool::try_from(ns2.allclose(&ns, 1e-5, 1e-6, false)).unwrap());
    }

    #[test]
    fn logvar_stays_within_learned_bounds() {
        let cfg = small_cfg();
        let m = GaussianEnsemble::new(3, 2, &cfg, Device::Cpu).unwrap();
        let s = Tensor::randn([64, 3], (Kind::Float, Device::Cpu)) * 100.0;
        let a = Tensor::randn([64, 2], (Kind::Float, Device::Cpu)) * 100.0;
        let (_, lv) = m.forward(&s, &a);
        // The second softplus can lift the top by at most log(1 + e^-(max - min)) ≈ 3e-5.
        assert!(f64::try_from(lv.max()).unwrap() <= 0.5 + 1e-4);
        assert!(f64::try_from(lv.min()).unwrap() >= -10.0 - 1e-6);
    }
}
