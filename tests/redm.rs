//! ReDM end to end through the binary on tiny settings: training writes per-iteration metrics and
//! checkpoints, `--resume` continues a run, and the quick zero-data experiment produces its table
//! and figures. These check the pipeline, not the score (scores come from `redm experiment`).

mod common;

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Command;

fn redm(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_redm")).args(args).current_dir(cwd).output().unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

const TINY: &[&str] = &[
    "--set", "redm.e_model=2", "--set", "redm.e_policy=2", "--set", "redm.sac_updates_per_epoch=10",
    "--set", "redm.generation_rollouts=8", "--set", "redm.planner_trajectories=4", "--set", "redm.policy_rollouts=16",
    "--set", "eval.episodes=1", "--set", "sac.batch_size=32", "--quiet",
];

#[test]
fn train_writes_iterations_and_resumes() {
    let d = tempfile::tempdir().unwrap();
    let mut args = vec!["train", "--task", "inverted-pendulum", "--seed", "1", "--set", "redm.e_total=1"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let runs: Vec<_> = std::fs::read_dir(d.path().join("runs/inverted-pendulum/redm")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    for f in ["config.toml", "iteration.csv", "metrics.jsonl", "checkpoints/policy.safetensors", "checkpoints/state.json", "checkpoints/models/model_000.safetensors"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let csv = std::fs::read_to_string(run.join("iteration.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    for col in ["rc_mean", "re_mean", "model_return_mean", "critic_loss", "real_return_mean", "min_model_error", "min_model_error_random"] {
        assert!(header.contains(&col), "{col} not logged: {header:?}");
    }
    assert_eq!(csv.lines().count(), 2);

    // Resume with one more iteration: the history is kept and extended.
    let mut args = vec!["train", "--resume", run.to_str().unwrap(), "--set", "redm.e_total=2"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(run.join("iteration.csv")).unwrap();
    let iterations: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(iterations, ["1", "2"]);
    assert!(run.join("checkpoints/models/model_001.safetensors").exists());
    // Every iteration's policy is kept and scored on the final set once (the first run's
    // selection is redone on resume, not duplicated).
    let sel = std::fs::read_to_string(run.join("selection.csv")).unwrap();
    let snaps: Vec<&str> = sel.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(snaps, ["1", "2"], "{sel}");
    assert!(run.join("checkpoints/snapshots/policy_002.safetensors").exists());
    // The run's config is what it continued with, and run.json records the resume.
    let cfg = redm::config::Config::load(Some(&run.join("config.toml")), &[]).unwrap();
    assert_eq!(cfg.redm.e_total, 2);
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    let resumes = meta["resumes"].as_array().unwrap();
    assert_eq!(resumes.len(), 1, "{meta}");
    assert!(resumes[0]["argv"].as_array().unwrap().iter().any(|a| a == "redm.e_total=2"), "{meta}");

    // Export, then the same observations and contexts give the same actions (1e-5) from the Rust
    // policy and from the TorchScript module loaded by a separate Python process.
    let o = redm(&["export", run.to_str().unwrap(), "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert!(run.join("export/policy.pt").exists() && run.join("export/policy.json").exists());
    let cfg = redm::config::Config::load(Some(&run.join("config.toml")), &[]).unwrap();
    let mut sac = redm::rehearsal::new_policy(&cfg, tch::Device::Cpu).unwrap();
    sac.load(&run.join("checkpoints/policy.safetensors")).unwrap();
    tch::manual_seed(7);
    let (b, k, f) = (5i64, sac.context_len, 9i64);
    let obs = tch::Tensor::randn([b, 4], (tch::Kind::Float, tch::Device::Cpu));
    let window = tch::Tensor::randn([b, k, f], (tch::Kind::Float, tch::Device::Cpu));
    let valid_f = tch::Tensor::rand([b, k], (tch::Kind::Float, tch::Device::Cpu)).gt(0.4).to_kind(tch::Kind::Float);
    let window = &window * valid_f.unsqueeze(-1);
    let rust: Vec<f32> = Vec::try_from(sac.act(&obs, Some((&window, &valid_f.gt(0.5))), true).view([-1])).unwrap();
    let nested = |t: &tch::Tensor| -> serde_json::Value {
        let dims = t.size();
        let v: Vec<f32> = Vec::try_from(t.reshape([-1])).unwrap();
        match dims.len() {
            2 => serde_json::json!(v.chunks(dims[1] as usize).map(|c| c.to_vec()).collect::<Vec<_>>()),
            _ => serde_json::json!(v.chunks((dims[1] * dims[2]) as usize).map(|c| c.chunks(dims[2] as usize).map(|r| r.to_vec()).collect::<Vec<_>>()).collect::<Vec<_>>()),
        }
    };
    let inputs = serde_json::json!({"obs": nested(&obs), "window": nested(&window), "valid": nested(&valid_f)});
    std::fs::write(d.path().join("in.json"), inputs.to_string()).unwrap();
    let python = redm::gym::venv_python().unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/redm_policy.py");
    let out = Command::new(&python).args([script, run.join("export").to_str().unwrap(), "in.json", "out.json"]).current_dir(d.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let py: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("out.json")).unwrap()).unwrap();
    let py_actions: Vec<f64> = py["output"].as_array().unwrap().iter().map(|row| row[0].as_f64().unwrap()).collect();
    for (r, p) in rust.iter().zip(&py_actions) {
        assert!((*r as f64 - p).abs() < 1e-5, "rust {r} python {p}");
    }

    // `redm eval` runs the exported module and the checkpoint alike: same seeds, same returns.
    let mut returns = Vec::new();
    for policy in [run.join("export/policy.pt"), run.clone()] {
        let out = d.path().join("eval.json");
        let o = redm(&["eval", "--task", "inverted-pendulum", "--policy", policy.to_str().unwrap(), "--episodes", "2", "--seed", "5", "--quiet", "--out", out.to_str().unwrap()], d.path());
        assert!(o.status.success(), "{}", text(&o));
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        returns.push(json["result"]["returns"].clone());
    }
    assert_eq!(returns[0], returns[1]);

    // A Python rollout of the export (scripts/analysis.py) gets the same returns on the same seeds.
    let o = Command::new(&python).args([concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/analysis.py"), "returns", run.join("export").to_str().unwrap(), "--episodes", "2", "--seed", "5", "--out", "py_returns.json"]).current_dir(d.path()).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let py: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("py_returns.json")).unwrap()).unwrap();
    assert_eq!(py["returns"], returns[0]);

    // Candidate models leave as TorchScript too: the module steps exactly like the Rust model.
    for set in ["models", "random_models"] {
        for i in 0..2 {
            assert!(run.join(format!("export/{set}/model_00{i}.pt")).exists(), "{set} {i}");
        }
    }
    let models = redm::rehearsal::load_candidates(run, &cfg, redm::rehearsal::CandidateSet::Generated, tch::Device::Cpu).unwrap();
    let module = tch::CModule::load(run.join("export/models/model_001.pt")).unwrap();
    let (s, a, eps) = (tch::Tensor::randn([6, 4], (tch::Kind::Float, tch::Device::Cpu)) * 0.1, tch::Tensor::randn([6, 1], (tch::Kind::Float, tch::Device::Cpu)), tch::Tensor::randn([6, 4], (tch::Kind::Float, tch::Device::Cpu)));
    let out = tch::no_grad(|| module.forward_ts(&[&s, &a, &eps]).unwrap());
    let task = redm::tasks::Task::InvertedPendulum;
    let next = tch::no_grad(|| task.clip_to_bounds(&models[1].step_with_noise(&s, &a, &eps).select(0, 0)));
    assert!(bool::try_from(out.narrow(1, 0, 4).allclose(&next, 1e-6, 1e-6, false)).unwrap());
    let done = task.terminal(&next).to_kind(tch::Kind::Float);
    assert!(bool::try_from(out.select(1, 5).eq_tensor(&done).all()).unwrap());
    assert!(bool::try_from(out.select(1, 4).eq_tensor(&task.reward(&s, &a, &next)).all()).unwrap());

    // Figures 4 and 5 from the exports.
    let o = Command::new(&python).args([concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/analysis.py"), "figures", run.to_str().unwrap(), "--steps", "15"]).current_dir(d.path()).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    for f in ["plots/figure4_rollouts.png", "plots/figure5_tsne.png", "plots/analysis.json"] {
        assert!(run.join(f).exists(), "{f} missing");
    }

    // r^e of the real env and of each exported candidate from the same rehearsal starts.
    let o = Command::new(&python).args([concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/analysis.py"), "eligibility", run.to_str().unwrap(), "--starts", "4", "--out", "elig.json"]).current_dir(d.path()).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let e: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("elig.json")).unwrap()).unwrap();
    assert_eq!(e["candidates"].as_array().unwrap().len(), models.len());
    // InvertedPendulum's reward is 1 per surviving step: every r^e lies in [0, Σ γ^t].
    let top: f64 = (0..cfg.redm.planner_horizon).map(|t| cfg.redm.planner_gamma.powi(t as i32)).sum();
    for v in std::iter::once(&e["real"]).chain(e["candidates"].as_array().unwrap()) {
        let re = v["re_mean"].as_f64().unwrap();
        assert!((0.0..=top + 1e-9).contains(&re), "{v}");
    }

    // A corrupt checkpoint is refused with its name, never restarted from scratch.
    std::fs::write(run.join("checkpoints/policy.safetensors"), b"not a checkpoint").unwrap();
    let mut args = vec!["train", "--resume", run.to_str().unwrap(), "--set", "redm.e_total=3"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(!o.status.success());
    assert!(text(&o).contains("policy.safetensors"), "{}", text(&o));
}

/// SIGKILL in the middle of training, then `--resume`: the run completes, every iteration is
/// logged exactly once, and a resume under another architecture is refused with the keys named.
/// The eligibility analysis branches the real env from observed states: putting an env in the
/// state it observed and stepping it must give what the env itself gave, for every classic task.
#[test]
fn analysis_puts_real_envs_in_observed_states() {
    let python = redm::gym::venv_python().unwrap();
    let code = r#"
import sys, numpy as np
sys.path.insert(0, sys.argv[1])
import analysis, redm_envs
for task, env_id in [("inverted-pendulum", "redm/InvertedPendulum-v5"), ("mountain-car", "redm/MountainCarContinuous-v0"), ("acrobot", "redm/AcrobotContinuous-v1")]:
    env, twin = redm_envs.make(env_id), redm_envs.make(env_id)
    obs, _ = env.reset(seed=3); twin.reset(seed=4)
    rng = np.random.default_rng(0)
    for t in range(15):
        a = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        analysis.set_real_state(twin, task, obs)
        want, _, term, _, _ = redm_envs.step(env, a)
        got, _, _, _, _ = redm_envs.step(twin, a)
        assert np.allclose(got, want, atol=1e-4), (task, t, got, want)
        obs = want
        if term:
            break
print("ok")
"#;
    let o = Command::new(&python).args(["-c", code, concat!(env!("CARGO_MANIFEST_DIR"), "/scripts")]).output().unwrap();
    assert!(o.status.success() && text(&o).contains("ok"), "{}", text(&o));
}

#[test]
fn killed_run_resumes_with_its_history() {
    let d = tempfile::tempdir().unwrap();
    let mut args = vec!["train", "--task", "inverted-pendulum", "--seed", "2", "--set", "redm.e_total=4"];
    args.extend(TINY);
    let mut child = Command::new(env!("CARGO_BIN_EXE_redm")).args(&args).current_dir(d.path()).spawn().unwrap();
    let run = common::wait_for_checkpoint(&d.path().join("runs/inverted-pendulum/redm"), 1, 20);
    // Somewhere inside iteration 2.
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be killed");
    child.kill().unwrap();
    child.wait().unwrap();

    let mut wrong = vec!["train", "--resume", run.to_str().unwrap(), "--set", "sac.hidden=[32,32]"];
    wrong.extend(TINY);
    let before = std::fs::read(run.join("config.toml")).unwrap();
    let o = redm(&wrong, d.path());
    assert!(!o.status.success() && text(&o).contains("sac.hidden"), "{}", text(&o));
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), before, "a refused resume rewrote config.toml");

    let mut args = vec!["train", "--resume", run.to_str().unwrap()];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(run.join("iteration.csv")).unwrap();
    let iterations: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(iterations, ["1", "2", "3", "4"]);
    let jsonl = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(jsonl.lines().filter(|l| l.contains("\"stream\":\"iteration\"")).count(), 4);
    let state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/state.json")).unwrap()).unwrap();
    assert_eq!(state["format"], 1);
    assert_eq!(state["architecture"]["sac.hidden"], serde_json::json!([256, 256]));
}

/// Stopping after iteration 1 and resuming gives the run that never stopped: the same metrics of
/// iteration 2 and the same policy, networks and optimiser state alike (the checkpoint holds the
/// policy's Adam moments and the replay buffer; every iteration reseeds).
#[test]
fn resumed_run_continues_exactly() {
    let d = tempfile::tempdir().unwrap();
    let train = |cwd: &Path, extra: &[&str]| {
        std::fs::create_dir_all(cwd).unwrap();
        let mut args = extra.to_vec();
        args.extend(["--threads", "1"]);
        args.extend(TINY);
        let o = redm(&args, cwd);
        assert!(o.status.success(), "{}", text(&o));
    };
    let first = ["train", "--task", "inverted-pendulum", "--seed", "4"];
    let (straight, stopped) = (d.path().join("straight"), d.path().join("stopped"));
    train(&straight, &[&first[..], &["--set", "redm.e_total=2"]].concat());
    train(&stopped, &[&first[..], &["--set", "redm.e_total=1"]].concat());
    let run_of = |cwd: &Path| std::fs::read_dir(cwd.join("runs/inverted-pendulum/redm")).unwrap().next().unwrap().unwrap().path();
    let (a, b) = (run_of(&straight), run_of(&stopped));
    assert!(b.join("checkpoints/buffer.safetensors").exists());
    train(&stopped, &["train", "--resume", b.to_str().unwrap(), "--set", "redm.e_total=2"]);

    let rows = |run: &Path| common::last_row_without_timing(&run.join("iteration.csv"));
    assert_eq!(rows(&a), rows(&b), "iteration 2 of the resumed run differs from the uninterrupted one");
    common::assert_same_policy(&a, &b);
}

/// `redm finetune` continues SAC on a rehearsed policy with real episodes (mixed with rehearsal
/// rollouts here), records its parent and exports the result; the quick Figure 3 experiment runs.
#[test]
fn finetune_continues_a_rehearsed_policy() {
    let d = tempfile::tempdir().unwrap();
    let mut args = vec!["train", "--task", "inverted-pendulum", "--seed", "3", "--set", "redm.e_total=1"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let run = std::fs::read_dir(d.path().join("runs/inverted-pendulum/redm")).unwrap().next().unwrap().unwrap().path();
    let o = redm(&["finetune", run.to_str().unwrap(), "--param", "1.5", "--episodes", "2", "--set", "finetune.eval_at=[0,2]", "--set", "finetune.updates_per_step=2", "--set", "finetune.model_rollouts_per_episode=4", "--set", "eval.episodes=1", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let ft = std::fs::read_dir(d.path().join("runs/inverted-pendulum/finetune")).unwrap().next().unwrap().unwrap().path();
    let csv = std::fs::read_to_string(ft.join("finetune.csv")).unwrap();
    let episodes: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(episodes, ["0", "2"], "{csv}");
    assert!(std::fs::read_to_string(ft.join("parent.json")).unwrap().contains(run.file_name().unwrap().to_str().unwrap()));
    assert!(ft.join("export/policy.pt").exists());
    assert!(ft.join("config.toml").exists() && std::fs::read_to_string(ft.join("config.toml")).unwrap().contains("param = 1.5"));
    // The weights moved.
    let cfg = redm::config::Config::load(Some(&run.join("config.toml")), &[]).unwrap();
    let load = |p: &Path| {
        let mut sac = redm::rehearsal::new_policy(&cfg, tch::Device::Cpu).unwrap();
        sac.load(&p.join("checkpoints/policy.safetensors")).unwrap();
        let win = redm::encoder::ContextWindow::new(1, sac.context_len, 9, tch::Device::Cpu);
        sac.act(&tch::Tensor::zeros([1, 4], (tch::Kind::Float, tch::Device::Cpu)), Some((&win.window, &win.valid)), true)
    };
    let (before, after) = (load(&run), load(&ft));
    assert!(f64::try_from((before - after).abs().sum(tch::Kind::Float)).unwrap() > 0.0);
    // Another task than the run's is refused with the run named.
    let o = redm(&["finetune", run.to_str().unwrap(), "--task", "mountain-car", "--quiet"], d.path());
    assert!(!o.status.success() && text(&o).contains("inverted-pendulum"), "{}", text(&o));

    // --scratch trains the same architecture from a fresh init into --run-dir: the same episode
    // and updates from the rehearsed weights end elsewhere.
    let tune = |name: &str, scratch: bool| {
        let dir = d.path().join(name);
        let mut args = vec!["finetune", run.to_str().unwrap(), "--run-dir", dir.to_str().unwrap(), "--episodes", "1", "--set", "finetune.eval_at=[1]", "--set", "finetune.updates_per_step=1", "--set", "eval.episodes=1", "--quiet"];
        if scratch {
            args.push("--scratch");
        }
        let o = redm(&args, d.path());
        assert!(o.status.success(), "{}", text(&o));
        dir
    };
    let (scratch, tuned) = (tune("scratch", true), tune("tuned", false));
    assert!(std::fs::read_to_string(scratch.join("parent.json")).unwrap().contains("\"scratch\": true"));
    assert!(std::fs::read_to_string(tuned.join("parent.json")).unwrap().contains("\"scratch\": false"));
    assert!(f64::try_from((load(&tuned) - load(&scratch)).abs().sum(tch::Kind::Float)).unwrap() > 0.0);
    // A fresh policy with standardised context features fits them to its own first data.
    let fitted = d.path().join("scratch_standardized");
    let o = redm(&["finetune", run.to_str().unwrap(), "--scratch", "--run-dir", fitted.to_str().unwrap(), "--episodes", "1", "--set", "encoder.standardize_inputs=true", "--set", "finetune.eval_at=[1]", "--set", "finetune.updates_per_step=1", "--set", "eval.episodes=1", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let weights = tch::Tensor::read_safetensors(fitted.join("checkpoints/policy.safetensors")).unwrap();
    let std = &weights.iter().find(|(k, _)| k == "critic.encoder.input_std").unwrap().1;
    assert!(f64::try_from((std - 1.0).abs().max()).unwrap() > 0.1, "{std:?}");

    // The quick Figure 3 table; its fine-tuning runs are `redm finetune` jobs, so two at a time
    // give the same table, and a resumed table keeps the finished ones.
    let table = |extra: &[&str]| {
        let root = d.path().join("runs/inverted-pendulum/experiment-finetune");
        let before: Vec<_> = std::fs::read_dir(&root).map(|r| r.map(|e| e.unwrap().path()).collect()).unwrap_or_default();
        let o = redm(&[&["experiment", "finetune", "--quick", "--from", run.to_str().unwrap(), "--quiet", "--threads", "1"], extra].concat(), d.path());
        assert!(o.status.success(), "{}", text(&o));
        let exp = match extra.iter().position(|a| *a == "--resume") {
            Some(i) => std::path::PathBuf::from(extra[i + 1]),
            None => std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).find(|p| !before.contains(p)).unwrap(),
        };
        (std::fs::read_to_string(exp.join("finetune.csv")).unwrap(), exp, text(&o))
    };
    let (one, exp, _) = table(&[]);
    assert_eq!(one.lines().count(), 1 + 2 * 3, "{one}");
    assert!(exp.join("summary.md").exists() && exp.join("plots/figure3_finetune.png").exists());
    let (two, exp, _) = table(&["--jobs", "2"]);
    assert_eq!(one, two);
    let tuned = exp.join("gravity_scale_1/scratch/seed_0");
    assert!(tuned.join("points.json").exists() && tuned.join("train.log").exists());
    std::fs::remove_file(tuned.join("job.json")).unwrap();
    let (resumed, _, out) = table(&["--resume", exp.to_str().unwrap()]);
    assert_eq!(one, resumed);
    assert!(out.contains("redm seed 0: finished before, kept") && out.contains("scratch seed 0: nothing to continue, starts again"), "{out}");
    // A finished run is kept only for the rehearsed run it was tuned from.
    let o = redm(&["experiment", "finetune", "--quick", "--from", scratch.to_str().unwrap(), "--quiet", "--threads", "1", "--resume", exp.to_str().unwrap()], d.path());
    assert!(!o.status.success() && text(&o).contains("finished as `redm finetune"), "{}", text(&o));
}

#[test]
fn quick_zero_data_experiment_writes_table_and_figures() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["experiment", "zero-data", "--task", "inverted-pendulum", "--quick", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let exp: Vec<_> = std::fs::read_dir(d.path().join("runs/inverted-pendulum/experiment-zero-data")).unwrap().map(|e| e.unwrap().path()).collect();
    let exp = &exp[0];
    let csv = std::fs::read_to_string(exp.join("zero_data.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5, "{csv}");
    // With one seed the paired count is whether that seed's return is above its random episodes'.
    for l in csv.lines().skip(1) {
        let c: Vec<&str> = l.split(',').collect();
        let (redm, random, above, per_seed) = (c[2].parse::<f64>().unwrap(), c[4].parse::<f64>().unwrap(), c[9], c[11]);
        assert_eq!(above, if redm > random { "1" } else { "0" }, "{l}");
        assert!((per_seed.parse::<f64>().unwrap() - redm).abs() < 0.05, "{l}");
    }
    for f in ["summary.md", "plots/figure1_relative_performance.png", "plots/figure2_min_model_error.png", "plots/figure11_learning_curves.png"] {
        assert!(exp.join(f).exists(), "{f} missing");
    }
    // The five experts are cached: a second table reads them back instead of training them.
    let cache = d.path().join("runs/inverted-pendulum/expert-cache");
    assert_eq!(std::fs::read_dir(&cache).unwrap().count(), 5);
    // ... also when the second one trains with a config file of the user's (`--config`).
    let shipped = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/inverted_pendulum.toml")).unwrap();
    let mine = shipped.replace("lambda = 0.2\n", "lambda = 0.125\n");
    assert_ne!(mine, shipped);
    std::fs::write(d.path().join("mine.toml"), mine).unwrap();
    let o = redm(&["experiment", "zero-data", "--config", "mine.toml", "--quick", "--quiet", "--set", "redm.e_total=1"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(text(&o).matches("expert-cache").count(), 5, "{}", text(&o));
    let second = std::fs::read_dir(d.path().join("runs/inverted-pendulum/experiment-zero-data")).unwrap().map(|e| e.unwrap().path()).find(|p| p != exp).unwrap();
    assert!(!second.join("inverted-pendulum/expert_1").exists());
    let used = std::fs::read_to_string(second.join("inverted-pendulum/seed_0/config.toml")).unwrap();
    assert!(used.contains("lambda = 0.125") && used.contains("e_total = 1"), "{used}");
    assert!(std::fs::read_to_string(second.join("summary.md")).unwrap().contains("mine.toml"));
    let expert_col = |csv: &str| -> Vec<String> { csv.lines().skip(1).map(|l| l.split(',').nth(6).unwrap().to_string()).collect() };
    assert_eq!(expert_col(&csv), expert_col(&std::fs::read_to_string(second.join("zero_data.csv")).unwrap()));
    // One file per task: each task trains with its own file, in the files' order, and each task's
    // experts are those of its file's table alone (the pendulum's come from the cache again).
    std::fs::write(d.path().join("acro.toml"), "[run]\ntask = \"acrobot\"\n\n[redm]\nlambda = 0.375\n").unwrap();
    let o = redm(&["experiment", "zero-data", "--config", "acro.toml", "--config", "mine.toml", "--quick", "--quiet", "--set", "redm.e_total=1"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(text(&o).matches("inverted-pendulum/expert-cache").count(), 5, "{}", text(&o));
    let third = std::fs::read_dir(d.path().join("runs/acrobot/experiment-zero-data")).unwrap().next().unwrap().unwrap().path();
    let used = |task: &str| std::fs::read_to_string(third.join(task).join("seed_0/config.toml")).unwrap();
    assert!(used("acrobot").contains("lambda = 0.375") && used("acrobot").contains("task = \"acrobot\""), "{}", used("acrobot"));
    assert!(used("inverted-pendulum").contains("lambda = 0.125") && used("inverted-pendulum").contains("e_total = 1"), "{}", used("inverted-pendulum"));
    let table = std::fs::read_to_string(third.join("zero_data.csv")).unwrap();
    let tasks: Vec<&str> = table.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(tasks, [["acrobot"; 5], ["inverted-pendulum"; 5]].concat(), "{table}");
    assert_eq!(expert_col(&csv), expert_col(&table)[5..]);
    // The relative score is left out where the expert (Acrobot's is PPO's, here 1000 steps) is not
    // above the random policy: there is nothing to score against.
    for l in table.lines().skip(1) {
        let c: Vec<&str> = l.split(',').collect();
        let (random, random_std, expert, rel) = (c[4].parse::<f64>().unwrap(), c[5].parse::<f64>().unwrap(), c[6].parse::<f64>().unwrap(), c[7].parse::<f64>().unwrap());
        let se = random_std / (c[10].split(';').count() as f64).sqrt();
        assert_eq!(rel.is_nan(), expert <= random + 2.0 * se, "{l}");
    }
    let record: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(third.join("acrobot/expert_0.2/job.json")).unwrap()).unwrap();
    assert!(record["args"].to_string().contains(r#""--learner","ppo""#), "{record}");
    let summary = std::fs::read_to_string(third.join("summary.md")).unwrap();
    assert!(summary.contains("`acro.toml`, `mine.toml`"), "{summary}");
}

/// `--jobs 2` trains the seeds' runs side by side as separate `redm train` processes: the table
/// is the one `--jobs 1` writes, and every run directory is a complete `redm train` run. A killed
/// experiment continued with `--resume` writes that table too.
#[test]
fn zero_data_runs_side_by_side_or_resumed_give_the_table_of_one_at_a_time() {
    let d = tempfile::tempdir().unwrap();
    let table = |jobs: &str| {
        let before: Vec<_> = std::fs::read_dir(d.path().join("runs/inverted-pendulum/experiment-zero-data")).map(|r| r.map(|e| e.unwrap().path()).collect()).unwrap_or_default();
        let o = redm(&["experiment", "zero-data", "--task", "inverted-pendulum", "--quick", "--quiet", "--seeds", "0,1", "--threads", "1", "--jobs", jobs], d.path());
        assert!(o.status.success(), "{}", text(&o));
        let exp = std::fs::read_dir(d.path().join("runs/inverted-pendulum/experiment-zero-data")).unwrap().map(|e| e.unwrap().path()).find(|p| !before.contains(p)).unwrap();
        (std::fs::read_to_string(exp.join("zero_data.csv")).unwrap(), exp)
    };
    let (one, _) = table("1");
    let (two, exp) = table("2");
    assert_eq!(one, two);
    assert!(one.lines().skip(1).all(|l| l.split(',').nth(10) == Some("0;1")), "{one}");
    let run = exp.join("inverted-pendulum/seed_1");
    for f in ["train.log", "run.json", "iteration.csv", "checkpoints/policy.safetensors", "export/policy.pt"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    // A directory that holds a run is not overwritten.
    let o = redm(&["train", "--task", "inverted-pendulum", "--run-dir", run.to_str().unwrap(), "--quiet"], d.path());
    assert!(!o.status.success() && text(&o).contains("already holds a run"), "{}", text(&o));
    // A run that fails names itself and shows the end of its log: here the runs cannot start
    // Python (the experiment itself needs it only after training).
    let o = Command::new(env!("CARGO_BIN_EXE_redm"))
        .args(["experiment", "zero-data", "--task", "inverted-pendulum", "--quick", "--quiet", "--seeds", "0,1", "--jobs", "2"])
        .current_dir(d.path())
        .env("PYTHONHOME", "/nonexistent")
        .output()
        .unwrap();
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("zero-data inverted-pendulum seed ") && text(&o).contains("train.log"), "{}", text(&o));

    // A job dies with its experiment (parent-death signal): left alone, this one would train 100
    // iterations.
    let mut child = Command::new(env!("CARGO_BIN_EXE_redm"))
        .args(["experiment", "zero-data", "--task", "inverted-pendulum", "--quick", "--quiet", "--seeds", "0", "--threads", "1", "--set", "redm.e_total=100", "--set", "run.runs_dir=orphan"])
        .current_dir(d.path())
        .spawn()
        .unwrap();
    let job_alive = || std::fs::read_dir("/proc").unwrap().filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok()).any(|c| String::from_utf8_lossy(&c).contains("orphan/inverted-pendulum/experiment-zero-data"));
    let start = std::time::Instant::now();
    while !job_alive() {
        assert!(start.elapsed().as_secs() < 60, "the job did not start");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let start = std::time::Instant::now();
    while job_alive() {
        assert!(start.elapsed().as_millis() < 2000, "the job outlived its experiment");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }

    // Killed (the experiment and its runs) inside seed 1's second iteration, then `--resume` two
    // at a time: seed 0 is kept, seed 1 continues, the table is the uninterrupted one, and the
    // killed run logs each iteration once.
    let args = ["experiment", "zero-data", "--task", "inverted-pendulum", "--quick", "--quiet", "--seeds", "0,1", "--threads", "1", "--set", "run.runs_dir=killed"];
    let mut child = Command::new(env!("CARGO_BIN_EXE_redm")).args(args).current_dir(d.path()).process_group(0).spawn().unwrap();
    let root = d.path().join("killed/inverted-pendulum/experiment-zero-data");
    let start = std::time::Instant::now();
    let exp = loop {
        let exp = std::fs::read_dir(&root).ok().and_then(|mut e| e.next()).map(|e| e.unwrap().path());
        if let Some(exp) = exp.filter(|e| std::fs::read_to_string(e.join("inverted-pendulum/seed_1/checkpoints/state.json")).is_ok_and(|t| t.contains("\"iterations\": 1"))) {
            break exp;
        }
        assert!(start.elapsed().as_secs() < 300, "no checkpoint of seed 1 after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let seed_1 = exp.join("inverted-pendulum/seed_1");
    // While it runs, a second `redm experiment` on its directory is kept out by the lock.
    let locked = redm(&[&args[..], &["--resume", exp.to_str().unwrap()]].concat(), d.path());
    assert!(!locked.status.success() && text(&locked).contains("another `redm experiment` is running this experiment"), "{}", text(&locked));
    assert!(child.try_wait().unwrap().is_none(), "the experiment finished before it could be killed");
    assert!(Command::new("kill").args(["-KILL", "--", &format!("-{}", child.id())]).status().unwrap().success());
    child.wait().unwrap();
    assert!(!seed_1.join("job.json").exists() && !exp.join("zero_data.csv").exists());
    let wrong = redm(&[&args[..], &["--resume", exp.to_str().unwrap(), "--set", "redm.e_total=3"]].concat(), d.path());
    assert!(!wrong.status.success() && text(&wrong).contains("redm.e_total: 2 -> 3"), "{}", text(&wrong));
    let o = redm(&[&args[..], &["--resume", exp.to_str().unwrap(), "--jobs", "2"]].concat(), d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("seed 0: finished before, kept") && text(&o).contains("seed 1: resumes from its last checkpoint"), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(exp.join("zero_data.csv")).unwrap(), one);
    assert_eq!(common::csv_column(&seed_1.join("iteration.csv"), "iteration"), ["1", "2"]);
    assert!(std::fs::read_to_string(seed_1.join("train.log")).unwrap().contains("resuming"));
    let summary = std::fs::read_to_string(exp.join("summary.md")).unwrap();
    assert!(summary.lines().any(|l| l.starts_with("| inverted-pendulum | 1 | ") && l.contains("(resumed: its last attempt)")), "{summary}");
    let command = summary.lines().last().unwrap();
    assert!(command.contains(&format!("--resume {} --jobs 2`, continuing `redm {}` (started ", exp.display(), args.join(" "))), "{command}");
}

/// `final_policy = best-in-candidates` ends the run with the snapshot that scores best on the final
/// candidate set, in the checkpoint and in the export.
#[test]
fn best_in_candidates_keeps_the_best_scoring_snapshot() {
    let d = tempfile::tempdir().unwrap();
    let mut args = vec!["train", "--task", "mountain-car", "--seed", "3", "--set", "redm.e_total=3", "--set", "redm.final_policy=best-in-candidates", "--set", "redm.eval_every=0"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let run = std::fs::read_dir(d.path().join("runs/mountain-car/redm")).unwrap().next().unwrap().unwrap().path();
    let scores: Vec<f64> = common::csv_column(&run.join("selection.csv"), "final_set_return_mean").iter().map(|v| v.parse().unwrap()).collect();
    assert_eq!(scores.len(), 3, "{scores:?}");
    let best = (0..3).max_by(|&i, &j| scores[i].total_cmp(&scores[j])).unwrap() + 1;
    let policy = std::fs::read(run.join("checkpoints/policy.safetensors")).unwrap();
    assert_eq!(policy, std::fs::read(run.join(format!("checkpoints/snapshots/policy_{best:03}.safetensors"))).unwrap(), "selected {best} of {scores:?}");
    assert!(run.join("export/policy.pt").exists());
    // The run's curves per iteration, drawn from its metrics; without real-env evaluation
    // (eval_every = 0) there is no real return and no model error to draw.
    let spec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("plots/returns.json")).unwrap()).unwrap();
    assert_eq!(spec["series"][1]["x"], serde_json::json!([1.0, 2.0, 3.0]), "{spec}");
    assert_eq!(spec["series"][0]["x"], serde_json::json!([]), "{spec}");
    assert!(run.join("plots/returns.png").exists() && !run.join("plots/min_model_error.png").exists());
}

/// A run whose critics diverge (an absurd learning rate) stops at the iteration where the loss
/// turned NaN, naming it, and logs nothing of that iteration.
#[test]
fn a_diverged_run_stops_naming_its_iteration() {
    let d = tempfile::tempdir().unwrap();
    let mut args = vec!["train", "--task", "inverted-pendulum", "--seed", "3", "--set", "redm.e_total=2", "--set", "sac.q_lr=1e38", "--run-dir", "nan"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(!o.status.success() && text(&o).contains("iteration 1: critic_loss = NaN: the training diverged"), "{}", text(&o));
    assert!(!d.path().join("nan/iteration.csv").exists());
}
