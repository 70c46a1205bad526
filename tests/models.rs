//! Every pretrained policy shipped in `models/` loads with `redm eval` right after set-up and
//! reproduces the seed-0 return its model card reports at the task's default parameter, within
//! the rounding differences between CPUs and thread counts, and far from the random policy's.

use std::path::Path;
use std::process::Command;

#[test]
fn shipped_models_reproduce_their_cards() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut checked = 0;
    for entry in std::fs::read_dir(root.join("models")).unwrap() {
        let dir = entry.unwrap().path();
        let policy = dir.join("policy.pt");
        if !policy.exists() {
            continue;
        }
        let config = redm::config::Config::load(Some(&dir.join("config.toml")), &[]).unwrap();
        let task = config.run.task;
        let default = task.param().default;
        let card = std::fs::read_to_string(dir.join("MODEL_CARD.md")).unwrap();
        // "| parameter | seed 0 | ..." rows; episodes per seed from the section title.
        let episodes: usize = card.split("deterministic policy, ").nth(1).and_then(|t| t.split(' ').next()).and_then(|n| n.parse().ok()).expect("episodes in the card");
        let row = card.lines().find(|l| l.starts_with(&format!("| {default} |"))).unwrap_or_else(|| panic!("{}: no row for {default}", dir.display()));
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let want: f64 = cells[2].parse().unwrap();
        // Last column: "random policy", "mean ± std".
        let random_cell = cells[cells.len() - 2];
        let random: f64 = random_cell.split('±').next().unwrap().trim().parse().unwrap_or_else(|e| panic!("{}: random-policy cell {random_cell:?}: {e}", dir.display()));
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("eval.json");
        let o = Command::new(env!("CARGO_BIN_EXE_redm"))
            .args(["eval", "--policy", policy.to_str().unwrap(), "--task", task.name(), "--param", &default.to_string(), "--episodes", &episodes.to_string(), "--seed", "0", "--quiet", "--out", out.to_str().unwrap()])
            .current_dir(tmp.path())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}: {}", dir.display(), String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let got = v["result"]["mean"].as_f64().unwrap();
        // The cards were measured on an Intel machine. Most models give the card's return to the
        // printed digit anywhere; the two with long balancing / swinging episodes differ by float
        // rounding compounded over hundreds of steps: 123.3 and -246.1 against the cards' 121.7
        // and -254.3 on an AMD Zen machine (session 17), 107.8 / 120.5 and -254.5 / -274.6 at
        // 2 / 1 LibTorch threads on a Zen-5 one (session 54). A fifth of the distance from the
        // random policy's return allows that and still refuses a policy that does not load as
        // trained (those score like random).
        let tol = 0.5 + 0.2 * (want - random).abs();
        assert!((got - want).abs() <= tol, "{}: eval gives {got}, the card says {want}, the random policy {random} (tolerance {tol:.1})", dir.display());
        checked += 1;
    }
    assert!(checked > 0, "no model with a policy.pt in models/");
}
