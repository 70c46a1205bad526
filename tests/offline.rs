//! ReDM-o and the offline baselines through the binary on tiny settings: `redm collect` makes the
//! data, `redm train --dataset` runs each algorithm end to end, bad data is refused with the file
//! named, and the quick limited-data experiment writes its table. Pipeline checks, not scores.

mod common;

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
    // One LibTorch thread: the runs compared bit for bit below must not depend on how a loaded
    // machine splits multi-threaded reductions (seen once: 1e-7 apart with the default 2).
    "--threads", "1",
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
        // Each epoch says where its time went; only ReDM-o generates (here at epoch 1 and 2).
        let seconds = |c: &str| -> Vec<f64> { common::csv_column(&run.join("epoch.csv"), c).iter().map(|v| v.parse().unwrap()).collect() };
        assert!(seconds("rollout_seconds").iter().chain(&seconds("update_seconds")).all(|&t| t > 0.0), "{algo}: {csv}");
        assert!(seconds("gen_seconds").iter().all(|&t| (t > 0.0) == (algo == "redm-o")), "{algo}: {csv}");
        assert!(run.join("export/policy.pt").exists() && run.join("dynamics.csv").exists());
        // Its curves are drawn from the metrics: both series, one point per epoch in the models.
        let spec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("plots/returns.json")).unwrap()).unwrap();
        assert!(run.join("plots/returns.png").exists() && spec["series"][1]["y"].as_array().unwrap().len() == 2, "{algo}: {spec}");
        // The ensemble fit logs every epoch as it goes (dynamics.max_epochs = 2 here).
        let epochs = std::fs::read_to_string(run.join("dynamics_epoch.csv")).unwrap();
        assert_eq!(epochs.lines().count(), 3, "{algo}: {epochs}");
        assert!(epochs.lines().next().unwrap().contains("holdout_mse_median"), "{epochs}");
        // MAPLE's 20 / 14 ensemble for the context-policy algorithms, OfflineRL-Kit's 7 / 5 for MOPO.
        let jsonl = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        let fit: serde_json::Value = serde_json::from_str(jsonl.lines().find(|l| l.contains("\"stream\":\"dynamics\"")).unwrap()).unwrap();
        assert_eq!(fit["elites"].as_array().unwrap().len(), if algo == "mopo" { 5 } else { 14 }, "{algo}: {fit}");
        let models = std::fs::read_dir(run.join("checkpoints/models")).unwrap().count();
        // The elites form one set; ReDM-o adds one generated candidate per epoch here.
        assert_eq!(models, if algo == "redm-o" { 3 } else { 1 }, "{algo}");
        assert_eq!(run.join("generation.csv").exists(), algo == "redm-o");
        if algo == "redm-o" {
            // Each candidate's pre-fit reports its epochs: here capped at offline.pretrain_epochs = 1.
            let pretrain = common::csv_column(&run.join("generation.csv"), "pretrain_epochs");
            assert!(!pretrain.is_empty() && pretrain.iter().all(|e| e == "1"), "{pretrain:?}");
        }
        assert_eq!(run.join("planner").exists(), algo == "redm-o");
        // `redm eval` rebuilds the run's own learner (plain SAC for MOPO) from its directory.
        let o = redm(&["eval", "--policy", run.to_str().unwrap(), "--task", "inverted-pendulum", "--episodes", "1", "--quiet"], d.path());
        assert!(o.status.success(), "{algo}: {}", text(&o));
    }
    // MAPLE reused the ensemble ReDM-o fitted (same data, seed, 20 / 14 ensemble); MOPO's 7 / 5
    // is another entry.
    let record = |algo: &str, root: &str| -> serde_json::Value {
        let run = std::fs::read_dir(d.path().join(format!("{root}/inverted-pendulum/{algo}"))).unwrap().map(|e| e.unwrap().path()).max().unwrap();
        let jsonl = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        serde_json::from_str(jsonl.lines().find(|l| l.contains("\"stream\":\"dynamics\"")).unwrap()).unwrap()
    };
    assert_eq!((record("redm-o", "runs")["cache"].as_str(), record("maple", "runs")["cache"].as_str(), record("mopo", "runs")["cache"].as_str()), (Some("miss"), Some("hit"), Some("miss")));
    // ... and that changed nothing: MAPLE fitting its own ensemble trains the same policy.
    let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", "maple", "--set", "offline.ensemble_cache=false", "--set", "run.runs_dir=fitted"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(record("maple", "fitted")["cache"], "off");
    let epochs = |root: &str| -> Vec<String> {
        let run = std::fs::read_dir(d.path().join(format!("{root}/inverted-pendulum/maple"))).unwrap().map(|e| e.unwrap().path()).max().unwrap();
        let csv = std::fs::read_to_string(run.join("epoch.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let keep: Vec<usize> = (0..header.len()).filter(|&i| !common::is_timing(header[i])).collect();
        csv.lines().map(|l| keep.iter().map(|&i| l.split(',').nth(i).unwrap_or("").to_string()).collect::<Vec<_>>().join(",")).collect()
    };
    assert_eq!(epochs("runs"), epochs("fitted"));
    // A damaged entry is reported and fitted again.
    let cache = d.path().join("runs/inverted-pendulum/ensemble-cache");
    for e in std::fs::read_dir(&cache).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "safetensors") {
            std::fs::write(&p, b"not a safetensors file").unwrap();
        }
    }
    let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", "maple"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success() && text(&o).contains("ensemble-cache") && text(&o).contains("fitting the ensemble again"), "{}", text(&o));
    assert_eq!(record("maple", "runs")["cache"], "miss");
    // TD3+BC through the same entry: evaluated every epoch, and `redm eval` of its directory
    // replays the last evaluation exactly (same episodes: seed + 10000).
    let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", "td3bc"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "td3bc: {}", text(&o));
    let run = std::fs::read_dir(d.path().join("runs/inverted-pendulum/td3bc")).unwrap().next().unwrap().unwrap().path();
    assert!(run.join("checkpoints/td3bc.safetensors").exists());
    let evals = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    assert_eq!(evals.lines().count(), 3, "{evals}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["updates"], 10);
    let out = d.path().join("td3bc_eval.json");
    let o = redm(&["eval", "--policy", run.to_str().unwrap(), "--task", "inverted-pendulum", "--episodes", "1", "--seed", "10000", "--out", out.to_str().unwrap(), "--quiet"], d.path());
    assert!(o.status.success(), "td3bc eval: {}", text(&o));
    let replay: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(replay["result"]["mean"], report["final_eval_mean"], "{replay} vs {report}");
    let o = redm(&["export", run.to_str().unwrap()], d.path());
    assert!(!o.status.success() && text(&o).contains("TD3+BC"), "{}", text(&o));
    // More elites than members is refused with both keys named.
    let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", "maple", "--set", "offline.maple_elites=21"];
    args.extend(TINY);
    let o = redm(&args, d.path());
    assert!(!o.status.success() && text(&o).contains("offline.maple_elites") && text(&o).contains("offline.maple_members"), "{}", text(&o));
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
    // Rows can be chosen: one size and two algorithms make a two-row table.
    let o = redm(&["experiment", "limited-data", "--task", "hopper", "--quick", "--quiet", "--sizes", "300", "--algos", "td3bc,mopo", "--set", "run.runs_dir=rows"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let exp = std::fs::read_dir(d.path().join("rows/hopper/experiment-limited-data")).unwrap().next().unwrap().unwrap().path();
    let csv = std::fs::read_to_string(exp.join("limited_data.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 2, "{csv}");
    assert!(rows[0].starts_with("hopper,random,300,td3bc,") && rows[1].starts_with("hopper,random,300,mopo,"), "{csv}");
    // `--resume` as if killed after the two runs' last epochs but before they were marked
    // finished: the data is kept, MOPO resumes from its checkpoint (its last epoch's, so nothing is
    // left to train; a run killed mid-way resumes as `killed_offline_run_resumes_with_its_history`
    // checks), TD3+BC (no per-epoch checkpoint) trains again, and the table is the same.
    let rows_args = ["experiment", "limited-data", "--task", "hopper", "--quick", "--quiet", "--sizes", "300", "--algos", "td3bc,mopo", "--set", "run.runs_dir=rows", "--resume", exp.to_str().unwrap()];
    for algo in ["td3bc", "mopo"] {
        std::fs::remove_file(exp.join(format!("hopper-random-300/{algo}/seed_0/job.json"))).unwrap();
    }
    let o = redm(&rows_args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    for said in ["hopper random data: collected before", "td3bc seed 0: nothing to continue, starts again", "mopo seed 0: resumes from its last checkpoint"] {
        assert!(text(&o).contains(said), "{said}: {}", text(&o));
    }
    assert_eq!(std::fs::read_to_string(exp.join("limited_data.csv")).unwrap(), csv);
    // A finished run is kept as it is; a resumed one runs with the threads asked for now.
    let td3bc_record = std::fs::read_to_string(exp.join("hopper-random-300/td3bc/seed_0/job.json")).unwrap();
    std::fs::remove_file(exp.join("hopper-random-300/mopo/seed_0/job.json")).unwrap();
    let o = redm(&[&rows_args[..], &["--threads", "1"]].concat(), d.path());
    assert!(o.status.success() && text(&o).contains("td3bc seed 0: finished before, kept"), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(exp.join("hopper-random-300/td3bc/seed_0/job.json")).unwrap(), td3bc_record);
    assert!(std::fs::read_to_string(exp.join("hopper-random-300/mopo/seed_0/config.toml")).unwrap().contains("threads = 1"));
    assert!(std::fs::read_to_string(exp.join("hopper-random-300/mopo/seed_0/job.json")).unwrap().contains("\"threads\": 1"));
    assert_eq!(std::fs::read_to_string(exp.join("limited_data.csv")).unwrap(), csv);
    let o = redm(&["experiment", "mismatch", "--task", "hopper", "--quick", "--quiet", "--resume", exp.to_str().unwrap()], d.path());
    assert!(!o.status.success() && text(&o).contains("the directory of `experiment-limited-data`"), "{}", text(&o));
}

/// SIGKILL in the middle of a ReDM-o run, then `--resume`: the run completes with every epoch and
/// generation logged exactly once and all candidates on disk; another architecture is refused.
#[test]
fn killed_offline_run_resumes_with_its_history() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["collect", "--task", "inverted-pendulum", "--kind", "random", "--out", "ip.hdf5", "--set", "collect.size=1500", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", "ip.hdf5", "--algo", "redm-o"];
    args.extend(TINY);
    args.extend(["--set", "offline.epochs=12", "--set", "offline.generation_interval=2", "--set", "offline.eval_every=5"]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_redm")).args(&args).current_dir(d.path()).spawn().unwrap();
    let run = common::wait_for_checkpoint(&d.path().join("runs/inverted-pendulum/redm-o"), 2, 5);
    assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be killed");
    child.kill().unwrap();
    child.wait().unwrap();

    let o = redm(&["train", "--resume", run.to_str().unwrap(), "--set", "dynamics.hidden=[16,16]", "--quiet"], d.path());
    assert!(!o.status.success() && text(&o).contains("dynamics.hidden"), "{}", text(&o));

    let o = redm(&["train", "--resume", run.to_str().unwrap(), "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    let epochs = common::csv_column(&run.join("epoch.csv"), "epoch");
    assert_eq!(epochs, (1..=12).map(|e| e.to_string()).collect::<Vec<_>>());
    assert_eq!(common::csv_column(&run.join("generation.csv"), "epoch"), ["1", "3", "5", "7", "9", "11"]);
    // epoch.csv has the evaluation columns though epoch 1 is not evaluated: filled at 5, 10, 12.
    let evaluated: Vec<&str> = epochs.iter().zip(common::csv_column(&run.join("epoch.csv"), "real_return_mean")).filter(|(_, r)| !r.is_empty()).map(|(e, _)| e.as_str()).collect();
    assert_eq!(evaluated, ["5", "10", "12"]);
    let jsonl = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(jsonl.lines().filter(|l| l.contains("\"stream\":\"epoch\"")).count(), 12);
    assert_eq!(jsonl.lines().filter(|l| l.contains("\"stream\":\"dynamics\"")).count(), 1, "the ensemble is fitted once");
    // The elites' set and six generated candidates; the planner was trained once.
    assert_eq!(std::fs::read_dir(run.join("checkpoints/models")).unwrap().count(), 7);
    assert_eq!(jsonl.lines().filter(|l| l.contains("\"stream\":\"planner\"")).count(), 1);
    assert!(run.join("export/policy.pt").exists());
}

/// A ReDM-o run stopped after epoch 3 and resumed to epoch 4 ends as the run that never stopped:
/// the same epoch-4 metrics and policy (the checkpoint holds the synthetic-rollout buffer and the
/// optimisers; every epoch reseeds).
#[test]
fn stopped_offline_run_resumes_exactly() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["collect", "--task", "inverted-pendulum", "--kind", "random", "--out", "ip.hdf5", "--set", "collect.size=1500", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let data = d.path().join("ip.hdf5");
    let train = |cwd: &Path, epochs: &str| {
        std::fs::create_dir_all(cwd).unwrap();
        let mut args = vec!["train", "--task", "inverted-pendulum", "--dataset", data.to_str().unwrap(), "--algo", "redm-o", "--seed", "3"];
        args.extend(TINY);
        args.extend(["--set", "offline.generation_interval=2", "--set", "offline.eval_every=2", "--set", epochs]);
        let o = redm(&args, cwd);
        assert!(o.status.success(), "{}", text(&o));
        std::fs::read_dir(cwd.join("runs/inverted-pendulum/redm-o")).unwrap().next().unwrap().unwrap().path()
    };
    let a = train(&d.path().join("straight"), "offline.epochs=4");
    let b = train(&d.path().join("stopped"), "offline.epochs=3");
    let o = redm(&["train", "--resume", b.to_str().unwrap(), "--set", "offline.epochs=4", "--quiet", "--threads", "1"], d.path());
    assert!(o.status.success(), "{}", text(&o));

    let rows = |run: &Path| common::last_row_without_timing(&run.join("epoch.csv"));
    assert_eq!(rows(&a), rows(&b), "epoch 4 of the resumed run differs from the uninterrupted one");
    common::assert_same_policy(&a, &b);
}
