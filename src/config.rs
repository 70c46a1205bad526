//! Configuration: TOML files in `configs/`, every field defaulted (the embedded default is
//! `Config::default()`, mirrored by `configs/default.toml`), unknown keys rejected, and repeatable
//! `--set section.key=value` overrides applied on top. Errors name the file or override, the key,
//! and what was expected.

use crate::collect::CollectConfig;
use crate::dynamics::DynamicsConfig;
use crate::encoder::EncoderConfig;
use crate::finetune::FinetuneConfig;
use crate::offline::OfflineConfig;
use crate::rehearsal::RedmConfig;
use crate::rl::ppo::PpoConfig;
use crate::rl::sac::SacConfig;
use crate::rl::td3bc::Td3BcConfig;
use crate::tasks::Task;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Everything a run needs, one section per concern.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunConfig,
    pub eval: EvalConfig,
    pub sac: SacConfig,
    pub ppo: PpoConfig,
    pub dynamics: DynamicsConfig,
    pub encoder: EncoderConfig,
    pub redm: RedmConfig,
    pub finetune: FinetuneConfig,
    pub collect: CollectConfig,
    pub td3bc: Td3BcConfig,
    pub offline: OfflineConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Task name (`redm envs` lists them).
    pub task: Task,
    /// Parameter of the real environment (gravity scale, coef, dt); absent: the stock value.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub param: Option<f64>,
    /// Seeds tch, the Rust RNGs and the environments.
    pub seed: u64,
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// Intra-op threads for LibTorch; 0 = all cores. Interop threads are fixed to 1.
    pub threads: usize,
    /// Flush subnormal floats to zero on the CPU (x86 FTZ/DAZ, PyTorch's `set_flush_denormal`).
    /// Adam's first moment of a weight whose gradient stays zero (a dead ReLU unit's) decays into
    /// the subnormal range, where every multiply takes a microcode assist: a 256x256 critic's
    /// Adam step slows 1.5x over 4000 updates without it.
    pub flush_denormals: bool,
    /// Root of the run directories: `<runs_dir>/<task>/<algo>/<UTC time>_s<seed>/`.
    pub runs_dir: PathBuf,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            task: Task::InvertedPendulum,
            param: None,
            seed: 0,
            device: "cpu".into(),
            threads: 2,
            flush_denormals: true,
            runs_dir: PathBuf::from("runs"),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per evaluation.
    pub episodes: usize,
    /// `random`, or a policy file / run directory.
    pub policy: String,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { episodes: 10, policy: "random".into() }
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            run: RunConfig::default(),
            eval: EvalConfig::default(),
            sac: SacConfig::default(),
            ppo: PpoConfig::default(),
            dynamics: DynamicsConfig::default(),
            encoder: EncoderConfig::default(),
            redm: RedmConfig::default(),
            finetune: FinetuneConfig::default(),
            offline: OfflineConfig::default(),
            collect: CollectConfig::default(),
            td3bc: Td3BcConfig::default(),
        }
    }
}

/// One override of a config key, remembering where it came from for error messages.
#[derive(Clone, Debug)]
pub struct Override {
    /// `section.key=value`; the value in TOML syntax, or a bare string.
    pub assignment: String,
    /// `--set run.seed=3`, `--task cartpole`, ...
    pub origin: String,
}

impl Override {
    /// From `--set section.key=value`.
    pub fn set(assignment: &str) -> Override {
        Override { assignment: assignment.to_string(), origin: format!("--set {assignment}") }
    }

    /// From a dedicated flag such as `--task` that stands for `key`.
    pub fn flag(flag: &str, key: &str, value: impl Into<toml::Value>) -> Override {
        let value: toml::Value = value.into();
        let shown = value.as_str().map(str::to_string).unwrap_or_else(|| value.to_string());
        Override { assignment: format!("{key}={value}"), origin: format!("--{flag} {shown}") }
    }
}

impl Config {
    /// Loads `file` (if any), applies `overrides` in order and validates. Nothing is written.
    pub fn load(file: Option<&Path>, overrides: &[Override]) -> Result<Config> {
        match file {
            None => Config::from_toml("", "embedded default", overrides),
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config file {}", path.display()))?;
                Config::from_toml(&text, &format!("config file {}", path.display()), overrides)
            }
        }
    }

    /// The config shipped in `configs/` for a task (embedded in the binary): paper Table 2 for the
    /// zero-data tasks, Table 3 (ReDM-o) for the locomotion tasks.
    pub fn shipped(task: Task, overrides: &[Override]) -> Result<Config> {
        let (name, text) = match task {
            Task::InvertedPendulum => ("configs/inverted_pendulum.toml", include_str!("../configs/inverted_pendulum.toml")),
            Task::MountainCar => ("configs/mountain_car.toml", include_str!("../configs/mountain_car.toml")),
            Task::Acrobot => ("configs/acrobot.toml", include_str!("../configs/acrobot.toml")),
            Task::HalfCheetah => ("configs/halfcheetah.toml", include_str!("../configs/halfcheetah.toml")),
            Task::Hopper => ("configs/hopper.toml", include_str!("../configs/hopper.toml")),
            Task::Walker2d => ("configs/walker2d.toml", include_str!("../configs/walker2d.toml")),
        };
        Config::from_toml(text, &format!("config file {name}"), overrides)
    }

    /// Parses TOML `text` (from `source`, for messages) over the embedded default, applies
    /// `overrides` and validates. Sections merge key by key into the default's, so a partial
    /// `[redm.generator]` keeps ReDM's generator defaults rather than the plain PPO ones.
    pub fn from_toml(text: &str, source: &str, overrides: &[Override]) -> Result<Config> {
        let given = text.parse::<toml::Table>().map_err(|e| anyhow!("{source}: invalid TOML: {e}"))?;
        let defaults = toml::Table::try_from(Config::default()).context("serialising the embedded default config")?;
        let mut table = defaults.clone();
        merge(&mut table, given);
        let source = source.to_string();
        let mut set_keys = Vec::new();
        for ov in overrides {
            let key = apply_override(&mut table, &defaults, ov)?;
            set_keys.push((key, ov.origin.clone()));
        }
        let config: Config = serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
            let path = e.path().to_string();
            let origin = set_keys
                .iter()
                .rev()
                .find(|(k, _)| *k == path || path.starts_with(&format!("{k}.")))
                .map(|(_, origin)| origin.clone())
                .unwrap_or_else(|| source.clone());
            anyhow!("{origin}: key `{path}`: {}", e.inner().message())
        })?;
        config.validate().with_context(|| source.clone())?;
        Ok(config)
    }

    fn validate(&self) -> Result<()> {
        crate::run::parse_device(&self.run.device).context("key `run.device`")?;
        if self.eval.episodes == 0 {
            bail!("key `eval.episodes`: expected at least 1 episode, got 0");
        }
        self.redm.validate(self.run.task)?;
        self.ppo.validate("ppo")?;
        if self.sac.warmup_hold == 0 {
            bail!("key `sac.warmup_hold`: expected at least 1 step, got 0");
        }
        let o = &self.offline;
        if !(0.0..=1.0).contains(&o.real_ratio) {
            bail!("key `offline.real_ratio`: expected a fraction in [0, 1], got {}", o.real_ratio);
        }
        for (k, v) in [("rollout_horizon", o.rollout_horizon), ("mopo_rollout_horizon", o.mopo_rollout_horizon), ("rollout_batch", o.rollout_batch), ("model_buffer", o.model_buffer), ("maple_elites", o.maple_elites)] {
            if v < 1 {
                bail!("key `offline.{k}`: expected at least 1, got {v}");
            }
        }
        if o.maple_elites > o.maple_members {
            bail!("key `offline.maple_elites` = {}: expected at most `offline.maple_members` = {}", o.maple_elites, o.maple_members);
        }
        if o.max_penalty.is_nan() || o.max_penalty <= 0.0 {
            bail!("key `offline.max_penalty`: expected a positive cap (inf for none), got {}", o.max_penalty);
        }
        self.collect.validate()?;
        if let Some(p) = self.run.param {
            if !p.is_finite() || p <= 0.0 {
                bail!("key `run.param`: expected a positive finite value, got {p}");
            }
        }
        Ok(())
    }

    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).context("serialising the resolved config")
    }

    /// The keys that decide the shapes of a ReDM run's networks (task, policy, encoder,
    /// candidate models), flattened to `section.key`: a checkpoint only loads under the same values.
    pub fn architecture(&self) -> std::collections::BTreeMap<String, serde_json::Value> {
        let mut out = std::collections::BTreeMap::new();
        out.insert("run.task".to_string(), serde_json::json!(self.run.task.name()));
        out.insert("sac.hidden".to_string(), serde_json::json!(self.sac.hidden));
        out.insert("redm.model_hidden".to_string(), serde_json::json!(self.redm.model_hidden));
        if let Ok(serde_json::Value::Object(enc)) = serde_json::to_value(&self.encoder) {
            out.extend(enc.into_iter().map(|(k, v)| (format!("encoder.{k}"), v)));
        }
        // Offline runs also hold a supervised ensemble and choose their policy by algorithm.
        if !self.offline.dataset.is_empty() {
            out.insert("offline.algo".to_string(), serde_json::json!(self.offline.algo.name()));
            out.insert("dynamics.hidden".to_string(), serde_json::json!(self.dynamics.hidden));
            out.insert("dynamics.members".to_string(), serde_json::json!(self.dynamics.members));
        }
        out
    }

    /// The `section.key`s where `other` differs from `self`, each as `key: self's value -> other's
    /// value`; empty when they are equal.
    pub fn differences(&self, other: &Config) -> Vec<String> {
        fn flatten(prefix: &str, v: &serde_json::Value, out: &mut std::collections::BTreeMap<String, String>) {
            match v {
                serde_json::Value::Object(m) => m.iter().for_each(|(k, v)| flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out)),
                other => {
                    out.insert(prefix.to_string(), other.to_string());
                }
            }
        }
        let [mut a, mut b] = [Default::default(), Default::default()];
        flatten("", &serde_json::to_value(self).unwrap_or_default(), &mut a);
        flatten("", &serde_json::to_value(other).unwrap_or_default(), &mut b);
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        keys.into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| format!("{k}: {} -> {}", a.get(k).map_or("absent", |v| v), b.get(k).map_or("absent", |v| v)))
            .collect()
    }

    /// FNV-1a hash of the resolved TOML, recorded with checkpoints to tell configs apart.
    pub fn hash(&self) -> String {
        fnv1a(&self.to_toml().unwrap_or_default())
    }
}

/// FNV-1a hash of `text` as 16 hex digits (stable across runs and platforms).
pub fn fnv1a(text: &str) -> String {
    fnv1a_bytes(text.as_bytes())
}

/// FNV-1a hash of `bytes` as 16 hex digits.
pub fn fnv1a_bytes(bytes: &[u8]) -> String {
    let h = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    format!("{h:016x}")
}

/// `over` merged into `base`: tables recursively, any other value replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Applies one `a.b.c=value` override to `table`; returns the dotted key.
fn apply_override(table: &mut toml::Table, defaults: &toml::Table, ov: &Override) -> Result<String> {
    let origin = &ov.origin;
    let (key, raw) = ov
        .assignment
        .split_once('=')
        .ok_or_else(|| anyhow!("{origin}: expected `section.key=value`"))?;
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) || parts.len() < 2 {
        bail!("{origin}: expected `section.key=value`, got key `{key}`");
    }
    let (&last, sections) = parts.split_last().expect("at least two parts");
    let mut cur = table;
    // `key=` (nothing after `=`) removes an optional key such as `ppo.target_kl` (none). Keys
    // with a default value are refused: a section's own defaults (ReDM's generator) would not
    // come back.
    if raw.trim().is_empty() {
        let default = sections.iter().try_fold(defaults, |t, p| t.get(*p)?.as_table());
        if default.is_some_and(|t| t.contains_key(last)) {
            bail!("{origin}: key `{key}` has a default value; set it to one instead of removing it");
        }
        let not_set = || anyhow!("{origin}: key `{key}` is not set, so there is nothing to remove");
        for p in sections {
            cur = cur.get_mut(*p).and_then(toml::Value::as_table_mut).ok_or_else(not_set)?;
        }
        cur.remove(last).ok_or_else(not_set)?;
        return Ok(key.to_string());
    }
    // A TOML literal if it parses as one (numbers, booleans, quoted strings, arrays), else a string.
    let value = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    for p in sections {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry
            .as_table_mut()
            .ok_or_else(|| anyhow!("{origin}: `{p}` is a value, not a section"))?;
    }
    cur.insert(last.to_string(), value);
    Ok(key.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("c.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn shipped_default_config_is_the_embedded_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/default.toml");
        assert_eq!(Config::load(Some(&path), &[]).unwrap(), Config::default());
    }

    /// A partial nested section, in a file or by `--set`, changes only the keys it names: the
    /// rest keep the parent's defaults (ReDM's generator is not plain PPO).
    #[test]
    fn partial_sections_keep_the_parents_defaults() {
        let d = tempfile::tempdir().unwrap();
        let file = write(d.path(), "[redm.generator]\nlr = 5e-4\n");
        let c = Config::load(Some(&file), &[]).unwrap();
        let want = PpoConfig { lr: 5e-4, ..Config::default().redm.generator };
        assert_eq!(c.redm.generator, want);
        let ov = Override { assignment: "redm.generator.normalize_reward=false".into(), origin: "--set".into() };
        let c = Config::load(None, &[ov]).unwrap();
        assert_eq!(c.redm.generator, PpoConfig { normalize_reward: false, ..Config::default().redm.generator });
        assert_ne!(Config::default().redm.generator.update_epochs, PpoConfig::default().update_epochs, "the test needs a generator default that differs from PPO's");
    }

    #[test]
    fn shipped_task_configs_parse() {
        for t in Task::ALL {
            assert_eq!(Config::shipped(t, &[]).unwrap().run.task, t);
        }
        // The locomotion configs carry Table 3's ReDM-o settings.
        let h = Config::shipped(Task::Hopper, &[]).unwrap();
        assert_eq!((h.redm.lambda, h.redm.e_model, h.offline.alpha_star, h.offline.penalty), (0.1, 5, 0.01, 0.25));
        assert_eq!(Config::shipped(Task::Walker2d, &[]).unwrap().offline.rollout_horizon, 10);
    }

    #[test]
    fn every_file_in_configs_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                Config::load(Some(&path), &[]).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 8, "only {n} configs found");
        let r = Config::load(Some(&dir.join("inverted_pendulum_regret.toml")), &[]).unwrap();
        assert_eq!(r.redm.objective, crate::rehearsal::Objective::Regret);
        // The MountainCar file is the setting its comment reports: the shipped file and three keys.
        let flags = ["redm.objective=\"regret\"", "redm.lambda=1.0", "redm.policy_task_starts=0.5"].map(Override::set);
        let shipped = Config::shipped(Task::MountainCar, &[]).unwrap();
        assert_ne!(shipped, Config::shipped(Task::MountainCar, &flags).unwrap());
        assert_eq!(Config::load(Some(&dir.join("mountain_car_regret.toml")), &[]).unwrap(), Config::shipped(Task::MountainCar, &flags).unwrap());
    }

    #[test]
    fn overrides_apply_and_parse_types() {
        let c = Config::load(None, &[Override::set("run.seed=7"), Override::flag("task", "run.task", "acrobot"), Override::set("run.param=0.3")]).unwrap();
        assert_eq!(c.run.seed, 7);
        assert_eq!(c.run.task, Task::Acrobot);
        assert_eq!(c.run.param, Some(0.3));
    }

    /// `key=` removes an optional key (the IP kinematic config's adaptive rate), refuses one with
    /// a default value or one that is not set, and a removed key does not come back.
    #[test]
    fn empty_override_removes_an_optional_key() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/inverted_pendulum_kinematic.toml");
        assert_eq!(Config::load(Some(&file), &[]).unwrap().redm.generator.desired_kl, Some(0.01));
        let c = Config::load(Some(&file), &[Override::set("redm.generator.desired_kl=")]).unwrap();
        assert_eq!((c.redm.generator.desired_kl, c.redm.generator.target_kl, c.redm.generator.lr), (None, Some(0.02), 1e-3));
        let d = tempfile::tempdir().unwrap();
        assert_eq!(Config::load(Some(&write(d.path(), &c.to_toml().unwrap())), &[]).unwrap(), c);
        let err = format!("{:#}", Config::load(Some(&file), &[Override::set("redm.generator.lr=")]).unwrap_err());
        assert!(err.contains("--set redm.generator.lr=") && err.contains("has a default value"), "{err}");
        let err = format!("{:#}", Config::load(None, &[Override::set("redm.generator.desired_kl=")]).unwrap_err());
        assert!(err.contains("`redm.generator.desired_kl` is not set"), "{err}");
    }

    #[test]
    fn unknown_key_in_file_names_file_and_key() {
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), "[run]\nseeed = 3\n");
        let err = format!("{:#}", Config::load(Some(&p), &[]).unwrap_err());
        assert!(err.contains("c.toml") && err.contains("seeed") && err.contains("expected one of"), "{err}");
    }

    #[test]
    fn wrong_type_names_key_and_expectation() {
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), "[eval]\nepisodes = \"ten\"\n");
        let err = format!("{:#}", Config::load(Some(&p), &[]).unwrap_err());
        assert!(err.contains("eval.episodes") && err.contains("expected usize"), "{err}");
    }

    #[test]
    fn bad_override_names_the_override() {
        let err = format!("{:#}", Config::load(None, &[Override::flag("task", "run.task", "cartpole")]).unwrap_err());
        assert!(err.contains("--task cartpole") && err.contains("unknown task"), "{err}");
        let err = format!("{:#}", Config::load(None, &[Override::set("seed=1")]).unwrap_err());
        assert!(err.contains("section.key=value"), "{err}");
        let err = format!("{:#}", Config::load(None, &[Override::set("run.device=tpu")]).unwrap_err());
        assert!(err.contains("run.device") && err.contains("tpu"), "{err}");
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = Config::load(None, &[Override::set("run.param=1.5")]).unwrap();
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), &c.to_toml().unwrap());
        assert_eq!(Config::load(Some(&p), &[]).unwrap(), c);
    }

    #[test]
    fn differences_name_each_changed_key_with_both_values() {
        let c = Config::load(None, &[]).unwrap();
        assert!(c.differences(&c.clone()).is_empty());
        let d = Config::load(None, &[Override::set("redm.e_total=3"), Override::set("sac.hidden=[32,32]"), Override::set("run.param=1.5")]).unwrap();
        assert_eq!(c.differences(&d), [format!("redm.e_total: {} -> 3", c.redm.e_total), "run.param: absent -> 1.5".to_string(), "sac.hidden: [256,256] -> [32,32]".to_string()]);
    }
}
