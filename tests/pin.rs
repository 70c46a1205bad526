//! Pins the metrics of a fixed-seed short ReDM run (generation, SAC, real evaluation, minimal model
//! error) so that an optimisation cannot change results beyond floating-point noise unnoticed.
//!
//! The run is deterministic on one thread; the child pins LibTorch's kernels to AVX2 and MKL to
//! its AVX2 code path so that machines with other vector units reproduce the same numbers.
//! After a change that is *meant* to alter results, regenerate the golden file with
//! `REDM_BLESS=1 cargo test --release --test pin` and say why in the commit.

use std::path::Path;
use std::process::Command;

mod common;

const GOLDEN: &str = "tests/golden/redm_tiny_seed5.csv";

fn run_tiny(dir: &Path) -> String {
    let args = [
        "train", "--task", "inverted-pendulum", "--seed", "5", "--threads", "1", "--quiet",
        "--set", "redm.e_total=2", "--set", "redm.e_model=2", "--set", "redm.e_policy=2",
        "--set", "redm.sac_updates_per_epoch=10", "--set", "redm.generation_rollouts=8",
        "--set", "redm.planner_trajectories=4", "--set", "redm.policy_rollouts=16",
        "--set", "eval.episodes=1", "--set", "sac.batch_size=32",
    ];
    let o = Command::new(env!("CARGO_BIN_EXE_redm"))
        .args(args)
        .current_dir(dir)
        .env("ATEN_CPU_CAPABILITY", "avx2")
        .env("MKL_CBWR", "AVX2")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let runs: Vec<_> = std::fs::read_dir(dir.join("runs/inverted-pendulum/redm")).unwrap().map(|e| e.unwrap().path()).collect();
    std::fs::read_to_string(runs[0].join("iteration.csv")).unwrap()
}

/// Column name → values of one iteration.csv, timing columns left out.
fn parse(csv: &str) -> Vec<(String, Vec<f64>)> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    header
        .iter()
        .enumerate()
        .filter(|(_, c)| !common::is_timing(c))
        .map(|(j, c)| (c.to_string(), rows.iter().map(|r| r[j].parse::<f64>().unwrap_or(f64::NAN)).collect()))
        .collect()
}

#[test]
fn fixed_seed_short_run_reproduces_pinned_metrics() {
    let d = tempfile::tempdir().unwrap();
    let got = run_tiny(d.path());
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join(GOLDEN);
    if std::env::var_os("REDM_BLESS").is_some() {
        std::fs::write(&golden, &got).unwrap();
        eprintln!("wrote {}", golden.display());
        return;
    }
    let want = std::fs::read_to_string(&golden).unwrap_or_else(|e| panic!("{}: {e}; create it with REDM_BLESS=1", golden.display()));
    let (got, want) = (parse(&got), parse(&want));
    let names = |v: &[(String, Vec<f64>)]| v.iter().map(|(c, _)| c.clone()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(&want), "iteration.csv columns changed; if intended, re-bless {GOLDEN}");
    for ((col, g), (_, w)) in got.iter().zip(&want) {
        assert_eq!(g.len(), w.len(), "{col}: number of iterations");
        for (i, (a, b)) in g.iter().zip(w).enumerate() {
            let tol = 1e-5 + 1e-4 * b.abs();
            assert!((a - b).abs() <= tol, "{col} at iteration {}: got {a}, pinned {b} (tolerance {tol})", i + 1);
        }
    }
}
