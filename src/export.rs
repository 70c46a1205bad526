//! Policies that leave redm: the adaptive policy (context encoder + actor) as a traced
//! TorchScript module, `export/policy.pt`, its weights as `export/policy_weights.safetensors`,
//! both described by `export/policy.json`.
//!
//! The module's `forward(obs [B, o], window [B, K, 2o + a], valid [B, K] float 0/1)` returns one
//! `[B, 3a]` tensor `[action | mean | log_std]`: the deterministic action in the env's bounds, and
//! the pre-tanh Gaussian's mean and log-std for analysis. The window holds the last K transitions
//! (s, a, s' - s) before acting, oldest first, right-aligned; empty slots are zeros with valid 0.
//! Traced TorchScript holds the weights as constants and freezes K and the layout; the safetensors
//! file is for training further in Python: its names are the `state_dict()` keys of `RedmActor` in
//! `scripts/redm_policy.py`, which `policy.json`'s `architecture` rebuilds.

use crate::checkpoint;
use crate::nn::{LOG_STD_MAX, LOG_STD_MIN};
use crate::rl::sac::Sac;
use crate::tasks::Task;
use anyhow::{Context, Result};
use std::path::Path;
use tch::{CModule, Kind, Tensor};

/// The weights file inside the export folder (named in `policy.json`).
pub const WEIGHTS_FILE: &str = "policy_weights.safetensors";

/// Writes `policy.pt`, `policy_weights.safetensors` and, last, `policy.json` into `dir`.
pub fn export_policy(sac: &mut Sac, task: Task, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // Tracing stores weights as constants, which must not require grad.
    sac.actor_vs.freeze();
    sac.critic_vs.freeze();
    let traced = trace(sac, task, dir);
    sac.actor_vs.unfreeze();
    sac.critic_vs.unfreeze();
    traced?;
    write_weights(sac, &dir.join(WEIGHTS_FILE))?;
    write_spec(sac, task, dir)
}

/// The actor's store as `actor.*` and the encoder's variables, which live in the critic's store
/// (the critic loss trains the encoder), as `encoder.*`; the critics themselves are left out.
fn write_weights(sac: &Sac, path: &Path) -> Result<()> {
    let encoder: Vec<(String, Tensor)> = sac.critic_vs.variables().into_iter().filter(|(name, _)| name.starts_with("encoder.")).collect();
    let encoder: Vec<(&str, &Tensor)> = encoder.iter().map(|(name, t)| (name.as_str(), t)).collect();
    checkpoint::save(path, &[("actor", &sac.actor_vs)], &encoder)
}

/// (obs dim, action dim, window slots K, transition features 2o + a) of the exported inputs.
fn layout(sac: &Sac, task: Task) -> (i64, i64, i64, i64) {
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    (o, a, sac.context_len.max(1), 2 * o + a)
}

fn trace(sac: &Sac, task: Task, dir: &Path) -> Result<()> {
    let (o, _, k, f) = layout(sac, task);
    let device = sac.actor_vs.device();
    let inputs = [
        Tensor::zeros([1, o], (Kind::Float, device)),
        Tensor::zeros([1, k, f], (Kind::Float, device)),
        Tensor::zeros([1, k], (Kind::Float, device)),
    ];
    let module = tch::no_grad(|| {
        CModule::create_by_tracing("RedmPolicy", "forward", &inputs, &mut |x: &[Tensor]| {
            let valid = x[2].gt(0.5);
            let (mean, log_std) = sac.deployed_dist(&x[0], Some((&x[1], &valid)));
            // TorchScript methods exported by tch return one tensor: [action | mean | log_std].
            vec![Tensor::cat(&[sac.actor.squash(&mean), mean, log_std], -1)]
        })
    })
    .context("tracing the policy")?;
    let path = dir.join("policy.pt");
    module.save(&path).with_context(|| format!("writing {}", path.display()))
}

fn write_spec(sac: &Sac, task: Task, dir: &Path) -> Result<()> {
    let (o, a, k, f) = layout(sac, task);
    let json = serde_json::json!({
        "format": "redm TorchScript policy v1",
        "redm_version": env!("CARGO_PKG_VERSION"),
        "redm_commit": crate::run::COMMIT,
        "task": task.name(),
        "env_id": task.gym_id(),
        "param_name": task.param().name,
        "param_default": task.param().default,
        "inputs": {
            "obs": {"shape": ["B", o], "meaning": "raw observation, no normalisation"},
            "window": {"shape": ["B", k, f], "meaning": "last K transitions before acting, oldest first, right-aligned: [s, a, s' - s]; zeros where empty"},
            "valid": {"shape": ["B", k], "meaning": "1.0 where the window slot holds a transition, 0.0 where empty"},
        },
        "output": {"shape": ["B", 3 * a], "layout": {
            "action": [0, a], "mean": [a, 2 * a], "log_std": [2 * a, 3 * a]},
            "meaning": "columns [0, a): deterministic action bound * tanh(mean) in the env's bounds; [a, 2a): mean and [2a, 3a): log-std of the pre-tanh Gaussian"},
        "context_len": sac.context_len,
        "mirror": sac.mirror(),
        "action_bound": task.action_bound(),
        "weights": WEIGHTS_FILE,
        "architecture": {
            "actor": {"hidden": sac.cfg.hidden, "log_std_min": LOG_STD_MIN, "log_std_max": LOG_STD_MAX},
            "encoder": sac.encoder_cfg,
        },
    });
    crate::run::write_json(&dir.join("policy.json"), &json)
}

/// Writes each candidate model as `dir/model_XXX.pt`, a traced module whose
/// `forward(obs [B, o], act [B, a], noise [B, o])` returns `[B, o + 2]` = `[s' | r | terminal]`:
/// s' = clip(s + (μ + σ·noise)·scale) to the task's state bounds (noise 0: the mean model), and
/// the task's reward and terminal function (1.0 / 0.0) on (s, a, s'). The same step as redm's
/// rehearsal rollouts, so analysis in Python rolls out exactly the models the policy trained on.
pub fn export_models(models: &mut [crate::dynamics::GaussianEnsemble], task: Task, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
    for (i, m) in models.iter_mut().enumerate() {
        m.vs.freeze();
        let device = m.vs.device();
        let inputs = [Tensor::zeros([1, o], (Kind::Float, device)), Tensor::zeros([1, a], (Kind::Float, device)), Tensor::zeros([1, o], (Kind::Float, device))];
        let (lo, hi) = task.bounds_tensors(device);
        let traced = tch::no_grad(|| {
            CModule::create_by_tracing("RedmCandidate", "forward", &inputs, &mut |x: &[Tensor]| {
                let next = m.step_with_noise(&x[0], &x[1], &x[2]).select(0, 0).clamp_tensor(Some(&lo), Some(&hi));
                let (r, done) = task.outcome(&x[0], &x[1], &next);
                vec![Tensor::cat(&[next, r.unsqueeze(-1), done.to_kind(Kind::Float).unsqueeze(-1)], -1)]
            })
        });
        // Saved before unfreezing: the module's constants are these very tensors.
        let path = dir.join(format!("model_{i:03}.pt"));
        let saved = traced.with_context(|| format!("tracing candidate {i}")).and_then(|t| t.save(&path).with_context(|| format!("writing {}", path.display())));
        m.vs.unfreeze();
        saved?;
    }
    let (lo, hi) = task.state_bounds();
    let json = serde_json::json!({
        "format": "redm TorchScript candidate models v1",
        "task": task.name(), "env_id": task.gym_id(), "param_name": task.param().name, "models": models.len(),
        "inputs": {"obs": ["B", o], "act": ["B", a], "noise": ["B", o]},
        "output": {"shape": ["B", o + 2], "layout": {"next_obs": [0, o], "reward": [o, o + 1], "terminal": [o + 1, o + 2]}},
        "state_bounds": {"low": lo, "high": hi},
    });
    crate::run::write_json(&dir.join("models.json"), &json)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// A candidate with the angle prior (Acrobot, semi-implicit), a restoring field and a
    /// drift-free network steps as a TorchScript module exactly as in Rust: the rotation, the
    /// field and the second network pass are traced, not frozen at the trace inputs.
    #[test]
    fn exported_candidate_with_the_angle_prior_steps_like_the_rust_model() {
        let task = Task::Acrobot;
        let cfg = crate::rehearsal::RedmConfig {
            kinematic_prior: true,
            kinematic_dt_scale: vec![0.5, 2.5],
            kinematic_semi_implicit: true,
            restoring_stiffness: vec![0.2, 0.6],
            model_free_drift: false,
            model_gain: vec![10.0],
            ..Default::default()
        };
        let mut models = vec![crate::rehearsal::new_candidate(task, &cfg, Device::Cpu).unwrap()];
        let dir = tempfile::tempdir().unwrap();
        export_models(&mut models, task, dir.path()).unwrap();
        let module = CModule::load(dir.path().join("model_000.pt")).unwrap();
        let s = crate::rehearsal::initial_states(task, &cfg, 8, Device::Cpu);
        let a = Tensor::rand([8, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let eps = Tensor::randn([8, 6], (Kind::Float, Device::Cpu));
        let out = tch::no_grad(|| module.forward_ts(&[&s, &a, &eps]).unwrap());
        let want = tch::no_grad(|| task.clip_to_bounds(&models[0].step_with_noise(&s, &a, &eps).select(0, 0)));
        assert!(bool::try_from(out.narrow(1, 0, 6).allclose(&want, 1e-5, 1e-5, false)).unwrap(), "{out} vs {want}");
    }
}
