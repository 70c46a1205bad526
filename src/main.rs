//! The `redm` command line. Every subcommand resolves its config first (file, then `--set`, then
//! dedicated flags), so a bad config exits non-zero before any run directory exists.

use anyhow::{bail, Result};
use clap::{Args, Parser, Subcommand};
use redm::config::{Config, Override};
use redm::eval::{evaluate, Policy};
use redm::gym::GymEnv;
use redm::run::{self, write_json, RunDir};
use redm::offline::OfflineAlgo;
use redm::tasks::Task;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "redm", version, about = "Policy Rehearsing (ReDM / ReDM-o): train adaptive policies on generated dynamics models")]
struct Cli {
    #[command(flatten)]
    common: Common,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args)]
struct Common {
    /// TOML config file (see configs/); without it the embedded default is used. `redm experiment`
    /// takes one per task (repeat the flag), e.g. the zero-data table's three tasks.
    #[arg(long, global = true, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// Override a config key, e.g. `--set run.seed=3` (repeatable, applied in order after --config);
    /// `--set ppo.target_kl=` (nothing after `=`) removes an optional key.
    #[arg(long = "set", global = true, value_name = "SECTION.KEY=VALUE")]
    set: Vec<String>,
    /// Seed for tch, the Rust RNGs and the environments (overrides run.seed).
    #[arg(long, global = true)]
    seed: Option<u64>,
    /// cpu, cuda, cuda:N or auto (overrides run.device).
    #[arg(long, global = true)]
    device: Option<String>,
    /// LibTorch intra-op threads, 0 = all cores (overrides run.threads).
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// No progress bars (they are also hidden when stderr is not a terminal).
    #[arg(long, global = true)]
    quiet: bool,
}

/// The task and the parameter of its real environment.
#[derive(Args)]
struct TaskArgs {
    /// Task name (`redm envs` lists them); overrides run.task.
    #[arg(long)]
    task: Option<String>,
    /// Parameter of the real environment (gravity scale, coef or dt); overrides run.param.
    #[arg(long)]
    param: Option<f64>,
}

#[derive(Subcommand)]
enum Command {
    /// Train ReDM (zero data) or ReDM-o (offline data) on the configured task.
    Train {
        #[command(flatten)]
        task: TaskArgs,
        /// Continue a killed run from its last checkpoint.
        #[arg(long, value_name = "RUN_DIR")]
        resume: Option<PathBuf>,
        /// Write the run into this directory instead of a new `<runs_dir>/<task>/<algo>/<time>_s<seed>/`.
        #[arg(long, value_name = "DIR", conflicts_with = "resume")]
        run_dir: Option<PathBuf>,
        /// Offline data (D4RL HDF5 file or Minari dataset): trains ReDM-o or a baseline (offline.dataset).
        #[arg(long, value_name = "FILE")]
        dataset: Option<String>,
        /// With --dataset: redm-o, maple, mopo or td3bc (offline.algo).
        #[arg(long)]
        algo: Option<String>,
    },
    /// Evaluate a policy in the real environment; prints mean ± std and writes eval.json.
    Eval {
        #[command(flatten)]
        task: TaskArgs,
        /// `random`, or an exported policy (policy.pt) / run directory.
        #[arg(long)]
        policy: Option<String>,
        /// Number of episodes (overrides eval.episodes); episode i is seeded with seed + i.
        #[arg(long)]
        episodes: Option<usize>,
        /// Also write the result JSON here.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// Export a trained policy as TorchScript (+ JSON description and safetensors weights).
    Export {
        /// Run directory of a finished or interrupted training run.
        run_dir: PathBuf,
    },
    /// Fine-tune a rehearsed policy with a few online trajectories from the real environment.
    Finetune {
        /// Run directory of the rehearsed policy (its config.toml is the config unless --config
        /// is given).
        #[arg(value_name = "RUN_DIR")]
        rehearsed: PathBuf,
        #[command(flatten)]
        task: TaskArgs,
        /// Number of online episodes.
        #[arg(long)]
        episodes: Option<usize>,
        /// Start from a fresh policy of the config's architecture instead of the rehearsed one
        /// (the same episodes and updates): the baseline of paper Figure 3.
        #[arg(long)]
        scratch: bool,
        /// Write the fine-tuning run into this directory instead of a new `<runs_dir>/<task>/finetune/<time>_s<seed>/`.
        #[arg(long, value_name = "DIR")]
        run_dir: Option<PathBuf>,
    },
    /// Collect a D4RL-style HDF5 dataset in the real environment (sizes and targets: collect.*).
    Collect {
        #[command(flatten)]
        task: TaskArgs,
        /// random, medium, medium-replay, medium-expert or expert.
        #[arg(long, default_value = "random")]
        kind: String,
        /// Output HDF5 file (default: <run dir>/<task>-<kind>.hdf5).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also write subsets of these many transitions drawn with the seed, e.g. `200,5000`
        /// (next to the output as <name>-k<K>.hdf5).
        #[arg(long, value_name = "K,K,...")]
        subsets: Option<String>,
    },
    /// Reproduce one of the paper's experiments (zero-data, ablation, limited-data, mismatch, finetune).
    Experiment {
        /// sac-online, ppo-online, dynamics-fit (building blocks); zero-data, ablation,
        /// limited-data, mismatch, finetune (the paper's tables).
        name: String,
        #[command(flatten)]
        task: TaskArgs,
        /// Comma-separated seeds, one run each.
        #[arg(long, default_value = "0")]
        seeds: String,
        /// Env steps per run (online learners) or transitions (dynamics-fit); default per experiment.
        #[arg(long)]
        steps: Option<i64>,
        /// Evaluate every this many env steps (default: a tenth of the run).
        #[arg(long)]
        eval_every: Option<i64>,
        /// Small settings that finish in minutes (pipeline check, not the score).
        #[arg(long)]
        quick: bool,
        /// finetune: start from this rehearsed run instead of training one per seed.
        #[arg(long, value_name = "RUN_DIR")]
        from: Option<PathBuf>,
        /// limited-data / mismatch: only these subset sizes (0: the whole dataset), e.g. `5000`.
        #[arg(long, value_name = "K,K,...")]
        sizes: Option<String>,
        /// limited-data / mismatch: only these dataset kinds, e.g. `random`.
        #[arg(long, value_name = "KIND,...")]
        kinds: Option<String>,
        /// limited-data / mismatch: only these algorithms (redm-o, maple, mopo, td3bc).
        #[arg(long, value_name = "ALGO,...")]
        algos: Option<String>,
        /// The paper's tables: train this many runs at once, each a `redm train` process with
        /// `--threads` LibTorch threads (on 2 cores: `--jobs 2 --threads 1`).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
        jobs: u64,
        /// Continue the killed experiment in this directory (give the command line that started
        /// it, --jobs and --threads may change): finished runs are kept, killed runs continue from
        /// their last checkpoint, the others train again.
        #[arg(long, value_name = "EXPERIMENT_DIR")]
        resume: Option<PathBuf>,
    },
    /// The online-SAC expert of one parameter of `experiment zero-data` (its job), trained into
    /// --run-dir with `report.json`.
    #[command(hide = true)]
    Expert {
        #[command(flatten)]
        task: TaskArgs,
        /// Env steps; one evaluation at the end.
        #[arg(long)]
        steps: i64,
        /// The online learner: sac or ppo.
        #[arg(long, default_value = "sac")]
        learner: redm::experiments::Learner,
        #[arg(long, value_name = "DIR")]
        run_dir: PathBuf,
    },
    /// List the tasks, their spaces and their parameters.
    Envs,
    /// Benchmarks against a reference doing the same work in the same invocation.
    Bench {
        #[command(subcommand)]
        which: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// SAC update (batch 256, 256x256 MLPs, HalfCheetah dims) vs eager PyTorch, updates/s and the
    /// fraction of the machine's matmul FLOP rate.
    Sac {
        /// Updates per repeat.
        #[arg(long, default_value_t = 500)]
        updates: usize,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Context-SAC update with the Transformer and the GRU encoder, InvertedPendulum and
    /// HalfCheetah dims, vs the same architecture and update in eager PyTorch, updates/s.
    ContextSac {
        /// Updates per repeat and configuration.
        #[arg(long, default_value_t = 100)]
        updates: usize,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Data collection of one model-generation PPO epoch (meta-policy rollouts in a fresh candidate,
    /// planner r^e and r^c) on InvertedPendulum vs eager PyTorch, generated states/s.
    Generation {
        /// PPO epochs per repeat (one fresh candidate each repeat).
        #[arg(long, default_value_t = 3)]
        epochs: usize,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// NLL training of a 7-member 4x200 swish dynamics ensemble (HalfCheetah dims, batch 256, Adam)
    /// vs eager PyTorch, samples/s and the fraction of the matmul FLOP rate.
    Ensemble {
        /// Training steps per repeat.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Env steps/s through the pyo3 bridge vs a plain Python loop on the same env.
    Bridge {
        #[command(flatten)]
        task: TaskArgs,
        /// Steps per repeat.
        #[arg(long, default_value_t = 20000)]
        steps: usize,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// One full ReDM iteration (generate a candidate + E_policy epochs) with the shipped
    /// InvertedPendulum config (or --config), seconds; redm only.
    Iteration {
        /// E_model: PPO epochs of the generation (default: the config's).
        #[arg(long)]
        e_model: Option<usize>,
        /// Repeats (the median is reported).
        #[arg(long, default_value_t = 1)]
        repeats: usize,
    },
    /// One generation epoch and one policy epoch as N, H, K, the number of candidate models and the
    /// rollout batch vary: CSV, markdown table and plots.
    Scaling {
        /// Repeats per point (the median is reported).
        #[arg(long, default_value_t = 1)]
        repeats: usize,
    },
    /// sac, context-sac, generation, ensemble, bridge and iteration with their default sizes, and
    /// one combined table bench_all.md.
    All {
        /// E_model of the iteration benchmark (default: the config's).
        #[arg(long)]
        e_model: Option<usize>,
    },
}

fn overrides(common: &Common, task: Option<&TaskArgs>) -> Vec<Override> {
    let mut o: Vec<Override> = common.set.iter().map(|s| Override::set(s)).collect();
    if let Some(seed) = common.seed {
        o.push(Override::flag("seed", "run.seed", seed as i64));
    }
    if let Some(d) = &common.device {
        o.push(Override::flag("device", "run.device", d.as_str()));
    }
    if let Some(t) = common.threads {
        o.push(Override::flag("threads", "run.threads", t as i64));
    }
    if let Some(t) = task {
        if let Some(name) = &t.task {
            o.push(Override::flag("task", "run.task", name.as_str()));
        }
        if let Some(p) = t.param {
            o.push(Override::flag("param", "run.param", p));
        }
    }
    o
}

/// The directory a new training run writes: `--run-dir` when given, else a fresh
/// `<runs_dir>/<task>/<algo>/<time>_s<seed>/`.
fn new_run_dir(config: &Config, algo: &str, run_dir: Option<PathBuf>) -> Result<RunDir> {
    match run_dir {
        Some(path) => RunDir::at(path, config, algo),
        None => RunDir::create(config, algo),
    }
}

/// Both candidate sets of a run as TorchScript (`export/models`, `export/random_models`).
fn export_candidates(run_dir: &std::path::Path, config: &Config, device: tch::Device) -> Result<()> {
    use redm::rehearsal::CandidateSet;
    for set in [CandidateSet::Generated, CandidateSet::Random] {
        let mut models = redm::rehearsal::load_candidates(run_dir, config, set, device)?;
        redm::export::export_models(&mut models, config.run.task, &run_dir.join("export").join(set.dir_name()))?;
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    run::set_quiet(cli.common.quiet);
    if let Err(e) = real_main(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main(cli: Cli) -> Result<()> {
    let common = &cli.common;
    let task_args = match &cli.command {
        Command::Train { task, .. } | Command::Eval { task, .. } | Command::Finetune { task, .. } => Some(task),
        Command::Collect { task, .. } | Command::Experiment { task, .. } | Command::Expert { task, .. } => Some(task),
        Command::Bench { which: Bench::Bridge { task, .. } } => Some(task),
        _ => None,
    };
    let task_given = task_args.is_some_and(|t| t.task.is_some());
    let mut ov = overrides(common, task_args);
    if let Command::Eval { policy, episodes, .. } = &cli.command {
        if let Some(p) = policy {
            ov.push(Override::flag("policy", "eval.policy", p.as_str()));
        }
        if let Some(n) = episodes {
            ov.push(Override::flag("episodes", "eval.episodes", *n as i64));
        }
    }
    if let Command::Train { dataset, algo, .. } = &cli.command {
        if let Some(d) = dataset {
            ov.push(Override::flag("dataset", "offline.dataset", d.as_str()));
        }
        if let Some(a) = algo {
            ov.push(Override::flag("algo", "offline.algo", a.as_str()));
        }
    }
    if let Command::Bench { which: Bench::Iteration { e_model: Some(n), .. } | Bench::All { e_model: Some(n) } } = &cli.command {
        ov.push(Override::flag("e-model", "redm.e_model", *n as i64));
    }
    if let Command::Finetune { episodes: Some(n), .. } = &cli.command {
        ov.push(Override::flag("episodes", "finetune.episodes", *n as i64));
    }
    // A resumed run continues with the configuration it was started with; fine-tuning starts from
    // the rehearsed run's unless --config names another.
    if common.config.len() > 1 && !matches!(cli.command, Command::Experiment { .. }) {
        bail!("--config is given {} times; only `redm experiment` takes several (one per task)", common.config.len());
    }
    let config_file = match &cli.command {
        Command::Train { resume: Some(dir), .. } => Some(dir.join("config.toml")),
        Command::Finetune { rehearsed, .. } => common.config.first().cloned().or_else(|| Some(rehearsed.join("config.toml"))),
        _ => common.config.first().cloned(),
    };
    let mut config = Config::load(config_file.as_deref(), &ov)?;
    // `redm train --task T` without --config trains with T's shipped config (configs/<task>.toml).
    if matches!(cli.command, Command::Train { resume: None, .. }) && config_file.is_none() {
        if let Ok(shipped) = Config::shipped(config.run.task, &ov) {
            config = shipped;
        }
    }
    let device = run::setup_torch(&config)?;

    match cli.command {
        Command::Envs => {
            use std::io::Write;
            // A reader that stops early (`| head`) is not an error.
            match std::io::stdout().lock().write_all(envs_table().as_bytes()) {
                Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
                _ => Ok(()),
            }
        }
        Command::Eval { out, .. } => {
            let task = config.run.task;
            let param = config.run.param.unwrap_or(task.param().default);
            let mut rng = run::seed_everything(config.run.seed);
            // `random`, an exported `policy.pt`, or a run directory with a checkpoint.
            let spec = config.eval.policy.clone();
            let path = PathBuf::from(&spec);
            let (sac_holder, td3bc_holder);
            let mut policy: Box<dyn redm::eval::Actor> = if spec == "random" {
                Box::new(Policy::Random { act_dim: task.act_dim(), bound: task.action_bound(), rng: rand::SeedableRng::seed_from_u64(rand::Rng::random(&mut rng)) })
            } else if path.extension().is_some_and(|e| e == "pt") {
                Box::new(redm::eval::ContextActor::from_torchscript(&path, task, device)?)
            } else if ["td3bc.safetensors", "policy.safetensors"].iter().any(|f| path.join("checkpoints").join(f).exists()) {
                let cfg = Config::load(Some(&path.join("config.toml")), &[])?;
                if cfg.run.task != task {
                    bail!("{}: the run trained {}, not {task}", path.display(), cfg.run.task);
                }
                if path.join("checkpoints").join("td3bc.safetensors").exists() {
                    td3bc_holder = redm::offline::load_td3bc(&cfg, &path, device)?;
                    Box::new(redm::rl::td3bc::Td3BcActor(&td3bc_holder))
                } else {
                    sac_holder = redm::rehearsal::load_policy(&cfg, &path, device)?;
                    Box::new(redm::eval::ContextActor::new(&sac_holder, task, device))
                }
            } else {
                bail!("--policy {spec}: expected `random`, a policy.pt written by `redm export`, or a run directory with checkpoints/policy.safetensors (or td3bc.safetensors)");
            };
            // Build the env before creating the run dir: a missing venv must not leave an empty run.
            let mut env = GymEnv::for_task(task, Some(param))?;
            let dir = RunDir::create(&config, "eval")?;
            let res = evaluate(&mut env, policy.as_mut(), config.eval.episodes, config.run.seed)?;
            println!(
                "{} {}={} policy={}: return {:.2} ± {:.2} over {} episodes (seed {})",
                task,
                task.param().name,
                param,
                config.eval.policy,
                res.mean,
                res.std,
                res.episodes,
                config.run.seed
            );
            let json = serde_json::json!({
                "task": task.name(), "env_id": task.gym_id(), "param_name": task.param().name, "param": param,
                "policy": config.eval.policy, "seed": config.run.seed, "result": res,
            });
            write_json(&dir.path.join("eval.json"), &json)?;
            if let Some(out) = out {
                write_json(&out, &json)?;
            }
            println!("written to {}", dir.path.join("eval.json").display());
            Ok(())
        }
        Command::Bench { which } => {
            let mut rng = run::seed_everything(config.run.seed);
            // Generation, the iteration and scaling run ReDM as shipped for InvertedPendulum unless
            // a config file is given.
            let redm_config = || if config_file.is_some() { Ok(config.clone()) } else { Config::shipped(Task::InvertedPendulum, &ov) };
            let param = config.run.param.unwrap_or(config.run.task.param().default);
            let (name, rows) = match which {
                Bench::Sac { updates, repeats } => ("sac", vec![redm::bench::measure_sac_update(updates, repeats, device)?]),
                Bench::ContextSac { updates, repeats } => ("context_sac", redm::bench::measure_context_sac(updates, repeats, device)?),
                Bench::Generation { epochs, repeats } => ("generation", vec![redm::bench::measure_generation(&redm_config()?, epochs, repeats, device)?]),
                Bench::Ensemble { steps, repeats } => ("ensemble", vec![redm::bench::measure_ensemble(steps, repeats, device)?]),
                Bench::Bridge { steps, repeats, .. } => ("bridge", vec![redm::bench::measure_bridge(config.run.task, param, steps, repeats, &mut rng, config.run.seed)?]),
                Bench::Iteration { repeats, .. } => ("iteration", redm::bench::measure_iteration(&redm_config()?, repeats, device)?),
                Bench::Scaling { repeats } => {
                    let c = redm_config()?;
                    let dir = RunDir::create(&c, "bench-scaling")?;
                    return redm::bench::scaling(&c, repeats, device, &dir);
                }
                Bench::All { .. } => {
                    let dir = RunDir::create(&config, "bench-all")?;
                    return redm::bench::all(&redm_config()?, &mut rng, device, &dir);
                }
            };
            let dir = RunDir::create(&config, &format!("bench-{}", name.replace('_', "-")))?;
            redm::bench::report(&dir, name, &rows)
        }
        Command::Train { resume, run_dir, .. } if !config.offline.dataset.is_empty() && config.offline.algo == OfflineAlgo::Td3bc => {
            if resume.is_some() {
                bail!("--resume: a TD3+BC run has no per-epoch checkpoint to resume from; train it again");
            }
            run::seed_everything(config.run.seed);
            let dir = new_run_dir(&config, "td3bc", run_dir)?;
            let (_, report) = redm::offline::train_td3bc(&config, &dir, device)?;
            write_json(&dir.path.join("report.json"), &serde_json::to_value(&report)?)?;
            println!("td3bc on {}: final real return {:.1} after {:.0} s; run directory {} (no TorchScript export for TD3+BC: `redm eval --policy` the directory)", config.offline.dataset, report.final_eval_mean, report.wall_s, dir.path.display());
            Ok(())
        }
        Command::Train { resume, run_dir, .. } if !config.offline.dataset.is_empty() => {
            run::seed_everything(config.run.seed);
            let (dir, resuming) = match resume {
                Some(d) => (RunDir { path: d }, true),
                None => (new_run_dir(&config, config.offline.algo.name(), run_dir)?, false),
            };
            let t0 = std::time::Instant::now();
            let mut res = redm::offline::train(&config, dir, resuming, device)?;
            redm::export::export_policy(&mut res.sac, config.run.task, &res.run.path.join("export"))?;
            let last = res.evals.last().map_or(f64::NAN, |e| e.1);
            println!("{} on {}: final real return {last:.1} after {:.0} s ({} dynamics models); run directory {}", config.offline.algo.name(), config.offline.dataset, t0.elapsed().as_secs_f64(), res.candidates.iter().map(|m| m.members).sum::<i64>(), res.run.path.display());
            Ok(())
        }
        Command::Train { resume, run_dir, .. } => {
            run::seed_everything(config.run.seed);
            let (dir, resuming) = match resume {
                Some(d) => (RunDir { path: d }, true),
                None => (new_run_dir(&config, if config.redm.ablation == redm::rehearsal::Ablation::None { "redm".to_string() } else { format!("redm-{}", serde_json::to_value(config.redm.ablation)?.as_str().unwrap_or("ablation")) }.as_str(), run_dir)?, false),
            };
            let t0 = std::time::Instant::now();
            let mut trained = redm::rehearsal::train(&config, dir, resuming, device)?;
            redm::export::export_policy(&mut trained.sac, config.run.task, &trained.run.path.join("export"))?;
            export_candidates(&trained.run.path, &config, device)?;
            println!("trained {} candidate models in {:.0} s; run directory {} (TorchScript policy in export/)", trained.models.len(), t0.elapsed().as_secs_f64(), trained.run.path.display());
            Ok(())
        }
        Command::Expert { steps, learner, run_dir, .. } => {
            let dir = RunDir::at(run_dir, &config, "expert")?;
            let report = redm::experiments::train_expert(&config, learner, steps, &dir, device)?;
            println!("expert {} at {:?}: final eval {:.1}; run directory {}", config.run.task, config.run.param, report.final_eval_mean, dir.path.display());
            Ok(())
        }
        Command::Export { run_dir } => {
            // The run's own config decides the architecture; its checkpoint the weights.
            let cfg = Config::load(Some(&run_dir.join("config.toml")), &ov)?;
            if run_dir.join("checkpoints").join("td3bc.safetensors").exists() {
                bail!("{}: a TD3+BC run; only SAC policies (ReDM, ReDM-o, MAPLE, MOPO) have a TorchScript export", run_dir.display());
            }
            let mut sac = redm::rehearsal::load_policy(&cfg, &run_dir, device)?;
            let out = run_dir.join("export");
            redm::export::export_policy(&mut sac, cfg.run.task, &out)?;
            export_candidates(&run_dir, &cfg, device)?;
            println!("wrote {} and {}, and the candidate models in {}", out.join("policy.pt").display(), out.join("policy.json").display(), out.join("models").display());
            Ok(())
        }
        Command::Finetune { rehearsed, scratch, run_dir, .. } => {
            let trained = Config::load(Some(&rehearsed.join("config.toml")), &[])?.run.task;
            if config.run.task != trained {
                bail!("{}: the run trained {trained}, not {}", rehearsed.display(), config.run.task);
            }
            run::seed_everything(config.run.seed);
            let mut sac = if scratch { redm::rehearsal::new_policy(&config, device)? } else { redm::rehearsal::load_policy(&config, &rehearsed, device)? };
            let models = if config.finetune.model_rollouts_per_episode > 0 {
                let set = redm::rehearsal::load_candidates(&rehearsed, &config, redm::rehearsal::CandidateSet::Generated, device)?;
                Some(redm::rehearsal::rehearsal_set(&set, config.run.task, &config.redm)?)
            } else {
                None
            };
            let dir = new_run_dir(&config, "finetune", run_dir)?;
            write_json(&dir.path.join("parent.json"), &serde_json::json!({"parent": rehearsed, "policy": (!scratch).then(|| rehearsed.join("checkpoints").join("policy.safetensors")), "scratch": scratch}))?;
            let points = redm::finetune::finetune(&config, &mut sac, models.as_ref(), &dir, device)?;
            redm::export::export_policy(&mut sac, config.run.task, &dir.path.join("export"))?;
            let task = config.run.task;
            let from = if scratch { format!("scratch ({}'s architecture)", rehearsed.display()) } else { rehearsed.display().to_string() };
            println!("{task} {}={}: fine-tuned {} from {from}", task.param().name, config.run.param.unwrap_or(task.param().default), dir.path.display());
            for p in &points {
                println!("  after {:>3} episodes ({:>6} env steps): return {:.1} ± {:.1}", p.episodes, p.env_steps, p.return_mean, p.return_std);
            }
            Ok(())
        }
        Command::Collect { kind, out, subsets, .. } => {
            let kind: redm::collect::Kind = kind.parse()?;
            let subsets = match subsets {
                None => vec![],
                Some(list) => list
                    .split(',')
                    .map(|k| k.trim().parse::<usize>().map_err(|e| anyhow::anyhow!("--subsets {list}: `{k}` is not a transition count: {e}")))
                    .collect::<Result<Vec<_>>>()?,
            };
            run::seed_everything(config.run.seed);
            let c = redm::collect::collect(&config, kind, out.as_deref(), &subsets, device)?;
            let m = &c.data.metadata;
            println!(
                "{} {kind} dataset: {} transitions, {} episodes, behaviour return {}; written to {}",
                config.run.task,
                c.data.len(),
                c.data.episode_starts.len(),
                m.get("policy_return").or_else(|| m.get("medium_policy_return")).map(|v| v.to_string()).unwrap_or_else(|| "n/a".into()),
                c.file.display()
            );
            for p in &c.subsets {
                println!("  subset {}", p.display());
            }
            println!("run directory {}", c.run.path.display());
            Ok(())
        }
        Command::Experiment { name, seeds, steps, eval_every, quick, from, sizes, kinds, algos, jobs, resume, .. } => {
            let seeds = list("--seeds", Some(&seeds))?.unwrap_or_default();
            // With --config the experiment runs that file's task (or --task's) with it; with several,
            // each file's task with that file.
            let config_files = redm::experiments::task_files(&common.config, &ov)?;
            let args = redm::experiments::ExperimentArgs {
                seeds,
                steps,
                eval_every,
                quick,
                task_given: task_given || config_file.is_some(),
                from,
                config_files,
                sizes: list("--sizes", sizes.as_ref())?,
                kinds: list("--kinds", kinds.as_ref())?,
                algos: list("--algos", algos.as_ref())?,
                jobs: jobs as usize,
                resume,
            };
            redm::experiments::run(&name, &config, &ov, &args, device)
        }
    }
}

/// A comma-separated flag value parsed item by item; the error names the flag and the item. An
/// item given twice is refused.
fn list<T: std::str::FromStr>(flag: &str, value: Option<&String>) -> Result<Option<Vec<T>>>
where
    T::Err: std::fmt::Display,
{
    let Some(v) = value else { return Ok(None) };
    let items: Vec<&str> = v.split(',').map(str::trim).collect();
    // A repeat would be two runs in one directory.
    if let Some((i, s)) = items.iter().enumerate().find(|(i, s)| items[..*i].contains(s)) {
        bail!("{flag} {v}: `{s}` is given twice (item {})", i + 1);
    }
    items.iter().map(|s| s.parse::<T>().map_err(|e| anyhow::anyhow!("{flag} {v}: `{s}`: {e}"))).collect::<Result<Vec<T>>>().map(Some)
}

/// The `redm envs` table (written in one go: `redm envs | head` must not panic on a closed pipe).
fn envs_table() -> String {
    use std::fmt::Write;
    let mut out = String::new();
    writeln!(
        out,
        "{:<18} {:<31} {:>3} {:>3} {:>7} {:>6}  {:<14} {:>7}  {}",
        "task", "gymnasium id", "obs", "act", "|a|<=", "steps", "parameter", "default", "paper values"
    ).ok();
    for t in Task::ALL {
        let p = t.param();
        let vals: Vec<String> = p.paper_values.iter().map(|v| v.to_string()).collect();
        writeln!(
            out,
            "{:<18} {:<31} {:>3} {:>3} {:>7} {:>6}  {:<14} {:>7}  {}",
            t.name(),
            t.gym_id(),
            t.obs_dim(),
            t.act_dim(),
            t.action_bound(),
            t.max_episode_steps(),
            p.name,
            p.default,
            vals.join(", ")
        ).ok();
    }
    writeln!(out, "\nParameters:").ok();
    for t in Task::ALL {
        let p = t.param();
        let reward = match t.forward_proxy() {
            None => "exact".to_string(),
            Some(f) => format!("exact except the forward term, proxied by obs[{}]", f.velocity_index),
        };
        writeln!(out, "  {:<18} {} = {}; reward from task knowledge: {}", t.name(), p.name, p.meaning, reward).ok();
    }
    out
}
