//! ReDM-o and the offline baselines through the binary on tiny settings: `redm collect` makes the
//! data, `redm train --dataset` runs each algorithm end to end, bad data is refused with the file
//! named, and the quick limited-data experiment writes its table. Pipeline checks, not scores.

use std::path::Path;
use std::process::Command;

fn redm(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_redm")).args(args).current_dir(cwd).output().unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

const TINY: &[&str] = &[
    "--set", "offline.epochs=2", "--set", "offline.sac_updates_per_epoch=5", "--set", "offline.eval_every=1", "--set", "offline.generation_interval=1",
    "--set", "offline.planner_steps=50", "--set", "offline.pretrain_epochs=1", "--set", "offline.rollout_batch=16", "--set", "offline.rollout_horizon=4", "--set", "dynamics.max_epochs=2",
    "--set", "redm.e_model=1", "--set", "redm.generation_rollouts=4", "--set", "redm.planner_trajectories=3", "--set", "redm.horizon=4",
    "--set", "eval.episodes=1", "--set", "sac.batch_size=32", "--quiet",
];

#[test]
fn each_offline_algorithm_trains_on_collected_data() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["collect", "--task", "inverted-pendulum", "--kind", "random", "--out", "ip.hdf5", "--set", "collect.size=1500", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    for algo in ["redm-o", "maple", "mopo"] {
        let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", algo];
        args.extend(TINY);
        let o = redm(&args, d.path());
        assert!(o.status.success(), "{algo}: {}", text(&o));
        let run = std::fs::read_dir(d.path().join(format!("runs/inverted-pendulum/{algo}"))).unwrap().next().unwrap().unwrap().path();
        let csv = std::fs::read_to_string(run.join("epoch.csv")).unwrap();
        assert_eq!(csv.lines().count(), 3, "{algo}: {csv}");
        assert!(csv.lines().next().unwrap().contains("real_return_mean"));
        assert!(run.join("export/policy.pt").exists() && run.join("dynamics.csv").exists());
        let models = std::fs::read_dir(run.join("checkpoints/models")).unwrap().count();
        // The elites form one set; ReDM-o adds one generated candidate per epoch here.
        assert_eq!(models, if algo == "redm-o" { 3 } else { 1 }, "{algo}");
        assert_eq!(run.join("generation.csv").exists(), algo == "redm-o");
        assert_eq!(run.join("planner").exists(), algo == "redm-o");
    }
    // Data of another task is refused with the file and the dimensions named.
    let mut args = vec!["train", "--task", "mountain-car", "--dataset", "ip.hdf5"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(!o.status.success());
    let msg = text(&o);
    assert!(msg.contains("ip.hdf5") && msg.contains("observations"), "{msg}");
    assert!(!d.path().join("runs/mountain-car/redm-o").exists() || std::fs::read_dir(d.path().join("runs/mountain-car/redm-o")).unwrap().count() <= 1);
}

#[test]
fn quick_limited_data_experiment_writes_its_table() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["experiment", "limited-data", "--task", "hopper", "--quick", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let exp = std::fs::read_dir(d.path().join("runs/hopper/experiment-limited-data")).unwrap().next().unwrap().unwrap().path();
    let csv = std::fs::read_to_string(exp.join("limited_data.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4, "{csv}");
    for algo in ["redm-o", "maple", "mopo", "td3bc"] {
        assert!(csv.contains(&format!(",{algo},")), "{algo} missing: {csv}");
    }
    assert!(exp.join("summary.md").exists() && exp.join("plots/curve_hopper-random-200.png").exists());
}
