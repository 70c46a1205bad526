//! Run directories, metrics files, progress bars, seeding and device/thread set-up.
//!
//! Layout: `<runs_dir>/<task>/<algo>/<UTC time>_s<seed>/` holding `config.toml` (the resolved
//! config), `run.json` (seed, version, command line, start time), `metrics.jsonl` plus one CSV
//! per metrics stream (appended and flushed as training goes), `checkpoints/`, `export/`, `plots/`.

use crate::config::Config;
use anyhow::{anyhow, bail, Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::{Map, Value};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use tch::Device;

/// The commit this binary was built from (`-dirty`: with uncommitted changes; `unknown`: not
/// built in a git checkout), recorded next to the version in run.json, job.json and summaries.
pub const COMMIT: &str = env!("REDM_GIT_COMMIT");

static QUIET: AtomicBool = AtomicBool::new(false);

/// `--quiet`: no progress bars.
pub fn set_quiet(quiet: bool) {
    QUIET.store(quiet, Ordering::Relaxed);
}

/// A progress bar on stderr; hidden with `--quiet` or when stderr is not a terminal.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let target = if QUIET.load(Ordering::Relaxed) { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() };
    let bar = ProgressBar::with_draw_target(Some(len), target);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// Bars drawn together, e.g. one per running job under an overall one (add [`progress`] bars);
/// hidden as those are.
pub fn multi_progress() -> MultiProgress {
    MultiProgress::with_draw_target(if QUIET.load(Ordering::Relaxed) { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() })
}

/// The last row's value of `column` in the metrics CSV `path` (None while it has no such row),
/// reading only its header and its end: a running job's progress, polled while it grows.
pub fn last_csv_value(path: &Path, column: &str) -> Option<f64> {
    use std::io::{BufRead, Read, Seek, SeekFrom};
    let mut file = std::io::BufReader::new(File::open(path).ok()?);
    let mut header = String::new();
    file.read_line(&mut header).ok()?;
    let col = header.trim_end().split(',').position(|c| c == column)?;
    let len = file.get_ref().metadata().ok()?.len();
    file.seek(SeekFrom::Start(len.saturating_sub(4096).max(header.len() as u64))).ok()?;
    let mut tail = String::new();
    file.read_to_string(&mut tail).ok()?;
    // The last complete line: a line being written has no newline yet.
    let complete = &tail[..tail.rfind('\n')?];
    complete.rsplit('\n').next()?.split(',').nth(col)?.parse().ok()
}

pub fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "auto" => Ok(Device::cuda_if_available()),
        "cuda" => Ok(Device::Cuda(0)),
        other => match other.strip_prefix("cuda:").and_then(|i| i.parse::<usize>().ok()) {
            Some(i) => Ok(Device::Cuda(i)),
            None => bail!("unknown device `{other}`; expected cpu, cuda, cuda:N or auto"),
        },
    }
}

/// Sets LibTorch's thread pools (2 cores oversubscribe easily) and checks the device exists.
pub fn setup_torch(config: &Config) -> Result<Device> {
    let device = parse_device(&config.run.device)?;
    let threads = if config.run.threads == 0 {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    } else {
        config.run.threads
    };
    if config.run.flush_denormals {
        flush_denormals();
    }
    keep_freed_memory();
    tch::set_num_threads(threads as i32);
    tch::set_num_interop_threads(1);
    if let Device::Cuda(i) = device {
        if !tch::Cuda::is_available() || i >= tch::Cuda::device_count() as usize {
            bail!("device `{}` requested but LibTorch sees {} CUDA device(s)", config.run.device, tch::Cuda::device_count());
        }
    }
    Ok(device)
}

/// Makes glibc keep freed memory for reuse instead of handing it back to the kernel. By default
/// blocks above 128 KiB (a [256, 256] activation, a [8192, 64] planner chunk) come from fresh
/// `mmap`s or a heap trimmed as soon as 2x the last such block is free, so every forward pass
/// page-faults its activations in again (a third of a candidate's planner forward at 1 thread).
/// Fixed thresholds of 32 MiB (glibc's cap) for `mmap` and 1 GiB for trimming keep the working
/// set mapped; the process holds at most its peak. A no-op off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; it is safe to call at any time.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// Sets the calling thread's FTZ and DAZ bits (subnormal results and inputs become zero), as
/// `torch.set_flush_denormal(True)` does. Threads started afterwards (LibTorch's intra-op pool,
/// created at its first parallel op) inherit the bits. A no-op off x86-64.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: MXCSR only changes how subnormals are rounded; nothing in redm relies on them
    // (`_mm_setcsr` is deprecated because LLVM may constant-fold with the default mode).
    #[allow(deprecated)]
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}

/// Seeds tch's global generator and returns the Rust RNG for everything else; environments are
/// seeded from the same seed at reset.
pub fn seed_everything(seed: u64) -> StdRng {
    tch::manual_seed(seed as i64);
    StdRng::seed_from_u64(seed)
}

/// Peak resident memory of this process so far (Linux `VmHWM`), in MiB; `None` elsewhere.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

/// A run directory.
#[derive(Clone, Debug)]
pub struct RunDir {
    pub path: PathBuf,
}

impl RunDir {
    /// Creates `<runs_dir>/<task>/<algo>/<UTC time>_s<seed>/` with its sub-folders, the resolved
    /// config and `run.json`.
    pub fn create(config: &Config, algo: &str) -> Result<RunDir> {
        let stamp = chrono::Utc::now().format("%Y%m%dT%H%M%SZ");
        let parent = config.run.runs_dir.join(config.run.task.name()).join(algo);
        let base = format!("{stamp}_s{}", config.run.seed);
        let mut path = parent.join(&base);
        for i in 1.. {
            if !path.exists() {
                break;
            }
            path = parent.join(format!("{base}-{i}"));
        }
        RunDir::init(path, config, algo)
    }

    /// `path` itself as a new run directory (`redm train --run-dir`), laid out as
    /// [`RunDir::create`]'s; refused where `checkpoints/` already holds a run's files.
    pub fn at(path: PathBuf, config: &Config, algo: &str) -> Result<RunDir> {
        if std::fs::read_dir(path.join("checkpoints")).is_ok_and(|mut d| d.next().is_some()) {
            bail!("{}: already holds a run (files in checkpoints/); `redm train --resume {}` continues it, or choose another --run-dir", path.display(), path.display());
        }
        RunDir::init(path, config, algo)
    }

    fn init(path: PathBuf, config: &Config, algo: &str) -> Result<RunDir> {
        let run = RunDir::laid_out(path)?;
        run.write_config(config)?;
        let meta = with_invocation(serde_json::json!({
            "algo": algo,
            "task": config.run.task.name(),
            "seed": config.run.seed,
            "redm_version": env!("CARGO_PKG_VERSION"),
            "started_utc": chrono::Utc::now().to_rfc3339(),
        }));
        write_json(&run.path.join("run.json"), &meta)?;
        Ok(run)
    }

    /// `config.toml`: the resolved configuration the run trains with, written atomically.
    fn write_config(&self, config: &Config) -> Result<()> {
        crate::checkpoint::write_atomic(&self.path.join("config.toml"), config.to_toml()?.as_bytes())
    }

    /// A resume's record, written once its checkpoint is accepted: `config.toml` becomes the
    /// configuration the run continues with (the saved one with this command's `--set`s, e.g. a
    /// larger `redm.e_total`, so that a later resume, `redm eval` and a reader see what ran), and
    /// `run.json` lists the resume's time, commit and command line under `resumes`.
    pub fn record_resume(&self, config: &Config) -> Result<()> {
        let path = self.path.join("run.json");
        let mut meta = if path.exists() { read_json(&path)? } else { serde_json::json!({}) };
        let entry = with_invocation(serde_json::json!({"utc": chrono::Utc::now().to_rfc3339()}));
        match meta.get_mut("resumes").and_then(Value::as_array_mut) {
            Some(list) => list.push(entry),
            None => meta["resumes"] = serde_json::json!([entry]),
        }
        self.write_config(config)?;
        write_json(&path, &meta)
    }

    /// A sub-run (e.g. one seed of an experiment) with the same layout, inside this one.
    pub fn child(&self, name: &str) -> Result<RunDir> {
        RunDir::laid_out(self.path.join(name))
    }

    /// `path` with its `checkpoints/`, `export/` and `plots/` folders.
    fn laid_out(path: PathBuf) -> Result<RunDir> {
        for sub in ["checkpoints", "export", "plots"] {
            std::fs::create_dir_all(path.join(sub)).with_context(|| format!("creating {}", path.join(sub).display()))?;
        }
        Ok(RunDir { path })
    }

    pub fn metrics(&self) -> Result<MetricsWriter> {
        MetricsWriter::create(&self.path)
    }
}

/// An entry of the result cache `<runs_dir>/<task>/<kind>-cache/`: its JSON file
/// `<prefix><fnv1a of key>.json`, and the entry if that file exists and was written for `key`
/// (`{"key": key, ...}`; None: absent or another key; an error naming the file if it is not JSON).
pub fn cache_entry(runs_dir: &Path, task: &str, kind: &str, prefix: &str, key: &Value) -> (PathBuf, Result<Option<Value>>) {
    let file = runs_dir.join(task).join(format!("{kind}-cache")).join(format!("{prefix}{}.json", crate::config::fnv1a(&key.to_string())));
    let entry = match std::fs::read_to_string(&file) {
        Err(_) => Ok(None),
        Ok(text) => serde_json::from_str::<Value>(&text).with_context(|| format!("{}: not a {kind}-cache entry", file.display())).map(|v| (v["key"] == *key).then_some(v)),
    };
    (file, entry)
}

/// `record` with which binary ran and how (`redm_commit`, `argv`): `run.json` and each of its
/// `resumes`.
fn with_invocation(mut record: Value) -> Value {
    record["redm_commit"] = Value::from(COMMIT);
    record["argv"] = Value::from(std::env::args().collect::<Vec<_>>());
    record
}

/// A JSON file, or an error naming it.
pub fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

/// Writes `value` as pretty JSON, atomically (a kill leaves the previous file or none).
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    crate::checkpoint::write_atomic(path, (text + "\n").as_bytes())
}

/// Appends metric records, flushing each one so the files are readable while the run is alive:
/// every record goes to `metrics.jsonl` with its stream name (`"stream": "eval"`), and to the
/// stream's own CSV (`eval.csv`, `train.csv`, `episodes.csv`, ...) whose columns are the keys of
/// the stream's records in order of first appearance: a record with a new key widens the CSV (the
/// file is rewritten once with the new column, earlier rows left empty there).
pub struct MetricsWriter {
    dir: PathBuf,
    jsonl: BufWriter<File>,
    csv: std::collections::HashMap<String, (BufWriter<File>, Vec<String>)>,
}

fn append(path: &Path) -> Result<BufWriter<File>> {
    let f = OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening {}", path.display()))?;
    Ok(BufWriter::new(f))
}

impl MetricsWriter {
    pub fn create(dir: &Path) -> Result<MetricsWriter> {
        Ok(MetricsWriter { dir: dir.to_path_buf(), jsonl: append(&dir.join("metrics.jsonl"))?, csv: Default::default() })
    }

    /// Writes one record (string, number, bool or null values) to `stream`.
    pub fn log(&mut self, stream: &str, record: &Map<String, Value>) -> Result<()> {
        let mut line = Map::new();
        line.insert("stream".into(), Value::String(stream.into()));
        line.extend(record.clone());
        serde_json::to_writer(&mut self.jsonl, &line)?;
        self.jsonl.write_all(b"\n")?;
        self.jsonl.flush()?;
        if !self.csv.contains_key(stream) {
            let path = self.dir.join(format!("{stream}.csv"));
            // Resuming appends to an existing CSV: recover its header instead of writing another.
            let existing = std::fs::read_to_string(&path).ok().and_then(|t| t.lines().next().map(|h| h.split(',').map(str::to_string).collect::<Vec<_>>()));
            let mut w = append(&path)?;
            let cols = match existing {
                Some(c) => c,
                None => {
                    let c: Vec<String> = record.keys().cloned().collect();
                    writeln!(w, "{}", c.join(","))?;
                    c
                }
            };
            self.csv.insert(stream.to_string(), (w, cols));
        }
        let (w, cols) = self.csv.get_mut(stream).ok_or_else(|| anyhow!("no CSV for stream {stream}"))?;
        let added: Vec<String> = record.keys().filter(|k| !cols.contains(k)).cloned().collect();
        if !added.is_empty() {
            w.flush()?;
            let path = self.dir.join(format!("{stream}.csv"));
            let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
            cols.extend(added.iter().cloned());
            let pad = ",".repeat(added.len());
            let mut wide = format!("{}\n", cols.join(","));
            for l in text.lines().skip(1) {
                wide += &format!("{l}{pad}\n");
            }
            crate::checkpoint::write_atomic(&path, wide.as_bytes())?;
            *w = append(&path)?;
        }
        let row: Vec<String> = cols
            .iter()
            .map(|c| match record.get(c) {
                None | Some(Value::Null) => String::new(),
                Some(Value::String(s)) => s.replace(',', ";"),
                Some(v @ Value::Array(_)) => v.to_string().replace(',', ";"),
                Some(v) => v.to_string(),
            })
            .collect();
        writeln!(w, "{}", row.join(","))?;
        w.flush()?;
        Ok(())
    }
}

/// Drops the metric records whose `key` exceeds `max` from `metrics.jsonl` and from every CSV
/// with a `key` column in `dir` (a resumed run repeats the iteration that was in progress).
/// Files are replaced atomically.
pub fn prune_metrics(dir: &Path, key: &str, max: f64) -> Result<()> {
    let keep = |v: Option<f64>| v.is_none_or(|x| x <= max);
    let jsonl = dir.join("metrics.jsonl");
    if let Ok(text) = std::fs::read_to_string(&jsonl) {
        let kept: String = text
            .lines()
            .filter(|l| keep(serde_json::from_str::<Value>(l).ok().and_then(|v| v[key].as_f64())))
            .map(|l| format!("{l}\n"))
            .collect();
        crate::checkpoint::write_atomic(&jsonl, kept.as_bytes())?;
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        if path.extension().is_none_or(|e| e != "csv") {
            continue;
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines();
        let Some(header) = lines.next() else { continue };
        let Some(col) = header.split(',').position(|c| c == key) else { continue };
        let mut kept = format!("{header}\n");
        for l in lines.filter(|l| keep(l.split(',').nth(col).and_then(|v| v.parse().ok()))) {
            kept += &format!("{l}\n");
        }
        crate::checkpoint::write_atomic(&path, kept.as_bytes())?;
    }
    Ok(())
}

/// Builds a metrics record: `record!{"step" => 3, "loss" => 0.1}`.
#[macro_export]
macro_rules! record {
    ($($k:expr => $v:expr),* $(,)?) => {{
        let mut m = serde_json::Map::new();
        $( m.insert($k.to_string(), serde_json::json!($v)); )*
        m
    }};
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_csv_value_reads_the_last_complete_row() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("iteration.csv");
        assert_eq!(last_csv_value(&path, "iteration"), None, "no file yet");
        std::fs::write(&path, "iteration,loss\n").unwrap();
        assert_eq!(last_csv_value(&path, "iteration"), None, "no row yet");
        // Rows past the 4 KiB the tail reads, and a row still being written.
        let rows: String = (1..=600).map(|i| format!("{i},{}\n", 0.5 * i as f64)).collect();
        std::fs::write(&path, format!("iteration,loss\n{rows}601,0.")).unwrap();
        assert!(std::fs::metadata(&path).unwrap().len() > 4096);
        assert_eq!(last_csv_value(&path, "iteration"), Some(600.0));
        assert_eq!(last_csv_value(&path, "loss"), Some(300.0));
        assert_eq!(last_csv_value(&path, "epoch"), None);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn flushing_denormals_zeroes_subnormals_in_this_thread_and_threads_it_starts() {
        // A fresh thread, so that the bits set here leak into no other test.
        std::thread::spawn(|| {
            let halve = |t: &tch::Tensor| f64::try_from(t * 0.5).unwrap();
            let tiny = tch::Tensor::from_slice(&[1e-39f32]);
            assert!(halve(&tiny) > 0.0, "subnormals are kept by default");
            flush_denormals();
            assert_eq!(halve(&tiny), 0.0);
            assert_eq!(std::thread::spawn(move || halve(&tiny)).join().unwrap(), 0.0, "a thread started afterwards keeps subnormals");
        })
        .join()
        .unwrap();
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn peak_memory_grows_with_a_large_allocation() {
        let before = peak_rss_mib().unwrap();
        // More than the high-water mark so far, so the mark must move whatever ran before.
        let big = vec![1u8; ((before + 64.0) * 1048576.0) as usize];
        let after = peak_rss_mib().unwrap();
        assert!(big.iter().step_by(4096).all(|&b| b == 1));
        assert!(after >= before + 60.0, "VmHWM {before} -> {after} MiB after touching {} MiB", before + 64.0);
    }

    #[test]
    fn run_dir_layout_and_metrics_stream() {
        let d = tempfile::tempdir().unwrap();
        let mut c = Config::default();
        c.run.runs_dir = d.path().to_path_buf();
        c.run.seed = 4;
        let rd = RunDir::create(&c, "test").unwrap();
        let rel = rd.path.strip_prefix(d.path()).unwrap().to_string_lossy().to_string();
        assert!(rel.starts_with("inverted-pendulum/test/") && rel.ends_with("_s4"), "{rel}");
        for sub in ["checkpoints", "export", "plots", "config.toml", "run.json"] {
            assert!(rd.path.join(sub).exists(), "{sub}");
        }
        // A second run in the same second gets its own directory.
        let rd2 = RunDir::create(&c, "test").unwrap();
        assert_ne!(rd.path, rd2.path);

        let mut m = rd.metrics().unwrap();
        m.log("train", &record! {"step" => 1, "loss" => 0.5}).unwrap();
        // Readable before the writer is dropped: each record is flushed.
        let jsonl = std::fs::read_to_string(rd.path.join("metrics.jsonl")).unwrap();
        assert_eq!(jsonl.lines().count(), 1);
        m.log("train", &record! {"step" => 2, "loss" => 0.25, "extra" => "x"}).unwrap();
        m.log("eval", &record! {"step" => 2, "return" => 7.5}).unwrap();
        drop(m);
        // Reopened (resume): appends under the existing header.
        let mut m = rd.metrics().unwrap();
        m.log("train", &record! {"step" => 3, "loss" => 0.125}).unwrap();
        let csv = std::fs::read_to_string(rd.path.join("train.csv")).unwrap();
        // The second record's new key widened the CSV; the resumed writer keeps the wide header.
        assert_eq!(csv, "step,loss,extra\n1,0.5,\n2,0.25,x\n3,0.125,\n");
        assert_eq!(std::fs::read_to_string(rd.path.join("eval.csv")).unwrap(), "step,return\n2,7.5\n");
        let jsonl = std::fs::read_to_string(rd.path.join("metrics.jsonl")).unwrap();
        assert_eq!(jsonl.lines().count(), 4);
        assert!(jsonl.lines().nth(1).unwrap().contains("\"extra\":\"x\""));
        assert!(jsonl.lines().nth(2).unwrap().starts_with("{\"stream\":\"eval\""));
    }

    #[test]
    fn pruning_drops_records_past_the_checkpoint() {
        let d = tempfile::tempdir().unwrap();
        let mut m = MetricsWriter::create(d.path()).unwrap();
        for i in 1..=3 {
            m.log("iteration", &record! {"iteration" => i, "x" => i * 10}).unwrap();
            m.log("eval", &record! {"step" => i}).unwrap();
        }
        drop(m);
        prune_metrics(d.path(), "iteration", 2.0).unwrap();
        assert_eq!(std::fs::read_to_string(d.path().join("iteration.csv")).unwrap(), "iteration,x\n1,10\n2,20\n");
        assert_eq!(std::fs::read_to_string(d.path().join("eval.csv")).unwrap(), "step\n1\n2\n3\n");
        let jsonl = std::fs::read_to_string(d.path().join("metrics.jsonl")).unwrap();
        assert_eq!(jsonl.lines().count(), 5, "{jsonl}");
    }

    #[test]
    fn devices_parse() {
        assert_eq!(parse_device("cpu").unwrap(), Device::Cpu);
        assert_eq!(parse_device("cuda:1").unwrap(), Device::Cuda(1));
        assert!(parse_device("gpu").unwrap_err().to_string().contains("gpu"));
    }
}

/// Draws a PNG from a plot spec with `scripts/plot.py` (spec kept next to it as JSON).
pub fn plot(spec: &serde_json::Value, png: &Path) -> Result<()> {
    let spec_path = png.with_extension("json");
    write_json(&spec_path, spec)?;
    let python = crate::gym::venv_python()?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/plot.py");
    let out = std::process::Command::new(&python).args([script]).arg(&spec_path).arg(png).output().with_context(|| format!("running {script}"))?;
    if !out.status.success() {
        bail!("{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

/// One metric of a run's `stream` records in metrics.jsonl (records without it are skipped).
pub fn stream_series(dir: &Path, stream: &str, key: &str) -> Result<Vec<f64>> {
    Ok(stream_xy(dir, stream, key, key)?.1)
}

/// (x, y) of a run's `stream` records in metrics.jsonl that have `y` (a record without it, e.g.
/// an epoch that was not evaluated, is skipped).
pub fn stream_xy(dir: &Path, stream: &str, x: &str, y: &str) -> Result<(Vec<f64>, Vec<f64>)> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        let v: Value = serde_json::from_str(line).with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
        if v["stream"] == stream && !v[y].is_null() {
            xs.push(v[x].as_f64().unwrap_or(f64::NAN));
            ys.push(v[y].as_f64().unwrap_or(f64::NAN));
        }
    }
    Ok((xs, ys))
}

/// A curve of a run's plot: `y` of the metrics stream `stream` against its `x`.
pub struct Curve {
    pub label: &'static str,
    pub stream: &'static str,
    pub x: &'static str,
    pub y: &'static str,
}

/// Draws `DIR/plots/<name>.png` from the run's metrics. A run's results are written before its
/// plots, so a failure to draw (no matplotlib, say) is a warning, not an error.
pub fn plot_metrics(dir: &Path, name: &str, title: &str, (xlabel, ylabel): (&str, &str), logy: bool, curves: &[Curve]) {
    let drawn = (|| -> Result<()> {
        let series = curves.iter().map(|c| stream_xy(dir, c.stream, c.x, c.y).map(|xy| (c.label, xy))).collect::<Result<Vec<_>>>()?;
        if series.iter().all(|(_, (x, _))| x.is_empty()) {
            return Ok(()); // nothing logged to draw (e.g. no real-env evaluation)
        }
        let series: Vec<Value> = series.into_iter().map(|(label, (x, y))| serde_json::json!({"label": label, "x": x, "y": y})).collect();
        plot(&serde_json::json!({"title": title, "xlabel": xlabel, "ylabel": ylabel, "logy": logy, "series": series}), &dir.join("plots").join(format!("{name}.png")))
    })();
    if let Err(e) = drawn {
        eprintln!("warning: {}: plots/{name}.png not drawn: {e:#}", dir.display());
    }
}
