//! `redm bench` end to end with tiny sizes: every benchmark writes JSON with redm's numbers and,
//! where it has one, the reference's and their ratio. No timing is asserted.

use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn redm(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_redm")).args(args).arg("--quiet").current_dir(cwd).output().unwrap()
}

/// Runs `redm bench <args>` in a fresh directory and returns the rows of its `bench_<name>.json`.
fn bench_rows(args: &[&str], name: &str) -> Vec<Value> {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&[&["bench"], args].concat(), d.path());
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{args:?}: {text}");
    let parent = d.path().join("runs/inverted-pendulum").join(format!("bench-{}", name.replace('_', "-")));
    let runs: Vec<_> = std::fs::read_dir(&parent).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(runs[0].join(format!("bench_{name}.json"))).unwrap()).unwrap();
    assert_eq!(json["benchmark"], name);
    assert!(runs[0].join(format!("bench_{name}.md")).exists());
    json["rows"].as_array().unwrap().clone()
}

fn positive(row: &Value, key: &str) -> f64 {
    let v = row[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {row}"));
    assert!(v > 0.0 && v.is_finite(), "{key} = {v} in {row}");
    v
}

/// Both medians and a ratio that is their quotient.
fn compared(row: &Value) {
    let (redm, reference) = (positive(row, "redm_median"), positive(row, "reference_median"));
    assert!((positive(row, "ratio") - redm / reference).abs() < 1e-9 * redm / reference, "{row}");
    assert!(row["reference"].is_string(), "{row}");
}

/// The reference's matrix-product time per call and the speed-up bound it implies.
fn gemm_bounded(row: &Value) {
    let (gemm, total, bound) = (positive(row, "reference_gemm_ms"), positive(row, "reference_ms"), positive(row, "speedup_bound"));
    assert!((bound - total / gemm).abs() < 1e-9 * bound, "{row}");
}

#[test]
fn context_sac_compares_four_configurations() {
    let rows = bench_rows(&["context-sac", "--updates", "2", "--repeats", "1"], "context_sac");
    assert_eq!(rows.len(), 4);
    rows.iter().for_each(compared);
    rows.iter().for_each(gemm_bounded);
    let kernels: Vec<&str> = rows.iter().map(|r| r["kernel"].as_str().unwrap()).collect();
    assert!(kernels.iter().filter(|k| k.contains("GRU")).count() == 2 && kernels.iter().filter(|k| k.contains("halfcheetah")).count() == 2, "{kernels:?}");
}

#[test]
fn generation_compares_collection_and_times_the_update() {
    let rows = bench_rows(&["generation", "--epochs", "1", "--repeats", "1", "--set", "redm.generation_rollouts=8", "--set", "redm.planner_trajectories=4"], "generation");
    assert_eq!(rows.len(), 1);
    compared(&rows[0]);
    positive(&rows[0], "redm_with_ppo_update_median");
}

#[test]
fn ensemble_compares_and_reports_the_flop_rate() {
    let rows = bench_rows(&["ensemble", "--steps", "2", "--repeats", "1"], "ensemble");
    assert_eq!(rows.len(), 1);
    compared(&rows[0]);
    for key in ["flops_per_step", "redm_gflops", "reference_gflops", "redm_matmul_fraction", "reference_matmul_fraction"] {
        positive(&rows[0], key);
    }
    gemm_bounded(&rows[0]);
}

#[test]
fn iteration_times_redm_alone() {
    let rows = bench_rows(&["iteration", "--e-model", "1", "--set", "redm.e_policy=1", "--set", "redm.sac_updates_per_epoch=2", "--set", "redm.generation_rollouts=8", "--set", "redm.policy_rollouts=8"], "iteration");
    assert_eq!(rows.len(), 3);
    for r in &rows {
        positive(r, "redm_median");
        assert!(r["reference"].is_null() && r["ratio"].is_null(), "{r}");
    }
    assert!(rows[0]["kernel"].as_str().unwrap().contains("E_model 1"), "{}", rows[0]);
    let total = rows[2]["redm_median"].as_f64().unwrap();
    assert!((total - rows[0]["redm_median"].as_f64().unwrap() - rows[1]["redm_median"].as_f64().unwrap()).abs() < 1e-9);
}

#[test]
fn every_bench_subcommand_documents_its_flags() {
    let d = tempfile::tempdir().unwrap();
    for sub in ["sac", "context-sac", "generation", "ensemble", "bridge", "iteration", "scaling", "all"] {
        let o = redm(&["bench", sub, "--help"], d.path());
        assert!(o.status.success(), "{sub}");
        assert!(String::from_utf8_lossy(&o.stdout).contains("--repeats") || sub == "all", "{sub}");
    }
}
