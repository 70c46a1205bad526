//! The `redm` binary end to end: eval through the bridge, config errors before any run dir exists,
//! and the messages a missing venv or policy file gives.

use std::path::Path;
use std::process::Command;

fn redm(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_redm")).args(args).current_dir(cwd).output().unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn eval_random_policy_writes_json_in_run_dir() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out.json");
    let o = redm(
        &["eval", "--task", "mountain-car", "--param", "2.5", "--policy", "random", "--episodes", "2", "--seed", "3", "--quiet", "--out", out.to_str().unwrap()],
        d.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("±"), "{}", text(&o));
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(json["param"], 2.5);
    assert_eq!(json["seed"], 3);
    let returns = json["result"]["returns"].as_array().unwrap();
    assert_eq!(returns.len(), 2);
    // Random play never reaches the goal in 999 steps: return is the action cost alone.
    assert!(returns.iter().all(|r| r.as_f64().unwrap() < 0.0));
    let runs: Vec<_> = std::fs::read_dir(d.path().join("runs/mountain-car/eval")).unwrap().collect();
    assert_eq!(runs.len(), 1);
    let run = runs[0].as_ref().unwrap().path();
    assert!(run.to_string_lossy().ends_with("_s3"));
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("param = 2.5") && config.contains("seed = 3"), "{config}");
    assert!(run.join("eval.json").exists());

    // Same seed, same returns.
    let o2 = redm(&["eval", "--task", "mountain-car", "--param", "2.5", "--episodes", "2", "--seed", "3", "--quiet", "--out", "b.json"], d.path());
    assert!(o2.status.success(), "{}", text(&o2));
    let json2: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("b.json")).unwrap()).unwrap();
    assert_eq!(json["result"]["returns"], json2["result"]["returns"]);
}

#[test]
fn bad_config_fails_before_creating_a_run_dir() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("bad.toml"), "[run]\ntask = \"acrobot\"\n[evall]\nepisodes = 3\n").unwrap();
    let o = redm(&["eval", "--config", "bad.toml"], d.path());
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("bad.toml") && t.contains("evall"), "{t}");
    let o = redm(&["eval", "--set", "eval.episodes=-2"], d.path());
    assert!(!o.status.success());
    assert!(text(&o).contains("eval.episodes"), "{}", text(&o));
    let o = redm(&["eval", "--task", "cartpole"], d.path());
    assert!(!o.status.success());
    assert!(text(&o).contains("--task cartpole"), "{}", text(&o));
    // A seed given twice would be two runs in one directory.
    let o = redm(&["experiment", "zero-data", "--quick", "--seeds", "0,1,0"], d.path());
    assert!(!o.status.success() && text(&o).contains("--seeds 0,1,0: `0` is given twice (item 3)"), "{}", text(&o));
    // Several --config files: one per task, for the experiments that train several tasks only,
    // agreeing on what the experiment shares.
    std::fs::write(d.path().join("ip.toml"), "[run]\ntask = \"inverted-pendulum\"\n").unwrap();
    std::fs::write(d.path().join("ip2.toml"), "[run]\ntask = \"inverted-pendulum\"\n[redm]\nlambda = 0.5\n").unwrap();
    std::fs::write(d.path().join("acro.toml"), "[run]\ntask = \"acrobot\"\n[eval]\nepisodes = 3\n").unwrap();
    for (args, expected) in [
        (&["experiment", "zero-data", "--quick", "--config", "ip.toml", "--config", "ip2.toml"][..], "--config ip.toml and --config ip2.toml both configure task inverted-pendulum"),
        (&["experiment", "zero-data", "--quick", "--config", "ip.toml", "--config", "acro.toml"][..], "--config ip.toml and --config acro.toml set [eval] differently"),
        (&["experiment", "ablation", "--quick", "--config", "ip.toml", "--config", "acro.toml", "--set", "eval.episodes=3"][..], "`ablation` trains one task: give one --config"),
        (&["train", "--config", "ip.toml", "--config", "acro.toml"][..], "--config is given 2 times; only `redm experiment` takes several"),
    ] {
        let o = redm(args, d.path());
        assert!(!o.status.success() && text(&o).contains(expected), "{args:?}: {}", text(&o));
    }
    assert!(!d.path().join("runs").exists());
}

#[test]
fn a_missing_policy_file_is_named_with_where_exports_live() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["eval", "--task", "hopper", "--policy", "run/policy.pt", "--quiet"], d.path());
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("run/policy.pt: no such policy file") && t.contains("export/policy.pt"), "{t}");
    assert!(!d.path().join("runs").exists());
}

#[test]
fn missing_venv_says_how_to_set_up() {
    let d = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_redm"))
        .args(["eval", "--episodes", "1", "--quiet"])
        .env("REDM_VENV", d.path().join("nowhere"))
        .current_dir(d.path())
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("scripts/setup.sh"), "{}", text(&o));
    assert!(!d.path().join("runs").exists());
}

#[test]
fn every_subcommand_documents_its_flags() {
    let d = tempfile::tempdir().unwrap();
    for sub in ["train", "eval", "export", "finetune", "collect", "experiment", "envs", "bench"] {
        let o = redm(&[sub, "--help"], d.path());
        assert!(o.status.success(), "{sub}: {}", text(&o));
        assert!(text(&o).contains("--config"), "{sub}");
    }
    let o = redm(&["envs"], d.path());
    let t = text(&o);
    for name in ["inverted-pendulum", "mountain-car", "acrobot", "halfcheetah", "hopper", "walker2d", "gravity_scale", "coef", "dt"] {
        assert!(t.contains(name), "{name} missing from `redm envs`:\n{t}");
    }
}
