//! The exported policy three ways: the Rust `Sac`, the traced `policy.pt`, and `RedmActor` (the
//! reference `torch.nn.Module` of `scripts/redm_policy.py`) loaded from
//! `policy_weights.safetensors`, all in a separate Python process, must give the same
//! `[action | mean | log_std]` for both encoders and windows with empty slots, also for a
//! mirror-symmetric deployed policy (`sac.mirror_policy`).

use redm::encoder::{EncoderConfig, EncoderKind};
use redm::rl::sac::{Sac, SacConfig};
use redm::tasks::Task;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};
use tch::{Device, Kind, Tensor};

const K: i64 = 4;

/// A context SAC whose every variable is moved off its initial value (layer-norm gains of 1, zero
/// biases and small positional embeddings would hide mistakes in how they are used).
fn policy(task: Task, kind: EncoderKind, mirror_policy: bool) -> Sac {
    let cfg = SacConfig { hidden: vec![32, 24], mirror_policy, ..Default::default() };
    // Hopper's policy also standardises its context features (a scaler moved off 0 / 1 below).
    let enc = EncoderConfig { kind, context_len: K, z_dim: 6, d_model: 16, heads: 2, layers: 2, gru_hidden: 12, standardize_inputs: task == Task::Hopper };
    let sac = Sac::new(task.obs_dim() as i64, task.act_dim() as i64, task.action_bound(), &cfg, Some(&enc), Device::Cpu).unwrap().with_mirror(task).unwrap();
    tch::no_grad(|| {
        for (_, t) in sac.actor_vs.variables().into_iter().chain(sac.critic_vs.variables()) {
            let _ = t.shallow_clone().g_add_(&(t.randn_like() * 0.1));
        }
    });
    sac
}

/// Nested JSON lists of a tensor, as numpy reads them.
fn to_json(t: &Tensor) -> Value {
    fn nest(v: &[f32], dims: &[i64]) -> Value {
        match dims {
            [_] => serde_json::json!(v),
            [n, rest @ ..] => Value::Array(v.chunks(v.len() / *n as usize).map(|c| nest(c, rest)).collect()),
            [] => unreachable!("no scalars here"),
        }
    }
    nest(&Vec::<f32>::try_from(t.reshape([-1])).unwrap(), &t.size())
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()).collect()
}

/// `scripts/redm_policy.py EXPORT_DIR in.json out.json --nn-module` in `dir`.
fn python_outputs(export: &Path, dir: &Path) -> Output {
    let python = redm::gym::venv_python().unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/redm_policy.py");
    Command::new(python).args([script, export.to_str().unwrap(), "in.json", "out.json", "--nn-module"]).current_dir(dir).output().unwrap()
}

#[test]
fn rust_torchscript_and_nn_module_agree_for_both_encoders() {
    let plain = [EncoderKind::Transformer, EncoderKind::Gru].into_iter().flat_map(|kind| [Task::InvertedPendulum, Task::Hopper].map(|task| (kind, task, false)));
    let mirrored = [(EncoderKind::Transformer, Task::InvertedPendulum, true), (EncoderKind::Gru, Task::Acrobot, true)];
    for (kind, task, mirror) in plain.chain(mirrored) {
        tch::manual_seed(3);
        let mut sac = policy(task, kind, mirror);
        let d = tempfile::tempdir().unwrap();
        let export = d.path().join("export");
        redm::export::export_policy(&mut sac, task, &export).unwrap();

        // The file holds exactly the actor and the encoder, under the module's attribute names.
        let names: BTreeMap<String, Vec<i64>> = Tensor::read_safetensors(export.join("policy_weights.safetensors")).unwrap().into_iter().map(|(n, t)| (n, t.size())).collect();
        let mut expected: BTreeMap<String, Vec<i64>> = sac.actor_vs.variables().into_iter().map(|(n, t)| (format!("actor.{n}"), t.size())).collect();
        expected.extend(sac.critic_vs.variables().into_iter().filter(|(n, _)| n.starts_with("encoder.")).map(|(n, t)| (n, t.size())));
        assert_eq!(names, expected);
        let wanted: &[&str] = match kind {
            EncoderKind::Transformer => &["encoder.pos_emb", "encoder.readout", "encoder.blocks.1.attn.qkv.weight", "encoder.blocks.0.ln2.bias", "encoder.blocks.1.mlp.fc2.weight", "encoder.ln_f.weight"],
            EncoderKind::Gru => &["encoder.gru.weight_ih_l0", "encoder.gru.bias_hh_l0"],
        };
        let scaler: &[&str] = if task == Task::Hopper { &["encoder.input_mean", "encoder.input_std"] } else { &[] };
        assert_eq!(names.contains_key("encoder.input_mean"), task == Task::Hopper);
        for n in wanted.iter().chain(scaler).chain(&["encoder.head.weight", "actor.trunk.layers.0.weight", "actor.mean.bias", "actor.log_std.weight"]) {
            assert!(names.contains_key(*n), "{kind:?}: {n} missing from {:?}", names.keys());
        }
        let spec: Value = serde_json::from_str(&std::fs::read_to_string(export.join("policy.json")).unwrap()).unwrap();
        assert_eq!(spec["weights"], "policy_weights.safetensors");
        assert_eq!(spec["architecture"]["encoder"]["kind"], serde_json::to_value(kind).unwrap());
        assert_eq!(spec["mirror"], if mirror { serde_json::to_value(task.mirror()).unwrap() } else { Value::Null });

        // Empty, right-aligned partial, full and gapped windows; odd rows keep garbage in their
        // empty slots (it must be ignored), even rows zeros as the policy sees them.
        let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
        let b = 8;
        let valid_f = Tensor::from_slice(&[0f32, 0., 0., 0., 0., 0., 0., 1., 0., 0., 1., 1., 0., 1., 1., 1., 1., 1., 1., 1., 1., 1., 1., 1., 1., 0., 1., 0., 0., 1., 0., 1.]).view([b, K]);
        let odd = (Tensor::arange(b, (Kind::Int64, Device::Cpu)).remainder(2).eq(1)).view([b, 1]);
        let keep = valid_f.gt(0.5).logical_or(&odd).unsqueeze(-1).to_kind(Kind::Float);
        let window = Tensor::randn([b, K, 2 * o + a], (Kind::Float, Device::Cpu)) * keep;
        let obs = Tensor::randn([b, o], (Kind::Float, Device::Cpu)) * 1.5;
        let valid = valid_f.gt(0.5);
        let rust = tch::no_grad(|| {
            let z = sac.context(Some((&window, &valid))).unwrap();
            let (mean, _) = sac.actor.dist(&Tensor::cat(&[&obs, &z], -1));
            let (deployed_mean, deployed_log_std) = sac.deployed_dist(&obs, Some((&window, &valid)));
            // The mirror changes what is deployed (tested for symmetry in rl::sac).
            assert_eq!(deployed_mean.allclose(&mean, 1e-4, 1e-4, false), !mirror, "{kind:?} {task}");
            Tensor::cat(&[sac.act(&obs, Some((&window, &valid)), true), deployed_mean, deployed_log_std], -1)
        });
        let inputs = serde_json::json!({"obs": to_json(&obs), "window": to_json(&window), "valid": to_json(&valid_f)});
        std::fs::write(d.path().join("in.json"), inputs.to_string()).unwrap();
        let out = python_outputs(&export, d.path());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let py: Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("out.json")).unwrap()).unwrap();
        let rust = rows(&to_json(&rust));
        for key in ["output", "nn_module_output"] {
            let other = rows(&py[key]);
            assert_eq!((other.len(), other[0].len()), (b as usize, 3 * a as usize), "{key}");
            for (i, (r, p)) in rust.iter().zip(&other).enumerate() {
                for (j, (x, y)) in r.iter().zip(p).enumerate() {
                    assert!((x - y).abs() < 1e-5, "{kind:?} {task} mirror {mirror}: {key}[{i}][{j}] = {y}, rust {x}");
                }
            }
        }
    }
}

#[test]
fn truncated_weights_give_a_clear_python_error_naming_the_file() {
    tch::manual_seed(0);
    let mut sac = policy(Task::InvertedPendulum, EncoderKind::Gru, false);
    let d = tempfile::tempdir().unwrap();
    let export = d.path().join("export");
    redm::export::export_policy(&mut sac, Task::InvertedPendulum, &export).unwrap();
    let (obs, window, valid) = (vec![vec![0f32; 4]], vec![vec![vec![0f32; 9]; K as usize]], vec![vec![0f32; K as usize]]);
    let inputs = serde_json::json!({"obs": obs, "window": window, "valid": valid});
    std::fs::write(d.path().join("in.json"), inputs.to_string()).unwrap();
    let weights = export.join("policy_weights.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    // Cut inside the header length, inside the header, and inside the data.
    for cut in [5, 40, bytes.len() / 2] {
        std::fs::write(&weights, &bytes[..cut]).unwrap();
        let out = python_outputs(&export, d.path());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "cut at {cut} bytes: accepted");
        assert!(err.contains("policy_weights.safetensors") && err.contains("truncated") && !err.contains("Traceback"), "cut at {cut} bytes: {err}");
    }
}
