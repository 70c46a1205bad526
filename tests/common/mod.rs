//! Helpers shared by the integration tests (each test file is its own crate: `mod common;`, and
//! uses a subset of them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Waits (polling every `poll_ms`, at most 300 s) until the first run directory under `root` has a
/// checkpoint whose state reports `iterations` finished iterations (epochs for offline runs), and
/// returns that run directory.
pub fn wait_for_checkpoint(root: &Path, iterations: usize, poll_ms: u64) -> PathBuf {
    let start = std::time::Instant::now();
    let needle = format!("\"iterations\": {iterations}");
    loop {
        let run = std::fs::read_dir(root).ok().and_then(|mut e| e.next()).map(|e| e.unwrap().path());
        if let Some(run) = run.filter(|r| std::fs::read_to_string(r.join("checkpoints/state.json")).is_ok_and(|t| t.contains(&needle))) {
            return run;
        }
        assert!(start.elapsed().as_secs() < 300, "no checkpoint after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(poll_ms));
    }
}

/// The values of column `name` of a metrics CSV, one per data row (empty where a row has none);
/// panics naming the column and the file's text when the header lacks it.
pub fn csv_column(path: &Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let mut lines = text.lines();
    let col = lines.next().unwrap_or("").split(',').position(|c| c == name).unwrap_or_else(|| panic!("no column {name} in {}:\n{text}", path.display()));
    lines.map(|l| l.split(',').nth(col).unwrap_or("").to_string()).collect()
}

/// Columns of a metrics CSV that measure the machine (time, memory), not the run's results: left
/// out wherever two runs are compared.
pub fn is_timing(column: &str) -> bool {
    column.ends_with("_seconds") || column == "wall_s" || column == "peak_rss_mib"
}

/// (column, value) pairs of the last row of a metrics CSV, timing columns left out.
pub fn last_row_without_timing(path: &Path) -> Vec<(String, String)> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let header = text.lines().next().unwrap_or("").split(',').map(String::from);
    let last = text.lines().last().unwrap_or("").split(',').map(String::from);
    header.zip(last).filter(|(c, _)| !is_timing(c)).collect()
}

/// Panics unless the `checkpoints/policy.safetensors` of two runs hold the same tensors, bit for bit.
pub fn assert_same_policy(a: &Path, b: &Path) {
    let tensors = |run: &Path| {
        let mut t = tch::Tensor::read_safetensors(run.join("checkpoints/policy.safetensors")).unwrap();
        t.sort_by(|x, y| x.0.cmp(&y.0));
        t
    };
    let (ta, tb) = (tensors(a), tensors(b));
    let names = |t: &[(String, tch::Tensor)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&ta), names(&tb), "the two policies have different entries");
    for ((name, x), (_, y)) in ta.iter().zip(&tb) {
        assert!(x.equal(y), "policy tensor {name} differs after the resume");
    }
}
