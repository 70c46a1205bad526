//! `redm experiment NAME`: experiments that train for real and write their numbers to files.
//! Each writes `summary.json`, `summary.md` and PNG plots into its own run directory
//! (`runs/<task>/experiment-<name>/<UTC time>_s<first seed>/`), one sub-directory per seed.

use crate::config::{Config, Override};
use crate::eval::{evaluate, Actor, ContextActor, EvalResult, Policy};
use crate::rehearsal::{self, Ablation};
use crate::dynamics::GaussianEnsemble;
use crate::gym::{Env, GymEnv};
use crate::rl::{ppo, sac, OnlineReport, OnlineSpec};
use crate::run::{self, write_json, RunDir};
use crate::tasks::Task;
use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// Options shared by the experiments (from the command line).
#[derive(Clone, Debug)]
pub struct ExperimentArgs {
    pub seeds: Vec<u64>,
    /// Env steps (online learners) or transitions (dynamics fit); None: the experiment's default.
    pub steps: Option<i64>,
    pub eval_every: Option<i64>,
    pub quick: bool,
    /// `--task` was given: restrict multi-task experiments to it.
    pub task_given: bool,
    /// finetune: the rehearsed run to start from (None: train one per seed).
    pub from: Option<std::path::PathBuf>,
    /// `--config FILE` (repeatable, [`task_files`]): each file with the task it configures. The
    /// experiment runs those tasks, each with its file instead of the shipped `configs/<task>.toml`.
    pub config_files: Vec<(Task, PathBuf)>,
    /// limited-data / mismatch: only these rows (None: the paper's table). Subset sizes (0: the
    /// whole dataset), dataset kinds and algorithms.
    pub sizes: Option<Vec<usize>>,
    pub kinds: Option<Vec<crate::collect::Kind>>,
    pub algos: Option<Vec<crate::offline::OfflineAlgo>>,
    /// Training runs at once ([`run_jobs`]).
    pub jobs: usize,
    /// `--resume DIR`: continue the killed experiment in DIR ([`Job::new`] says what each of its
    /// runs does).
    pub resume: Option<PathBuf>,
}

impl ExperimentArgs {
    /// The experiment's directory: a new one, or with `--resume` the killed one, which must be a
    /// `kind` directory.
    fn dir(&self, config: &Config, kind: &str) -> Result<RunDir> {
        let exp = match &self.resume {
            None => RunDir::create(config, kind)?,
            Some(dir) => Self::resumed(dir, kind)?,
        };
        lock(&exp.path)?;
        Ok(exp)
    }

    fn resumed(dir: &Path, kind: &str) -> Result<RunDir> {
        let meta = dir.join("run.json");
        let run = run::read_json(&meta).with_context(|| format!("--resume {}: expected the directory of a `redm experiment`", dir.display()))?;
        if run["algo"] != kind {
            bail!("--resume {}: the directory of `{}` (algo in {}), not of `{kind}`", dir.display(), run["algo"].as_str().unwrap_or("?"), meta.display());
        }
        eprintln!("continuing {} (started {} as `redm {}`)", dir.display(), run["started_utc"].as_str().unwrap_or("?"), command_line(&started_argv(&run)));
        Ok(RunDir { path: dir.to_path_buf() })
    }

    /// Where the configs come from, for the summaries.
    fn config_source(&self, shipped: &str) -> String {
        if self.config_files.is_empty() {
            return shipped.to_string();
        }
        self.config_files.iter().map(|(_, f)| format!("`{}`", f.display())).collect::<Vec<_>>().join(", ")
    }

    /// The tasks of a multi-task experiment: those of the `--config` files, else `--task`'s, else
    /// the paper's `all`.
    fn tasks(&self, config: &Config, all: &[Task]) -> Vec<Task> {
        match (self.config_files.is_empty(), self.task_given) {
            (false, _) => self.config_files.iter().map(|(t, _)| *t).collect(),
            (true, true) => vec![config.run.task],
            (true, false) => all.to_vec(),
        }
    }

    fn file_of(&self, task: Task) -> Option<&Path> {
        self.config_files.iter().find(|(t, _)| *t == task).map(|(_, f)| f.as_path())
    }

    /// The config an experiment trains `task` with: its `--config FILE` when given, else the task's
    /// shipped config; `overrides` on top (the task always set to `task`).
    fn task_base(&self, task: Task, overrides: &[Override]) -> Result<Config> {
        match self.file_of(task) {
            Some(file) => {
                let mut ov = overrides.to_vec();
                ov.push(Override::flag("task", "run.task", task.name()));
                Config::load(Some(file), &ov)
            }
            None => Config::shipped(task, overrides),
        }
    }

    /// The experiment-wide config as a one-task command would have it for `task`: its file's
    /// (with the command line's overrides), else `config` (the first file's or the embedded
    /// default). The zero-data experts train with its `[sac]`, so a table of several files caches
    /// the experts that each file's table alone would.
    fn task_config_or(&self, task: Task, config: &Config, overrides: &[Override]) -> Result<Config> {
        self.file_of(task).map_or_else(|| Ok(config.clone()), |f| Config::load(Some(f), overrides))
    }
}

/// The task each `--config` file configures (with the command line's overrides, so `--task`
/// wins). Two files of one task are refused, so are files that disagree on what the experiment
/// shares (its `[eval]` and `run.runs_dir`, `run.device`, `run.threads`): the table would depend
/// on which file came first.
pub fn task_files(files: &[PathBuf], overrides: &[Override]) -> Result<Vec<(Task, PathBuf)>> {
    let mut out: Vec<(Task, PathBuf, Config)> = Vec::new();
    for file in files {
        let cfg = Config::load(Some(file), overrides)?;
        if let Some((_, other, _)) = out.iter().find(|(t, _, _)| *t == cfg.run.task) {
            bail!("--config {} and --config {} both configure task {} (an experiment trains each task with one file)", other.display(), file.display(), cfg.run.task);
        }
        if let Some((_, first, f)) = out.first() {
            let shared = [
                ("[eval]", f.eval != cfg.eval),
                ("run.runs_dir", f.run.runs_dir != cfg.run.runs_dir),
                ("run.device", f.run.device != cfg.run.device),
                ("run.threads", f.run.threads != cfg.run.threads),
            ];
            if let Some((key, _)) = shared.iter().find(|(_, differs)| *differs) {
                bail!("--config {} and --config {} set {key} differently; the experiment's tables and runs share it, so give it once (in both files or with --set)", first.display(), file.display());
            }
        }
        out.push((cfg.run.task, file.clone(), cfg));
    }
    Ok(out.into_iter().map(|(t, f, _)| (t, f)).collect())
}

/// Holds an exclusive lock on `dir/.lock` until this process exits, so that no two `redm
/// experiment` processes (say, two `--resume`s) run one experiment's jobs at once.
fn lock(dir: &Path) -> Result<()> {
    use std::os::fd::AsRawFd;
    let path = dir.join(".lock");
    let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let e = std::io::Error::last_os_error();
        if e.kind() == std::io::ErrorKind::WouldBlock {
            bail!("{}: another `redm experiment` is running this experiment (it holds the lock {})", dir.display(), path.display());
        }
        return Err(e).with_context(|| format!("locking {}", path.display()));
    }
    // Held until the process exits (the descriptor is closed on exec: jobs do not inherit it).
    std::mem::forget(file);
    Ok(())
}

pub const NAMES: &[&str] = &["sac-online", "ppo-online", "dynamics-fit", "zero-data", "ablation", "limited-data", "mismatch", "finetune"];

pub fn run(name: &str, config: &Config, overrides: &[Override], args: &ExperimentArgs, device: Device) -> Result<()> {
    if !matches!(name, "limited-data" | "mismatch") && (args.sizes.is_some() || args.kinds.is_some() || args.algos.is_some()) {
        bail!("--sizes, --kinds and --algos choose rows of limited-data and mismatch, not of `{name}`");
    }
    if matches!(name, "sac-online" | "ppo-online" | "dynamics-fit") && (args.jobs > 1 || args.resume.is_some()) {
        bail!("--jobs and --resume are for the paper's tables (zero-data, ablation, limited-data, mismatch, finetune), not `{name}`");
    }
    if args.config_files.len() > 1 && !matches!(name, "zero-data" | "limited-data" | "mismatch") {
        bail!("`{name}` trains one task: give one --config (several are for zero-data, limited-data and mismatch, one per task)");
    }
    match name {
        "sac-online" | "ppo-online" => online(name, config, args, device),
        "dynamics-fit" => dynamics_fit(config, args, device),
        "zero-data" => zero_data(config, overrides, args, device),
        "ablation" => ablation(config, overrides, args, device),
        "limited-data" | "mismatch" => offline_experiment(name, config, overrides, args, device),
        "finetune" => finetune_experiment(config, overrides, args),
        other => bail!("unknown experiment `{other}`; expected one of {}", NAMES.join(", ")),
    }
}

/// The return the issue asks each online learner to reach on each task.
fn threshold(name: &str, task: Task) -> Option<f64> {
    match (name, task) {
        ("sac-online", Task::InvertedPendulum) => Some(950.0),
        ("sac-online", Task::HalfCheetah) => Some(3000.0),
        ("ppo-online", Task::InvertedPendulum) => Some(900.0),
        _ => None,
    }
}

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    (m, (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

/// Online SAC or PPO through the bridge, one run per seed, learning curves and a summary table.
fn online(name: &str, config: &Config, args: &ExperimentArgs, device: Device) -> Result<()> {
    let task = config.run.task;
    let default_steps = match (name, task) {
        ("sac-online", Task::HalfCheetah) => 100_000,
        ("sac-online", _) => 30_000,
        _ => 500_000,
    };
    let total = args.steps.unwrap_or(if args.quick { 3_000 } else { default_steps });
    let eval_every = args.eval_every.unwrap_or((total / 10).max(1));
    let mut cfg = config.clone();
    cfg.run.seed = args.seeds[0];
    if args.quick {
        cfg.sac.learning_starts = cfg.sac.learning_starts.min(total / 3);
        cfg.ppo.rollout_steps = cfg.ppo.rollout_steps.min(512);
    }
    let exp = RunDir::create(&cfg, &format!("experiment-{name}"))?;
    let thr = threshold(name, task);
    let mut rows: Vec<(u64, OnlineReport)> = Vec::new();
    let mut series = Vec::new();
    for &seed in &args.seeds {
        run::seed_everything(seed);
        let dir = exp.child(&format!("seed_{seed}"))?;
        let spec = OnlineSpec { task, param: config.run.param, total_steps: total, eval_every, eval_episodes: config.eval.episodes, threshold: thr, seed, device };
        let learner = if name == "sac-online" { Learner::Sac } else { Learner::Ppo };
        let report = learner.train_online(&spec, &cfg, &dir)?;
        eprintln!("{name} {task} seed {seed}: final eval {:.1} ± {:.1}, best {:.1}, {:.0} s", report.final_eval_mean, report.final_eval_std, report.best_eval_mean, report.wall_s);
        let (x, y) = run::stream_xy(&dir.path, "eval", "env_step", "eval_return_mean")?;
        series.push(json!({"label": format!("seed {seed}"), "x": x, "y": y}));
        rows.push((seed, report));
    }
    let finals: Vec<f64> = rows.iter().map(|(_, r)| r.final_eval_mean).collect();
    let (m, s) = mean_std(&finals);
    let mut md = format!(
        "# {name} on {} ({})\n\n{total} env steps per seed, evaluation every {eval_every} steps with {} deterministic episodes; threshold {}.\n\n| seed | final eval return | best eval return | steps to threshold | wall (s) | updates/s |\n|---|---|---|---|---|---|\n",
        task.gym_id(),
        config.run.param.map(|p| format!("{} = {p}", task.param().name)).unwrap_or_else(|| "stock parameter".into()),
        config.eval.episodes,
        thr.map(|t| t.to_string()).unwrap_or_else(|| "-".into())
    );
    for (seed, r) in &rows {
        md += &format!(
            "| {seed} | {:.1} ± {:.1} | {:.1} | {} | {:.0} | {:.1} |\n",
            r.final_eval_mean,
            r.final_eval_std,
            r.best_eval_mean,
            r.steps_to_threshold.map(|s| s.to_string()).unwrap_or_else(|| "not reached".into()),
            r.wall_s,
            r.updates_per_s
        );
    }
    md += &format!("\nMean over seeds of the final evaluation: {m:.1} ± {s:.1}.\n");
    if name == "sac-online" && !args.quick {
        // The same SAC update in eager PyTorch, timed in this run (same sizes and threads).
        let rates = crate::bench::measure_sac_update(300, 3, device)?;
        md += &format!("\nSAC update speed measured in this run against eager PyTorch (`scripts/bench/sac_update.py`):\n\n{}", crate::bench::markdown_table(&[rates], tch::get_num_threads() as usize));
    }
    write_json(&exp.path.join("summary.json"), &json!({"experiment": name, "task": task.name(), "env_steps": total, "seeds": args.seeds, "runs": rows.iter().map(|(s, r)| json!({"seed": s, "report": r})).collect::<Vec<_>>()}))?;
    write_summary(&exp.path, &md)?;
    run::plot(&json!({"title": format!("{name}: {}", task.gym_id()), "xlabel": "env steps", "ylabel": "eval return", "series": series}), &exp.path.join("plots").join("learning_curve.png"))?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}

/// Collects `n` transitions with uniform random actions; also returns episode ids for rollouts.
fn collect_random(task: Task, param: Option<f64>, n: i64, seed: u64) -> Result<(Tensor, Tensor, Tensor, Tensor, Vec<i64>)> {
    let mut env = GymEnv::for_task(task, param)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let b = task.action_bound() as f32;
    let (mut s, mut a, mut r, mut s2, mut ep): (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<i64>) = Default::default();
    let mut obs = env.reset(Some(seed))?;
    let mut episode = 0;
    for _ in 0..n {
        let act: Vec<f32> = (0..task.act_dim()).map(|_| rng.random_range(-b..=b)).collect();
        let st = env.step(&act)?;
        s.extend(&obs);
        a.extend(&act);
        r.push(st.reward as f32);
        s2.extend(&st.obs);
        ep.push(episode);
        obs = if st.done() {
            episode += 1;
            env.reset(None)?
        } else {
            st.obs
        };
    }
    let (o, ad) = (task.obs_dim() as i64, task.act_dim() as i64);
    Ok((Tensor::from_slice(&s).view([n, o]), Tensor::from_slice(&a).view([n, ad]), Tensor::from_slice(&r), Tensor::from_slice(&s2).view([n, o]), ep))
}


/// Supervised Gaussian ensemble on random transitions: holdout MSE / NLL and the open-loop
/// rollout error of the elites over `horizon` steps on fresh real trajectories.
fn dynamics_fit(config: &Config, args: &ExperimentArgs, device: Device) -> Result<()> {
    let task = config.run.task;
    let n = args.steps.unwrap_or(if args.quick { 2_000 } else { 50_000 });
    let horizon = 20i64;
    let mut cfg = config.clone();
    cfg.run.seed = args.seeds[0];
    if args.quick {
        cfg.dynamics.max_epochs = 5;
    }
    cfg.dynamics.predict_reward = task.forward_proxy().is_some();
    let exp = RunDir::create(&cfg, "experiment-dynamics-fit")?;
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    for &seed in &args.seeds {
        let mut rng = run::seed_everything(seed);
        let dir = exp.child(&format!("seed_{seed}"))?;
        let t0 = Instant::now();
        let (s, a, r, s2, _) = collect_random(task, config.run.param, n, seed)?;
        let collect_s = t0.elapsed().as_secs_f64();
        let (s, a, r, s2) = (s.to_device(device), a.to_device(device), r.to_device(device), s2.to_device(device));
        let mut model = GaussianEnsemble::new(task.obs_dim() as i64, task.act_dim() as i64, &cfg.dynamics, device)?;
        let t1 = Instant::now();
        let rep = model.fit(&s, &a, &s2, Some(&r).filter(|_| model.predict_reward), &cfg.dynamics, &mut rng, Some(&mut dir.metrics()?))?;
        let fit_s = t1.elapsed().as_secs_f64();
        model.save(&dir.path.join("checkpoints").join("dynamics.safetensors"))?;
        // Open-loop rollouts on fresh trajectories: start from real s_0, feed the real actions.
        let trajs = 50i64;
        let (ts, ta, _, ts2, ep) = collect_random(task, config.run.param, trajs * (horizon + 40), seed + 1_000)?;
        let mut starts = Vec::new();
        let mut i = 0usize;
        while i + horizon as usize <= ep.len() && (starts.len() as i64) < trajs {
            if ep[i] == ep[i + horizon as usize - 1] {
                starts.push(i as i64);
                i += horizon as usize;
            } else {
                i += 1;
            }
        }
        let std = s.std_dim(0, false, false).clamp_min(1e-6);
        let elites = Tensor::from_slice(&model.elites()).to_device(device);
        let idx = Tensor::from_slice(&starts).to_device(device);
        let (ts, ta, ts2) = (ts.to_device(device), ta.to_device(device), ts2.to_device(device));
        let mut state = ts.index_select(0, &idx);
        let mut errs = Vec::new();
        tch::no_grad(|| {
            for k in 0..horizon {
                let ik = &idx + k;
                let (next, _) = model.sample(&state, &ta.index_select(0, &ik), true);
                state = next.index_select(0, &elites).mean_dim(0, false, Kind::Float);
                let truth = ts2.index_select(0, &ik);
                errs.push(f64::try_from(((&state - truth) / &std).square().mean(Kind::Float)).unwrap_or(f64::NAN));
            }
        });
        eprintln!("dynamics-fit {task} seed {seed}: {} epochs, holdout mse(std) {:.4}, nll {:.3}, 20-step error {:.3}", rep.epochs, rep.holdout_mse_standardised, rep.holdout_nll, errs.last().copied().unwrap_or(f64::NAN));
        curves.push(json!({"label": format!("seed {seed}"), "x": (1..=horizon).collect::<Vec<_>>(), "y": errs}));
        let row = json!({"seed": seed, "fit": rep, "rollout_error": errs, "rollout_trajectories": starts.len(), "collect_s": collect_s, "fit_s": fit_s,
            "samples_per_s": (rep.train_samples as f64 * rep.epochs as f64) / fit_s});
        write_json(&dir.path.join("result.json"), &row)?;
        rows.push(row);
    }
    let mut md = format!(
        "# dynamics-fit on {}\n\n{n} uniform-random transitions per seed; ensemble {} members / {} elites, hidden {:?}, swish; OfflineRL-Kit recipe.\n\n| seed | epochs | holdout MSE (standardised Δs) | holdout NLL / dim | 1-step rollout err | 20-step rollout err | fit (s) | samples/s |\n|---|---|---|---|---|---|---|---|\n",
        task.gym_id(),
        cfg.dynamics.members,
        cfg.dynamics.elites,
        cfg.dynamics.hidden
    );
    for r in &rows {
        let e = r["rollout_error"].as_array().cloned().unwrap_or_default();
        md += &format!(
            "| {} | {} | {:.4} | {:.3} | {:.4} | {:.3} | {:.0} | {:.0} |\n",
            r["seed"],
            r["fit"]["epochs"],
            r["fit"]["holdout_mse_standardised"].as_f64().unwrap_or(f64::NAN),
            r["fit"]["holdout_nll"].as_f64().unwrap_or(f64::NAN),
            e.first().and_then(|v| v.as_f64()).unwrap_or(f64::NAN),
            e.last().and_then(|v| v.as_f64()).unwrap_or(f64::NAN),
            r["fit_s"].as_f64().unwrap_or(f64::NAN),
            r["samples_per_s"].as_f64().unwrap_or(f64::NAN)
        );
    }
    md += "\nRollout error: mean over dimensions and trajectories of the squared error of the elites' mean prediction, in units of the data's per-dimension state std, after k open-loop steps with the real actions.\n";
    write_json(&exp.path.join("summary.json"), &json!({"experiment": "dynamics-fit", "task": task.name(), "transitions": n, "runs": rows}))?;
    write_summary(&exp.path, &md)?;
    run::plot(&json!({"title": format!("open-loop rollout error, {}", task.gym_id()), "xlabel": "rollout step", "ylabel": "MSE (standardised state)", "logy": true, "series": curves}), &exp.path.join("plots").join("rollout_error.png"))?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}

/// Settings that make a ReDM run finish in well under a minute (pipeline check, not the score).
fn quick_overrides() -> Vec<Override> {
    ["redm.e_total=2", "redm.e_model=3", "redm.e_policy=2", "redm.sac_updates_per_epoch=20", "redm.generation_rollouts=16", "redm.planner_trajectories=8", "redm.policy_rollouts=32", "eval.episodes=1"]
        .iter()
        .map(|s| Override::set(s))
        .collect()
}

/// Writes `summary.md` ending with the exact command line, so a table carries its overrides;
/// a table finished by `--resume` also names the command that started it (from `run.json`) and
/// says that its wall time is this invocation's.
fn write_summary(dir: &Path, md: &str) -> Result<()> {
    let now: Vec<String> = std::env::args().skip(1).collect();
    let run = run::read_json(&dir.join("run.json"))?;
    let started = started_argv(&run);
    let first = if started != now {
        format!(", continuing `redm {}` (started {}; the wall time above is this invocation's, the runs' own are in their job.json)", command_line(&started), run["started_utc"].as_str().unwrap_or("?"))
    } else {
        String::new()
    };
    std::fs::write(dir.join("summary.md"), format!("{md}\nCommand: `redm {}`{first} (redm {}, commit {}).\n", command_line(&now), env!("CARGO_PKG_VERSION"), run::COMMIT))?;
    Ok(())
}

/// The arguments (without the program) of the command that created a run directory.
fn started_argv(run: &serde_json::Value) -> Vec<String> {
    run["argv"].as_array().map_or(vec![], |a| a.iter().skip(1).filter_map(|v| v.as_str().map(String::from)).collect())
}

/// Arguments as a shell line, those with spaces, quotes or brackets in single quotes.
fn command_line(args: &[String]) -> String {
    args.iter().map(|a| if a.contains([' ', '"', '[']) { format!("'{a}'") } else { a.clone() }).collect::<Vec<_>>().join(" ")
}

/// The config of `task` for one seed ([`ExperimentArgs::task_base`]) with the command line's
/// overrides (and the quick ones).
fn task_config(task: Task, overrides: &[Override], args: &ExperimentArgs, seed: u64) -> Result<Config> {
    let mut ov: Vec<Override> = if args.quick { quick_overrides() } else { vec![] };
    ov.extend(overrides.iter().filter(|o| !o.assignment.starts_with("run.task=")).cloned());
    ov.push(Override::flag("seed", "run.seed", seed as i64));
    args.task_base(task, &ov)
}

/// One training run of an experiment: what it is called, its config and its directory.
struct TrainJob {
    label: String,
    cfg: Config,
    dir: PathBuf,
}

/// What a finished run ended with: its final policy and candidates.
struct FinishedRun {
    sac: sac::Sac,
    models: Vec<GaussianEnsemble>,
}

/// One child process of an experiment: what it is called, its directory (its config is
/// `DIR/config.toml`, its output goes to `DIR/train.log`, `DIR/job.json` marks it finished), the
/// `redm` command it runs and how it starts.
struct Job {
    label: String,
    dir: PathBuf,
    command: Vec<std::ffi::OsString>,
    /// Its resolved config (`DIR/config.toml`) and where it runs.
    config: String,
    threads: usize,
    device: String,
    start: Start,
    progress: Progress,
}

/// What a job's process does when its turn comes.
#[derive(Clone, Copy, PartialEq)]
enum Start {
    /// Finished before (`--resume`): not run again.
    Done,
    /// `redm <command> --resume DIR`: continues a killed attempt from its last checkpoint.
    Resume,
    /// `redm <command> --config DIR/config.toml --run-dir DIR` in a new (or emptied) DIR.
    Fresh,
}

/// Where a running job's progress shows: the last `column` of its metrics CSV `file`, out of
/// `total` `unit`s.
struct Progress {
    file: &'static str,
    column: &'static str,
    total: u64,
    unit: &'static str,
}

/// Refuses to continue `label` in `dir` when `dir/config.toml` (written when it started) differs
/// from `cfg` other than in where it runs (threads, device, runs_dir, or a dataset path naming the
/// same file from another working directory), naming the keys.
fn check_saved_config(label: &str, dir: &Path, cfg: &Config) -> Result<()> {
    let saved = dir.join("config.toml");
    let mut before = Config::load(Some(&saved), &[])?;
    before.run.threads = cfg.run.threads;
    before.run.device.clone_from(&cfg.run.device);
    before.run.runs_dir.clone_from(&cfg.run.runs_dir);
    if std::fs::canonicalize(&before.offline.dataset).ok().is_some_and(|p| std::fs::canonicalize(&cfg.offline.dataset).is_ok_and(|q| p == q)) {
        before.offline.dataset.clone_from(&cfg.offline.dataset);
    }
    let differ = before.differences(cfg);
    if !differ.is_empty() {
        bail!("{label}: {} was started with another config (key: saved -> now; {}); resume with the command line that started the experiment (above), from the same working directory", saved.display(), differ.join(", "));
    }
    Ok(())
}

/// Removes `dir` with what is in it, if it exists.
fn empty_dir(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e).with_context(|| format!("emptying {}", dir.display())),
        _ => Ok(()),
    }
}

impl Job {
    /// The job `redm <command>` of `cfg` in `dir`. Where `dir/config.toml` exists (only under
    /// `--resume`) it must hold the same config ([`check_saved_config`]); then a finished job is
    /// kept, a `resumable` one with a checkpoint continues from it, and any other starts again in
    /// an emptied DIR (a TD3+BC run or an expert has no checkpoint to continue from). Nothing is
    /// written or removed before the job's turn: every job of a table is checked first.
    fn new(label: &str, cfg: &Config, dir: &Path, command: &[&str], resumable: bool, progress: Progress) -> Result<Job> {
        let mut job = Job { label: label.into(), dir: dir.to_path_buf(), command: command.iter().map(Into::into).collect(), config: cfg.to_toml()?, threads: cfg.run.threads, device: cfg.run.device.clone(), start: Start::Fresh, progress };
        if dir.join("config.toml").exists() {
            check_saved_config(label, dir, cfg)?;
            if dir.join("job.json").exists() {
                let record = job_record(dir)?;
                // The command holds what the config does not, e.g. the rehearsed run a fine-tuning run started from.
                let ran: Vec<&str> = record["args"].as_array().map_or(vec![], |a| a.iter().filter_map(|v| v.as_str()).collect());
                if !ran.starts_with(command) {
                    bail!("{label}: {} finished as `redm {}`, but this table runs it as `redm {} …`; resume with the command line that started the experiment (above)", dir.display(), ran.join(" "), command.join(" "));
                }
                if record["redm_commit"].as_str().is_some_and(|c| c != run::COMMIT) {
                    eprintln!("warning: {label}: kept a run finished by redm commit {}, this is {}", record["redm_commit"].as_str().unwrap_or("?"), run::COMMIT);
                }
                job.start = Start::Done;
                eprintln!("{label}: finished before, kept ({})", dir.display());
            } else if resumable && dir.join("checkpoints").join("state.json").exists() {
                job.start = Start::Resume;
                eprintln!("{label}: resumes from its last checkpoint ({})", dir.display());
            } else if dir.join("train.log").exists() {
                eprintln!("{label}: nothing to continue, starts again ({})", dir.display());
            }
        }
        Ok(job)
    }

    /// Prepares DIR for the job's process and returns that process's `redm` arguments.
    fn prepare(&self) -> Result<Vec<std::ffi::OsString>> {
        let saved = self.dir.join("config.toml");
        let mut args = self.command.clone();
        if self.start == Start::Resume {
            // `redm train --resume` reads the run's config.toml: the new one runs it where it runs now.
            args.extend(["--resume".into(), self.dir.clone().into(), "--quiet".into()]);
        } else {
            empty_dir(&self.dir)?;
            std::fs::create_dir_all(&self.dir).with_context(|| format!("creating {}", self.dir.display()))?;
            args.extend(["--config".into(), saved.clone().into(), "--run-dir".into(), self.dir.clone().into(), "--quiet".into()]);
        }
        crate::checkpoint::write_atomic(&saved, self.config.as_bytes())?;
        Ok(args)
    }

    /// `redm train` of a run; it resumes unless it is TD3+BC's (which has no per-epoch checkpoint).
    fn train(run: &TrainJob) -> Result<Job> {
        let o = &run.cfg.offline;
        let td3bc = !o.dataset.is_empty() && o.algo == crate::offline::OfflineAlgo::Td3bc;
        let progress = if td3bc {
            Progress { file: "train.csv", column: "step", total: (o.epochs * o.sac_updates_per_epoch.max(1)) as u64, unit: "updates" }
        } else if !o.dataset.is_empty() {
            Progress { file: "epoch.csv", column: "epoch", total: o.epochs as u64, unit: "epochs" }
        } else {
            Progress { file: "iteration.csv", column: "iteration", total: run.cfg.redm.e_total as u64, unit: "iterations" }
        };
        Job::new(&run.label, &run.cfg, &run.dir, &["train"], !td3bc, progress)
    }
}

/// Runs every job as its own `redm` process, `parallel` at a time (each with its config's
/// `run.threads`); each finished job's `job.json` ([`job_record`]) has its wall time. A process per job keeps each run exactly
/// what `redm train` with its config gives alone, whatever runs beside it: LibTorch's random
/// generator and thread pool belong to the process. After a failed job no new one starts; the
/// error names the first that failed (finished runs stay on disk).
fn run_jobs(jobs: &[Job], parallel: usize) -> Result<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    // The running image itself (Linux), which stays valid when a rebuild replaces the file.
    let exe = if cfg!(target_os = "linux") { PathBuf::from("/proc/self/exe") } else { std::env::current_exe().context("locating the redm executable")? };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = jobs.iter().map(|j| if j.threads == 0 { cores } else { j.threads }).max().unwrap_or(1);
    if parallel > 1 && parallel * threads > cores {
        eprintln!("warning: --jobs {parallel} x {threads} LibTorch threads on {cores} cores; `--threads {}` avoids oversubscribing them", (cores / parallel).max(1));
    }
    // The overall bar, and above it one per running job.
    let bars = run::multi_progress();
    let bar = bars.add(run::progress(jobs.len() as u64, "runs"));
    let (next, failed) = (AtomicUsize::new(0), AtomicBool::new(false));
    let first_error: std::sync::Mutex<Option<anyhow::Error>> = Default::default();
    std::thread::scope(|s| {
        for _ in 0..parallel.min(jobs.len()) {
            s.spawn(|| {
                while !failed.load(Ordering::SeqCst) {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(job) = jobs.get(i) else { break };
                    if job.start != Start::Done {
                        let job_bar = bars.insert_before(&bar, run::progress(job.progress.total, job.progress.unit));
                        job_bar.set_message(job.label.clone());
                        let result = run_child(&exe, job, &job_bar);
                        job_bar.finish_and_clear();
                        bars.remove(&job_bar);
                        match result {
                            Ok(t) => bars.suspend(|| eprintln!("{}: done in {t:.0} s ({})", job.label, job.dir.display())),
                            Err(e) => {
                                failed.store(true, Ordering::SeqCst);
                                first_error.lock().expect("no worker panicked").get_or_insert(e);
                            }
                        }
                    }
                    bar.inc(1);
                }
            });
        }
    });
    bar.finish_and_clear();
    match first_error.into_inner().expect("no worker panicked") {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// A finished job's `job.json`: its label, arguments, wall time (`wall_s`, of its last attempt)
/// and whether that attempt resumed a killed one.
fn job_record(dir: &Path) -> Result<serde_json::Value> {
    let path = dir.join("job.json");
    let record = run::read_json(&path)?;
    if !record["wall_s"].is_number() {
        bail!("{}: no wall_s (expected the record `redm experiment` writes when a job finishes)", path.display());
    }
    Ok(record)
}

/// Trains `runs`, each a `redm train` job ([`run_jobs`]).
fn train_all(runs: &[TrainJob], parallel: usize) -> Result<()> {
    run_jobs(&runs.iter().map(Job::train).collect::<Result<Vec<_>>>()?, parallel)
}

/// One job in a child process, its progress on `bar`; returns its wall time and marks it
/// finished (`job.json`, with where this attempt ran). On failure the error names the job and
/// ends with the last lines of its log.
fn run_child(exe: &Path, job: &Job, bar: &indicatif::ProgressBar) -> Result<f64> {
    let t0 = Instant::now();
    let args = job.prepare()?;
    let log_path = job.dir.join("train.log");
    // A resumed job's log continues the killed attempt's.
    let log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path).with_context(|| format!("opening {}", log_path.display()))?;
    let mut command = std::process::Command::new(exe);
    command.args(&args).stdout(log.try_clone()?).stderr(log);
    // The job dies with the thread that waits for it (the experiment's): an orphan would go on
    // writing into a directory that a `--resume` hands to a new process.
    #[cfg(target_os = "linux")]
    unsafe {
        use std::os::unix::process::CommandExt;
        let parent = libc::getpid();
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The experiment died before the signal was armed.
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    let mut child = command.spawn().with_context(|| format!("{}: starting {}", job.label, exe.display()))?;
    let progress = job.dir.join(job.progress.file);
    let mut seen = false;
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) => {}
            Err(e) => {
                let _ = child.kill();
                return Err(e).with_context(|| format!("{}: waiting for its process", job.label));
            }
        }
        if let Some(done) = run::last_csv_value(&progress, job.progress.column) {
            bar.set_position(done as u64);
            // A resumed job starts part-way: its rate counts from here.
            if !seen {
                bar.reset_eta();
                seen = true;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(250));
    };
    if !status.success() {
        let text = std::fs::read_to_string(&log_path).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(20).collect();
        bail!("{}: `redm {}` failed ({status}); the end of {}:\n{}", job.label, args[0].to_string_lossy(), log_path.display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n"));
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let record = json!({
        "label": job.label,
        "args": args.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>(),
        "wall_s": wall_s,
        "resumed": job.start == Start::Resume,
        "threads": job.threads,
        "device": job.device,
        "redm": env!("CARGO_PKG_VERSION"),
        "redm_commit": run::COMMIT,
        "finished_utc": chrono::Utc::now().to_rfc3339(),
    });
    write_json(&job.dir.join("job.json"), &record)?;
    Ok(wall_s)
}

/// A finished run's final policy and candidate set.
fn finished_run(run: &TrainJob, device: Device) -> Result<FinishedRun> {
    let sac = rehearsal::load_policy(&run.cfg, &run.dir, device)?;
    let models = rehearsal::load_candidates(&run.dir, &run.cfg, rehearsal::CandidateSet::Generated, device)?;
    Ok(FinishedRun { sac, models })
}

fn eval_context_policy(sac: &crate::rl::sac::Sac, task: Task, param: f64, episodes: usize, seed: u64, device: Device) -> Result<EvalResult> {
    let mut env = GymEnv::for_task(task, Some(param))?;
    evaluate(&mut env, &mut ContextActor::new(sac, task, device), episodes, seed)
}

/// The online learner of a zero-data expert (`redm expert --learner`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Learner {
    Sac,
    Ppo,
}

impl Learner {
    pub fn name(self) -> &'static str {
        match self {
            Learner::Sac => "sac",
            Learner::Ppo => "ppo",
        }
    }

    /// Each task's expert: its learner, env steps and (SAC) `warmup_hold`. The building-block SAC
    /// where it solves the task in the budget; on MountainCar with its warm-up actions held for 30
    /// steps, since with i.i.d. ones SAC (and 200k steps of PPO) learns to idle at coef 2.0 and
    /// never reaches the goal, while held ones reach it in the warm-up and SAC then scores ~94 from
    /// its 15th episode on; PPO on Acrobot, whose -1-per-step reward SAC does not escape in 50k
    /// steps (every training episode -500, as the random policy, at dt 0.15 and 0.2) while 200k
    /// PPO steps (~2 min) swing up in 118 steps at dt 0.15 (session 63,
    /// results/zero_data_table_s63/).
    fn of(task: Task) -> (Learner, i64, u64) {
        match task {
            Task::InvertedPendulum => (Learner::Sac, 30_000, 1),
            Task::MountainCar => (Learner::Sac, 50_000, 30),
            Task::Acrobot => (Learner::Ppo, 200_000, 1),
            _ => (Learner::Sac, 50_000, 1),
        }
    }

    /// The building-block learner trained online with its section of `config` (`[sac]`, `[ppo]`).
    fn train_online(self, spec: &OnlineSpec, config: &Config, dir: &RunDir) -> Result<OnlineReport> {
        match self {
            Learner::Sac => Ok(sac::train_online(spec, &config.sac, dir)?.1),
            Learner::Ppo => ppo::train_online(spec, &config.ppo, dir),
        }
    }
}

impl std::str::FromStr for Learner {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Learner> {
        match s {
            "sac" => Ok(Learner::Sac),
            "ppo" => Ok(Learner::Ppo),
            other => bail!("unknown learner `{other}`; expected sac or ppo"),
        }
    }
}

/// The online expert of `task` at `param` in a zero-data table ([`Learner::of`]): read from the
/// cache `<runs_dir>/<task>/expert-cache/` where an identical expert (same learner and its config,
/// env parameter, steps, evaluation episodes, seed and redm version) was trained before, or
/// trained as a `redm expert` job into `dir`: experts do not depend on anything ReDM does, and
/// five of them cost ~25 min per zero-data table on 2 cores.
struct Expert {
    cfg: Config,
    learner: Learner,
    steps: i64,
    dir: PathBuf,
    file: PathBuf,
    key: serde_json::Value,
    cached: Option<f64>,
}

impl Expert {
    fn new(config: &Config, task: Task, param: f64, args: &ExperimentArgs, exp: &RunDir) -> Result<Expert> {
        let (learner, steps, warmup_hold) = Learner::of(task);
        let steps = if args.quick { 1_000 } else { steps };
        let mut cfg = config.clone();
        cfg.sac.warmup_hold = warmup_hold;
        cfg.run.task = task;
        cfg.run.param = Some(param);
        cfg.run.seed = args.seeds[0];
        cfg.eval.episodes = if args.quick { 1 } else { config.eval.episodes };
        if args.quick {
            cfg.sac.learning_starts = 500;
            cfg.ppo.rollout_steps = cfg.ppo.rollout_steps.min(512);
        }
        // "seeded": trained from seed_everything(seed), as `redm experiment sac-online` trains;
        // experts cached before were trained from whatever state the table's runs had left the
        // generators in.
        let mut key = json!({"task": task.name(), "param": param, "steps": steps, "episodes": cfg.eval.episodes, "seed": cfg.run.seed, "seeded": true, "redm": env!("CARGO_PKG_VERSION")});
        match learner {
            Learner::Sac => key["sac"] = json!(cfg.sac),
            Learner::Ppo => (key["learner"], key["ppo"]) = (json!("ppo"), json!(cfg.ppo)),
        }
        let (file, cached) = run::cache_entry(&config.run.runs_dir, task.name(), "expert", &format!("{param}_s{}_", cfg.run.seed), &key);
        let cached = cached.context("delete it to retrain")?.and_then(|c| c["final_eval_mean"].as_f64());
        if let Some(r) = cached {
            eprintln!("expert {task} {param}: {r:.1} from {}", file.display());
        }
        Ok(Expert { cfg, learner, steps, dir: exp.path.join(task.name()).join(format!("expert_{param}")), file, key, cached })
    }

    /// The `redm expert` job that trains it (None when cached).
    fn job(&self) -> Result<Option<Job>> {
        let label = format!("expert {} {}", self.cfg.run.task, self.cfg.run.param.unwrap_or(f64::NAN));
        let progress = Progress { file: "episodes.csv", column: "env_step", total: self.steps as u64, unit: "env steps" };
        let steps = self.steps.to_string();
        // SAC, the flag's default, keeps the command (and so `--resume`) of experts from before PPO.
        let mut command = vec!["expert", "--steps", &steps];
        if self.learner != Learner::Sac {
            command.extend(["--learner", self.learner.name()]);
        }
        self.cached.is_none().then(|| Job::new(&label, &self.cfg, &self.dir, &command, false, progress)).transpose()
    }

    /// Its final return: cached, or read from its job's `report.json` (and cached then).
    fn final_return(&self) -> Result<f64> {
        if let Some(r) = self.cached {
            return Ok(r);
        }
        let path = self.dir.join("report.json");
        let report = run::read_json(&path)?;
        let r = report["final_eval_mean"].as_f64().with_context(|| format!("{}: no final_eval_mean", path.display()))?;
        let dir = self.file.parent().expect("a cache entry has a folder");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        write_json(&self.file, &json!({"key": self.key, "final_eval_mean": r, "trained_in": self.dir}))?;
        Ok(r)
    }
}

/// `redm expert` (the job of [`Expert`]): the building-block SAC or PPO trained online on
/// `config`'s task at `run.param` for `steps` env steps from `seed_everything(run.seed)`, evaluated
/// once at the end over `eval.episodes` episodes; writes `report.json` into `dir`.
pub fn train_expert(config: &Config, learner: Learner, steps: i64, dir: &RunDir, device: Device) -> Result<OnlineReport> {
    let spec = OnlineSpec { task: config.run.task, param: config.run.param, total_steps: steps, eval_every: steps, eval_episodes: config.eval.episodes, threshold: None, seed: config.run.seed, device };
    run::seed_everything(spec.seed);
    let report = learner.train_online(&spec, config, dir)?;
    write_json(&dir.path.join("report.json"), &serde_json::to_value(&report)?)?;
    Ok(report)
}

fn eval_random(task: Task, param: f64, episodes: usize, seed: u64) -> Result<EvalResult> {
    let mut env = GymEnv::for_task(task, Some(param))?;
    let mut policy = Policy::Random { act_dim: task.act_dim(), bound: task.action_bound(), rng: rand::rngs::StdRng::seed_from_u64(seed) };
    evaluate(&mut env, &mut policy, episodes, seed)
}

/// Per-iteration metric of a ReDM run.
fn iteration_series(dir: &Path, key: &str) -> Result<Vec<f64>> {
    run::stream_series(dir, "iteration", key)
}

fn mean_over(series: &[Vec<f64>]) -> Vec<f64> {
    let n = series.iter().map(|s| s.len()).min().unwrap_or(0);
    (0..n).map(|i| series.iter().map(|s| s[i]).sum::<f64>() / series.len() as f64).collect()
}

/// Paper Section 4.1 / Figure 1, 2, 11: ReDM trained once per env and seed without data,
/// evaluated on all five parameter values, against the random policy and an online expert
/// ([`Learner::of`]).
fn zero_data(config: &Config, overrides: &[Override], args: &ExperimentArgs, device: Device) -> Result<()> {
    let tasks = args.tasks(config, &[Task::InvertedPendulum, Task::MountainCar, Task::Acrobot]);
    let mut exp_cfg = config.clone();
    exp_cfg.run.task = tasks[0];
    exp_cfg.run.seed = args.seeds[0];
    let exp = args.dir(&exp_cfg, "experiment-zero-data")?;
    let mut csv = String::from("task,param,redm_mean,redm_std,random_mean,random_std,expert,relative,beats_random_2se,seeds_above_random,seeds,redm_per_seed\n");
    let mut md = String::from("| task | parameter | ReDM | random | expert (online) | relative score | ReDM > random + 2 SE | seeds above random | ReDM per seed |\n|---|---|---|---|---|---|---|---|---|\n");
    let (mut fig1, mut fig2, mut fig11) = (vec![], vec![], vec![]);
    let mut runs_md = String::from("| task | seed | training wall time (s) | peak RSS (MiB) |\n|---|---|---|---|\n");
    let start = Instant::now();
    let mut runs = Vec::new();
    let mut experts = Vec::new();
    for &task in &tasks {
        for &seed in &args.seeds {
            let label = format!("zero-data {task} seed {seed}");
            runs.push(TrainJob { label, cfg: task_config(task, overrides, args, seed)?, dir: exp.path.join(task.name()).join(format!("seed_{seed}")) });
        }
        for &param in task.param().paper_values {
            experts.push(Expert::new(&args.task_config_or(task, config, overrides)?, task, param, args, &exp)?);
        }
    }
    // The experts that are not cached train in the same queue, after the runs.
    let mut jobs = runs.iter().map(Job::train).collect::<Result<Vec<_>>>()?;
    for e in &experts {
        jobs.extend(e.job()?);
    }
    run_jobs(&jobs, args.jobs)?;
    let training_wall = start.elapsed().as_secs_f64();
    // Each run's policy and candidates are loaded when its turn comes, not all at once.
    let mut finished = runs.iter();
    let mut expert_returns = experts.iter().map(Expert::final_return).collect::<Result<Vec<_>>>()?.into_iter();
    for &task in &tasks {
        let p = task.param();
        let episodes = if args.quick { 1 } else { config.eval.episodes };
        // ReDM per seed: returns[param][seed].
        let mut redm: Vec<Vec<f64>> = vec![vec![]; p.paper_values.len()];
        let (mut err, mut err_rand, mut curves) = (vec![], vec![], vec![]);
        for &seed in &args.seeds {
            let job = finished.next().expect("one run per task and seed");
            let run = finished_run(job, device)?;
            let peak = iteration_series(&job.dir, "peak_rss_mib")?.last().copied().unwrap_or(f64::NAN);
            let record = job_record(&job.dir)?;
            let resumed = if record["resumed"] == true { " (resumed: its last attempt)" } else { "" };
            runs_md += &format!("| {task} | {seed} | {:.0}{resumed} | {peak:.0} |\n", record["wall_s"].as_f64().unwrap_or(f64::NAN));
            for (i, &param) in p.paper_values.iter().enumerate() {
                redm[i].push(eval_context_policy(&run.sac, task, param, episodes, seed + 20_000, device)?.mean);
            }
            err.push(iteration_series(&job.dir, "min_model_error")?);
            err_rand.push(iteration_series(&job.dir, "min_model_error_random")?);
            curves.push(iteration_series(&job.dir, "real_return_mean")?);
            eprintln!("zero-data {task} seed {seed}: returns {:?} ({:.0} s so far)", redm.iter().map(|v| v.last().copied().unwrap_or(f64::NAN)).collect::<Vec<_>>(), start.elapsed().as_secs_f64());
        }
        let x: Vec<usize> = (1..=err.first().map(|e| e.len()).unwrap_or(0)).collect();
        fig2.push(json!({"label": format!("{task} ReDM"), "x": x, "y": mean_over(&err)}));
        fig2.push(json!({"label": format!("{task} M^random"), "x": x, "y": mean_over(&err_rand)}));
        fig11.push(json!({"label": format!("{task} (param {})", p.default), "x": x, "y": mean_over(&curves)}));
        let mut rel_series = vec![];
        for (i, &param) in p.paper_values.iter().enumerate() {
            let randoms: Vec<f64> = args.seeds.iter().map(|&s| eval_random(task, param, episodes, s + 20_000).map(|r| r.mean)).collect::<Result<_>>()?;
            let expert = expert_returns.next().expect("one expert per task and parameter");
            let (rm, rs) = mean_std(&redm[i]);
            let (qm, qs) = mean_std(&randoms);
            let k = (args.seeds.len() as f64).sqrt();
            // An expert that is not above the random policy (by 2 SE of its mean) leaves nothing to
            // score against: 0/0 or an arbitrarily large ratio, so no number.
            let rel = if expert > qm + 2.0 * qs / k { (rm - qm) / (expert - qm) } else { f64::NAN };
            let beats = rm - qm > 2.0 * ((rs / k).powi(2) + (qs / k).powi(2)).sqrt();
            // Paired by seed (both evaluated on the episodes of seed + 20000): a heavy-tailed
            // spread over seeds can fail the 2-SE test on the mean while every seed is above.
            let above = redm[i].iter().zip(&randoms).filter(|(r, q)| r > q).count();
            let per_seed = |sep: &str| redm[i].iter().map(|r| format!("{r:.1}")).collect::<Vec<_>>().join(sep);
            csv += &format!("{},{param},{rm},{rs},{qm},{qs},{expert},{rel},{beats},{above},{},{}\n", task.name(), args.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(";"), per_seed(";"));
            let rel_cell = if rel.is_nan() { "n/a (expert not above random)".to_string() } else { format!("{rel:.2}") };
            md += &format!("| {task} | {} = {param} | {rm:.1} ± {rs:.1} | {qm:.1} ± {qs:.1} | {expert:.1} | {rel_cell} | {} | {above}/{} | {} |\n", p.name, if beats { "yes" } else { "no" }, args.seeds.len(), per_seed(" / "));
            rel_series.push(rel);
        }
        fig1.push(json!({"label": task.name(), "x": (1..=p.paper_values.len()).collect::<Vec<_>>(), "y": rel_series}));
    }
    let wall = start.elapsed().as_secs_f64();
    let expert_learners = tasks
        .iter()
        .filter_map(|&t| experts.iter().find(|e| e.cfg.run.task == t).map(|e| format!("{} on {t}, {} env steps", e.learner.name().to_uppercase(), e.steps)))
        .collect::<Vec<_>>()
        .join("; ");
    md = format!(
        "# Zero-data ReDM (paper Section 4.1)\n\nSeeds {:?}; each ReDM run trained once per env and seed with the config {}{}, never seeing the parameter, then evaluated with {} deterministic episodes per parameter. Random: uniform actions, same episodes. Expert: trained online on each true env (seed {}; {}). Relative score = (ReDM - random) / (expert - random). Wall time {wall:.0} s.\n\n{md}\n## Runs\n\nEach run (`redm train`) and each expert not in the cache (`redm expert`) is a process of its own, {} at a time; the {} runs and {} experts took {training_wall:.0} s{}. Peak RSS is each run's high-water mark (Linux VmHWM, `peak_rss_mib` of its `iteration.csv`).\n\n{runs_md}",
        args.seeds,
        args.config_source("`configs/<task>.toml`"),
        if args.quick { " (quick settings)" } else { "" },
        if args.quick { 1 } else { config.eval.episodes },
        args.seeds[0],
        expert_learners,
        args.jobs,
        runs.len(),
        jobs.len() - runs.len(),
        if args.resume.is_some() { " in this `--resume`, which kept those finished before" } else { "" }
    );
    std::fs::write(exp.path.join("zero_data.csv"), &csv)?;
    write_summary(&exp.path, &md)?;
    run::plot(&json!({"title": "Figure 1: relative performance of ReDM", "xlabel": "parameter index (see table)", "ylabel": "(ReDM - random) / (expert - random)", "series": fig1}), &exp.path.join("plots/figure1_relative_performance.png"))?;
    run::plot(&json!({"title": "Figure 2: minimal model error", "xlabel": "candidate models", "ylabel": "min_M ||M(s,a) - s'||^2", "logy": true, "series": fig2}), &exp.path.join("plots/figure2_min_model_error.png"))?;
    run::plot(&json!({"title": "Figure 11: ReDM learning curves (default parameter)", "xlabel": "candidate models", "ylabel": "real return", "series": fig11}), &exp.path.join("plots/figure11_learning_curves.png"))?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}

/// Paper Section 4.2 / Figure 6: ReDM, no diversity, no eligibility and M^random on
/// InvertedPendulum; the policy after the last candidate evaluated in each candidate against the
/// real environment, from the same real initial states.
fn ablation(config: &Config, overrides: &[Override], args: &ExperimentArgs, device: Device) -> Result<()> {
    let task = Task::InvertedPendulum;
    let mut exp_cfg = config.clone();
    exp_cfg.run.task = task;
    exp_cfg.run.seed = args.seeds[0];
    let exp = args.dir(&exp_cfg, "experiment-ablation")?;
    let variants = [Ablation::None, Ablation::NoDiversity, Ablation::NoEligibility, Ablation::RandomModels];
    let steps = 100i64;
    let mut md = format!("| variant | real return (gravity 1.0) | policy return in its candidates ({steps} steps) | real return ({steps} steps) |\n|---|---|---|---|\n");
    let mut fig6 = vec![];
    let names = variants.iter().map(|v| Ok(serde_json::to_value(v)?.as_str().unwrap_or("?").to_string())).collect::<Result<Vec<_>>>()?;
    let mut jobs = Vec::new();
    for name in &names {
        for &seed in &args.seeds {
            let mut ov = overrides.to_vec();
            ov.push(Override::flag("ablation", "redm.ablation", name.as_str()));
            if !args.quick {
                // Figure 6 looks at the first 10 candidates.
                ov.insert(0, Override::set("redm.e_total=10"));
            }
            jobs.push(TrainJob { label: format!("ablation {name} seed {seed}"), cfg: task_config(task, &ov, args, seed)?, dir: exp.path.join(name).join(format!("seed_{seed}")) });
        }
    }
    train_all(&jobs, args.jobs)?;
    let mut finished = jobs.iter();
    for name in names {
        let (mut finals, mut in_models, mut real_short) = (vec![], vec![], vec![]);
        for &seed in &args.seeds {
            let job = finished.next().expect("one run per variant and seed");
            let trained = finished_run(job, device)?;
            let episodes = job.cfg.eval.episodes;
            finals.push(eval_context_policy(&trained.sac, task, 1.0, episodes, seed + 20_000, device)?.mean);
            // Same real initial states for the candidates and the real env.
            let mut env = GymEnv::for_task(task, Some(1.0))?;
            let mut starts: Vec<f32> = Vec::new();
            let mut real = Vec::new();
            for e in 0..episodes.max(5) as u64 {
                let obs = env.reset(Some(seed + 30_000 + e))?;
                starts.extend(&obs);
                let mut actor = ContextActor::new(&trained.sac, task, device);
                let (mut o, mut ret) = (obs, 0.0);
                for _ in 0..steps {
                    let st = env.step(&actor.act(&o))?;
                    ret += st.reward;
                    if st.done() {
                        break;
                    }
                    o = st.obs;
                }
                real.push(ret);
            }
            let starts = Tensor::from_slice(&starts).view([-1, task.obs_dim() as i64]).to_device(device);
            let stacked = crate::dynamics::GaussianEnsemble::stack(&trained.models.iter().collect::<Vec<_>>())?;
            // The model rollouts sample; their draws depend on the seed alone.
            tch::manual_seed(seed as i64 + 40_000);
            let r = rehearsal::returns_in_models(&stacked, &trained.sac, task, &starts, steps);
            let real_mean = real.iter().sum::<f64>() / real.len() as f64;
            if seed == args.seeds[0] {
                let mut rel: Vec<f64> = r.iter().map(|x| x - real_mean).collect();
                rel.sort_by(|a, b| a.total_cmp(b));
                fig6.push(json!({"label": name, "x": (1..=rel.len()).collect::<Vec<_>>(), "y": rel}));
            }
            in_models.push(r.iter().sum::<f64>() / r.len().max(1) as f64);
            real_short.push(real_mean);
        }
        let ((fm, fs), (im, is), (rm, rs)) = (mean_std(&finals), mean_std(&in_models), mean_std(&real_short));
        md += &format!("| {name} | {fm:.1} ± {fs:.1} | {im:.1} ± {is:.1} | {rm:.1} ± {rs:.1} |\n");
    }
    let md = format!("# Ablation on InvertedPendulum (paper Section 4.2)\n\nSeeds {:?}{}.\n\n{md}", args.seeds, if args.quick { ", quick settings" } else { ", 10 candidates per run" });
    write_summary(&exp.path, &md)?;
    run::plot(&json!({"title": "Figure 6: sorted (return in candidate - real return)", "xlabel": "candidate (sorted)", "ylabel": "relative performance", "series": fig6}), &exp.path.join("plots/figure6_relative_performance.png"))?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}

/// Paper Section 4.1 / Figure 3: the rehearsed policy fine-tuned with a few real trajectories
/// against the same architecture trained from scratch on the same data budget, at several
/// gravities of InvertedPendulum (or `--task`'s parameters).
fn finetune_experiment(config: &Config, overrides: &[Override], args: &ExperimentArgs) -> Result<()> {
    let task = if args.task_given { config.run.task } else { Task::InvertedPendulum };
    let p = task.param();
    let params: Vec<f64> = if args.quick { vec![p.default] } else { vec![p.paper_values[0], p.default, p.paper_values[p.paper_values.len() - 1]] };
    let mut exp_cfg = config.clone();
    exp_cfg.run.task = task;
    exp_cfg.run.seed = args.seeds[0];
    let exp = args.dir(&exp_cfg, "experiment-finetune")?;
    let mut ft_ov: Vec<Override> = overrides.to_vec();
    if args.quick {
        ft_ov.extend(["finetune.episodes=2", "finetune.eval_at=[0,1,2]", "finetune.updates_per_step=2"].iter().map(|s| Override::set(s)));
    }
    // results[param][method] = per seed, the points.
    let methods = ["redm", "scratch"];
    let mut results: Vec<Vec<Vec<Vec<crate::finetune::FinetunePoint>>>> = vec![vec![vec![]; methods.len()]; params.len()];
    let start = Instant::now();
    // The rehearsed policies: `--from`'s, or a run per seed.
    let runs: Vec<TrainJob> = match &args.from {
        Some(_) => vec![],
        None => args.seeds.iter().map(|&seed| Ok(TrainJob { label: format!("finetune {task} rehearsal seed {seed}"), cfg: task_config(task, overrides, args, seed)?, dir: exp.path.join("rehearsal").join(format!("seed_{seed}")) })).collect::<Result<_>>()?,
    };
    let rehearsed: Vec<(Config, PathBuf)> = match &args.from {
        Some(dir) => vec![(Config::load(Some(&dir.join("config.toml")), &[])?, dir.clone()); args.seeds.len()],
        None => runs.iter().map(|r| (r.cfg.clone(), r.dir.clone())).collect(),
    };
    // Every fine-tuning run is a `redm finetune` job of the rehearsed run, after the rehearsals;
    // all are checked before anything trains.
    let mut tunes = Vec::new();
    let mut tuned = Vec::new();
    let mut settings = None;
    for (&seed, (rehearsed_cfg, rehearsed_dir)) in args.seeds.iter().zip(&rehearsed) {
        let rehearsed_dir = rehearsed_dir.to_str().with_context(|| format!("{}: not a UTF-8 path", rehearsed_dir.display()))?;
        for (i, &param) in params.iter().enumerate() {
            for (j, &method) in methods.iter().enumerate() {
                let mut ov = ft_ov.clone();
                ov.push(Override::flag("param", "run.param", param));
                ov.push(Override::flag("seed", "run.seed", seed as i64));
                let mut cfg = Config::from_toml(&rehearsed_cfg.to_toml()?, "the rehearsed run's config", &ov)?;
                // Where the table runs, not where a `--from` run was trained.
                cfg.run.threads = config.run.threads;
                cfg.run.device.clone_from(&config.run.device);
                settings.get_or_insert_with(|| (cfg.finetune.clone(), cfg.eval.episodes));
                let label = format!("finetune {task} {}={param} {method} seed {seed}", p.name);
                let dir = exp.path.join(format!("{}_{param}/{method}/seed_{seed}", p.name));
                let command: &[&str] = if method == "scratch" { &["finetune", rehearsed_dir, "--scratch"] } else { &["finetune", rehearsed_dir] };
                let progress = Progress { file: "finetune.csv", column: "episodes", total: cfg.finetune.episodes as u64, unit: "episodes" };
                tunes.push(Job::new(&label, &cfg, &dir, command, false, progress)?);
                tuned.push((i, j, label, dir));
            }
        }
    }
    train_all(&runs, args.jobs)?;
    run_jobs(&tunes, args.jobs)?;
    for (i, j, label, dir) in tuned {
        let points = crate::finetune::read_points(&dir)?;
        eprintln!("{label}: {:?}", points.iter().map(|q| q.return_mean).collect::<Vec<_>>());
        results[i][j].push(points);
    }
    let eval_at: Vec<usize> = results[0][0][0].iter().map(|q| q.episodes).collect();
    let mut md = format!("| {} | method | {} |\n|---|---|{}\n", p.name, eval_at.iter().map(|e| format!("after {e} episodes")).collect::<Vec<_>>().join(" | "), "---|".repeat(eval_at.len()));
    let mut csv = String::from("param,method,episodes,env_steps_mean,return_mean,return_std,seeds\n");
    let mut series = vec![];
    for (i, &param) in params.iter().enumerate() {
        for (j, method) in methods.iter().enumerate() {
            let runs = &results[i][j];
            let mut cells = vec![];
            let mut ys = vec![];
            for k in 0..eval_at.len() {
                let (m, sd) = mean_std(&runs.iter().map(|r| r[k].return_mean).collect::<Vec<_>>());
                let steps = runs.iter().map(|r| r[k].env_steps as f64).sum::<f64>() / runs.len() as f64;
                cells.push(format!("{m:.1} ± {sd:.1}"));
                csv += &format!("{param},{method},{},{steps},{m},{sd},{}\n", eval_at[k], args.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(";"));
                ys.push(m);
            }
            md += &format!("| {param} | {method} | {} |\n", cells.join(" | "));
            series.push(json!({"label": format!("{method}, {} {param}", p.name), "x": eval_at, "y": ys}));
        }
    }
    let md = format!(
        "# Fine-tuning with a few trajectories (paper Figure 3)\n\nTask {task}; seeds {:?}; rehearsed policy {}; `redm` continues SAC on the rehearsed adaptive policy, `scratch` trains the same architecture from a fresh init on the same number of real episodes ({} SAC updates per env step, {} rehearsal rollouts in the rehearsed run's candidates per episode, deterministic evaluation with {} episodes). Each fine-tuning run is a `redm finetune` process (`--scratch` for scratch), {} at a time. Wall time {:.0} s.\n\n{md}",
        args.seeds,
        args.from.as_ref().map_or("trained per seed with the shipped config".to_string(), |d| d.display().to_string()),
        settings.as_ref().map_or(0, |(f, _)| f.updates_per_step),
        settings.as_ref().map_or(0, |(f, _)| f.model_rollouts_per_episode),
        settings.as_ref().map_or(0, |(_, episodes)| *episodes),
        args.jobs,
        start.elapsed().as_secs_f64()
    );
    std::fs::write(exp.path.join("finetune.csv"), &csv)?;
    write_summary(&exp.path, &md)?;
    run::plot(&json!({"title": format!("Figure 3: fine-tuning on {}", task.gym_id()), "xlabel": "real episodes", "ylabel": "return", "series": series}), &exp.path.join("plots/figure3_finetune.png"))?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}

/// Where an offline table keeps the `kind` dataset of `task` ([`dataset`]).
fn dataset_file(exp: &RunDir, task: Task, kind: crate::collect::Kind) -> PathBuf {
    exp.path.join("data").join(format!("{}-{kind}.hdf5", task.name()))
}

/// The `kind` dataset of `task` for an offline table: collected as `redm collect` does (from
/// `seed_everything(seed)`, at gravity 1.0) into `<exp>/data/<task>-<kind>.hdf5`, with a subset
/// per nonzero entry of `sizes`. `<exp>/data/<task>-<kind>.json` marks it complete with its seed
/// and `collect` settings: a resumed table reuses it (refusing other settings) and cuts from it
/// only the subsets it lacks, so every run of a table trains on the same file.
fn dataset(exp: &RunDir, task: Task, kind: crate::collect::Kind, base: &Config, seed: u64, sizes: &[usize], device: Device) -> Result<()> {
    let file = dataset_file(exp, task, kind);
    let data = exp.path.join("data");
    let marker = file.with_extension("json");
    let subsets: Vec<usize> = sizes.iter().copied().filter(|&k| k > 0).collect();
    let settings = json!({"seed": seed, "param": 1.0, "collect": base.collect});
    if marker.exists() && file.exists() {
        let record = run::read_json(&marker)?;
        if record["settings"] != settings {
            bail!("{}: {} was collected with {} but this table asks for {}; resume with the command line that started the experiment (above)", file.display(), marker.display(), record["settings"], settings);
        }
        let missing: Vec<usize> = subsets.iter().copied().filter(|&k| !crate::collect::subset_path(&file, k).exists()).collect();
        if !missing.is_empty() {
            let all = crate::datasets::load(&file, task)?;
            for k in missing {
                crate::datasets::write_d4rl(&crate::collect::subset_path(&file, k), &all.subset(k, seed)?)?;
            }
        }
        eprintln!("{task} {kind} data: collected before ({})", file.display());
        return Ok(());
    }
    let mut cfg = base.clone();
    cfg.run.seed = seed;
    cfg.run.param = Some(1.0);
    cfg.run.runs_dir.clone_from(&data);
    std::fs::create_dir_all(&data).with_context(|| format!("creating {}", data.display()))?;
    run::seed_everything(seed);
    let collected = crate::collect::collect(&cfg, kind, Some(&file), &subsets, device)?;
    write_json(&marker, &json!({"file": collected.file, "subsets": collected.subsets, "settings": settings, "collected_in": collected.run.path}))?;
    Ok(())
}

/// The offline tables of paper Section 4.3, one mechanism for both:
/// - `limited-data` (Table 1 / 4): HalfCheetah and Hopper random data cut to 200 and 5000
///   transitions; ReDM-o, MAPLE, MOPO, TD3+BC; evaluated in the data's own env.
/// - `mismatch` (Table 5): random and medium data from gravity 1.0, evaluated at gravity 0.5, 1.0
///   and 1.5; matched (1.0) and mismatched (0.5, 1.5) averages.
/// Datasets are made by `redm collect` inside the experiment (D4RL cannot be downloaded here).
/// Normalised scores use D4RL's reference returns.
fn offline_experiment(name: &str, config: &Config, overrides: &[Override], args: &ExperimentArgs, device: Device) -> Result<()> {
    use crate::collect::{self, Kind as DataKind};
    let limited = name == "limited-data";
    let tasks = args.tasks(config, &[Task::HalfCheetah, Task::Hopper]);
    let (kinds, sizes, eval_params): (Vec<DataKind>, Vec<usize>, Vec<f64>) = if limited {
        (vec![DataKind::Random], if args.quick { vec![200] } else { vec![200, 5000] }, vec![1.0])
    } else {
        (if args.quick { vec![DataKind::Random] } else { vec![DataKind::Random, DataKind::Medium] }, vec![0], if args.quick { vec![1.0, 1.5] } else { vec![0.5, 1.0, 1.5] })
    };
    let kinds = args.kinds.clone().unwrap_or(kinds);
    let sizes = args.sizes.clone().unwrap_or(sizes);
    let algos: Vec<&str> = args.algos.as_ref().map_or_else(|| crate::offline::OfflineAlgo::ALL.to_vec(), |a| a.clone()).into_iter().map(|a| a.name()).collect();
    let mut exp_cfg = config.clone();
    exp_cfg.run.task = tasks[0];
    exp_cfg.run.seed = args.seeds[0];
    let exp = args.dir(&exp_cfg, &format!("experiment-{name}"))?;
    let quick_ov: Vec<Override> = if args.quick {
        ["collect.size=2000", "collect.medium_max_steps=2000", "collect.eval_every=1000", "sac.learning_starts=500", "offline.epochs=2", "offline.sac_updates_per_epoch=10", "offline.eval_every=2", "offline.generation_interval=2", "offline.planner_steps=100", "offline.pretrain_epochs=1", "offline.rollout_batch=32", "dynamics.max_epochs=3", "redm.e_model=1", "redm.generation_rollouts=4", "redm.planner_trajectories=4", "redm.horizon=5", "offline.rollout_horizon=5", "eval.episodes=1"]
            .iter()
            .map(|s| Override::set(s))
            .collect()
    } else {
        vec![]
    };
    let mut csv = String::from("task,data,size,algo,eval_param,score_mean,score_std,return_mean,seeds\n");
    let mut md = format!("| data | algorithm | {} |\n|---|---|{}\n", eval_params.iter().map(|p| format!("gravity {p}")).collect::<Vec<_>>().join(" | ") + if limited { "" } else { " | matched | mismatched" }, "---|".repeat(eval_params.len() + if limited { 0 } else { 2 }));
    let start = Instant::now();
    // Rows of the table: (task, dataset label, kind, size, algorithm), each trained once per seed.
    let mut rows: Vec<(Task, String, DataKind, usize, &str)> = Vec::new();
    let mut runs = Vec::new();
    let mut datasets = Vec::new();
    for &task in &tasks {
        let mut base: Vec<Override> = quick_ov.clone();
        base.extend(overrides.iter().filter(|o| !o.assignment.starts_with("run.task=")).cloned());
        for &kind in &kinds {
            let file = dataset_file(&exp, task, kind);
            datasets.push((task, kind, args.task_base(task, &base)?));
            for &size in &sizes {
                let path = if size > 0 { collect::subset_path(&file, size) } else { file.clone() };
                let label = format!("{}-{kind}{}", task.name(), if size > 0 { format!("-{size}") } else { String::new() });
                for &algo in &algos {
                    for &seed in &args.seeds {
                        let mut ov = base.clone();
                        ov.push(Override::flag("seed", "run.seed", seed as i64));
                        ov.push(Override::flag("dataset", "offline.dataset", path.to_string_lossy().as_ref()));
                        ov.push(Override::flag("param", "run.param", 1.0));
                        ov.push(Override::flag("algo", "offline.algo", algo));
                        runs.push(TrainJob { label: format!("{name} {label} {algo} seed {seed}"), cfg: args.task_base(task, &ov)?, dir: exp.path.join(&label).join(algo).join(format!("seed_{seed}")) });
                    }
                    rows.push((task, label.clone(), kind, size, algo));
                }
            }
        }
    }
    // Every run is checked before a dataset is collected or cut.
    let jobs = runs.iter().map(Job::train).collect::<Result<Vec<_>>>()?;
    for (task, kind, base) in &datasets {
        dataset(&exp, *task, *kind, base, args.seeds[0], &sizes, device)?;
    }
    run_jobs(&jobs, args.jobs)?;
    let mut figures: std::collections::BTreeMap<String, Vec<serde_json::Value>> = Default::default();
    let mut finished = runs.iter();
    for (task, label, kind, size, algo) in rows {
        // scores[param][seed]
        let mut curves: Vec<Vec<f64>> = Vec::new();
        let mut scores: Vec<Vec<f64>> = vec![vec![]; eval_params.len()];
        let mut returns: Vec<Vec<f64>> = vec![vec![]; eval_params.len()];
        // The epochs evaluated (the same for every seed of a row).
        let mut epochs = Vec::new();
        for &seed in &args.seeds {
            let run = finished.next().expect("one run per row and seed");
            let episodes = run.cfg.eval.episodes;
            let eval_at = |actor: &mut dyn crate::eval::Actor, param: f64| -> Result<f64> {
                let mut env = GymEnv::for_task(task, Some(param))?;
                Ok(evaluate(&mut env, actor, episodes, seed + 20_000)?.mean)
            };
            let rets: Vec<f64> = if run.cfg.offline.algo == crate::offline::OfflineAlgo::Td3bc {
                let td3 = crate::offline::load_td3bc(&run.cfg, &run.dir, device)?;
                let (steps, y) = run::stream_xy(&run.dir, "eval", "step", "eval_return_mean")?;
                epochs = steps.iter().map(|s| s / run.cfg.offline.sac_updates_per_epoch.max(1) as f64).collect();
                curves.push(y);
                eval_params.iter().map(|&p| eval_at(&mut crate::rl::td3bc::Td3BcActor(&td3), p)).collect::<Result<_>>()?
            } else {
                let sac = rehearsal::load_policy(&run.cfg, &run.dir, device)?;
                let (x, y) = run::stream_xy(&run.dir, "epoch", "epoch", "real_return_mean")?;
                epochs = x;
                curves.push(y);
                eval_params.iter().map(|&p| eval_at(&mut ContextActor::new(&sac, task, device), p)).collect::<Result<_>>()?
            };
            for (i, r) in rets.iter().enumerate() {
                returns[i].push(*r);
                scores[i].push(crate::datasets::normalized_score(task.name(), *r).unwrap_or(f64::NAN));
            }
            eprintln!("{}: returns {rets:?}", run.label);
        }
        let y = mean_over(&curves);
        figures.entry(label.clone()).or_default().push(json!({"label": algo, "x": epochs[..y.len()], "y": y}));
        let mut cells = Vec::new();
        for (i, &p) in eval_params.iter().enumerate() {
            let (m, sd) = mean_std(&scores[i]);
            cells.push(format!("{m:.1} ± {sd:.1}"));
            csv += &format!("{},{kind},{size},{algo},{p},{m},{sd},{},{}\n", task.name(), mean_std(&returns[i]).0, args.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(";"));
        }
        if !limited {
            let per_seed = |keep: &dyn Fn(f64) -> bool| -> Vec<f64> {
                (0..args.seeds.len()).map(|k| { let v: Vec<f64> = eval_params.iter().enumerate().filter(|(_, p)| keep(**p)).map(|(i, _)| scores[i][k]).collect(); v.iter().sum::<f64>() / v.len().max(1) as f64 }).collect()
            };
            let (mm, ms) = mean_std(&per_seed(&|p| (p - 1.0).abs() < 1e-9));
            let (xm, xs) = mean_std(&per_seed(&|p| (p - 1.0).abs() >= 1e-9));
            cells.push(format!("{mm:.1} ± {ms:.1}"));
            cells.push(format!("{xm:.1} ± {xs:.1}"));
        }
        md += &format!("| {label} | {algo} | {} |\n", cells.join(" | "));
    }
    let first = args.task_base(tasks[0], &quick_ov)?;
    let md = format!(
        "# {} (paper Section 4.3)\n\nD4RL-normalised scores (mean ± std over seeds {:?}) of policies trained on redm-collected data from gravity 1.0 (`redm collect`, {} transitions per dataset{}), evaluated with {} deterministic episodes. Configs: {}{}. Wall time {:.0} s.\n\n{md}",
        if limited { "Limited data: Table 1 / Table 4" } else { "Mismatched dynamics: Table 5" },
        args.seeds,
        first.collect.size,
        if limited { ", cut to the sizes in the first column" } else { "" },
        first.eval.episodes,
        args.config_source("`configs/<task>.toml` (Table 3)"),
        if args.quick { ", quick settings" } else { "" },
        start.elapsed().as_secs_f64()
    );
    for (label, series) in &figures {
        run::plot(&json!({"title": format!("{label}: real return during training (gravity 1.0)"), "xlabel": "epoch", "ylabel": "return", "series": series}), &exp.path.join(format!("plots/curve_{label}.png")))?;
    }
    std::fs::write(exp.path.join(format!("{}.csv", name.replace('-', "_"))), &csv)?;
    write_summary(&exp.path, &md)?;
    println!("{md}\nwritten to {}", exp.path.display());
    Ok(())
}
