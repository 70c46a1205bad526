//! Offline datasets for ReDM-o: readers of D4RL-layout HDF5 files and of Minari datasets, a writer
//! of D4RL-layout files, validation against the task, subsets, and D4RL's normalised score.
//!
//! HDF5 goes through h5py in the embedded interpreter (`scripts/redm_datasets.py`): no system
//! HDF5 library is installed here, and the venv already carries h5py, so a Rust HDF5 crate would
//! add a C dependency for nothing.
//!
//! Semantics, the same for every source:
//! - `terminals` (the MDP ended: no bootstrap) and `timeouts` (a time limit or the end of the
//!   collected data cut the episode: bootstrap) are kept apart; a timeout is never a terminal.
//! - `next_obs[i]` is always the true successor of `obs[i]` and never crosses an episode boundary.
//!   An episode ends after a terminal or timeout, and wherever `next_obs[i] != obs[i + 1]`, so a
//!   subset of scattered transitions reads back as the segments it really is.
//! - A D4RL file without `next_observations` (the layout of D4RL's `qlearning_dataset` trap,
//!   D4RL issues #145/#204) gets `next_obs[i] = obs[i + 1]` inside episodes only. The last step of
//!   every episode (terminal, timed out, or cut by the end of the file) has no recorded successor
//!   and is dropped rather than paired with the next episode's reset state; [`OfflineData::dropped`]
//!   counts them. Terminal flags are therefore lost in that layout; ReDM knows the terminal
//!   function as task knowledge, and a model cannot be fitted to a transition without its s'.

use crate::gym::{py_error, with_python};
use crate::tasks::Task;
use anyhow::{anyhow, bail, Context, Result};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::Value;
use std::ffi::CString;
use std::ops::Range;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

const REDM_DATASETS_PY: &str = include_str!("../scripts/redm_datasets.py");

/// Scalar facts about a dataset (`metadata/*` in the HDF5 file): kind, env id, parameter, seed...
pub type Metadata = serde_json::Map<String, Value>;

/// One transition to append to an [`OfflineData`].
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminal: bool,
    pub timeout: bool,
}

/// A dataset in memory, row-major `[n, dim]` arrays plus episode boundaries.
#[derive(Clone, Debug, PartialEq)]
pub struct OfflineData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    /// Index of the first transition of each episode (segment of consecutive transitions), ascending,
    /// starting with 0 when the data is not empty.
    pub episode_starts: Vec<usize>,
    /// Transitions a reader left out because the file has no successor state for them.
    pub dropped: usize,
    pub metadata: Metadata,
    /// The next push starts a new episode whatever its observation.
    break_next: bool,
}

/// The dataset as tensors on one device: `[n, dim]` float32, rewards and flags `[n]` float32 (0/1).
pub struct OfflineTensors {
    pub obs: Tensor,
    pub actions: Tensor,
    pub next_obs: Tensor,
    pub rewards: Tensor,
    pub terminals: Tensor,
    pub timeouts: Tensor,
}

impl OfflineData {
    pub fn new(obs_dim: usize, act_dim: usize) -> OfflineData {
        OfflineData {
            obs_dim,
            act_dim,
            obs: vec![],
            actions: vec![],
            next_obs: vec![],
            rewards: vec![],
            terminals: vec![],
            timeouts: vec![],
            episode_starts: vec![],
            dropped: 0,
            metadata: Metadata::new(),
            break_next: false,
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn obs_row(&self, i: usize) -> &[f32] {
        &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    pub fn next_obs_row(&self, i: usize) -> &[f32] {
        &self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    pub fn action_row(&self, i: usize) -> &[f32] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }

    /// Appends a transition. It opens a new episode when the previous one ended (terminal or
    /// timeout), when its observation is not the previous successor, or after [`Self::start_episode`].
    pub fn push(&mut self, t: Transition<'_>) -> Result<()> {
        if t.obs.len() != self.obs_dim || t.next_obs.len() != self.obs_dim || t.action.len() != self.act_dim {
            bail!(
                "transition with obs {} / next obs {} / action {} entries pushed to a dataset of obs dim {} and action dim {}",
                t.obs.len(),
                t.next_obs.len(),
                t.action.len(),
                self.obs_dim,
                self.act_dim
            );
        }
        let n = self.len();
        if n == 0 || self.break_next || self.terminals[n - 1] || self.timeouts[n - 1] || self.next_obs_row(n - 1) != t.obs {
            self.episode_starts.push(n);
        }
        self.break_next = false;
        self.obs.extend_from_slice(t.obs);
        self.actions.extend_from_slice(t.action);
        self.rewards.push(t.reward);
        self.next_obs.extend_from_slice(t.next_obs);
        self.terminals.push(t.terminal);
        self.timeouts.push(t.timeout);
        Ok(())
    }

    /// The next transition pushed starts an episode (a file's episode group, an environment reset).
    pub fn start_episode(&mut self) {
        self.break_next = true;
    }

    /// Marks the last transition as a timeout when its episode was cut without a terminal or a
    /// time limit (collection budget reached), so every episode of a written file ends flagged.
    pub fn end_with_timeout(&mut self) {
        if let Some(last) = self.len().checked_sub(1) {
            if !self.terminals[last] {
                self.timeouts[last] = true;
            }
        }
    }

    /// Index ranges of the episodes.
    pub fn episodes(&self) -> Vec<Range<usize>> {
        let mut ends: Vec<usize> = self.episode_starts.iter().skip(1).copied().collect();
        ends.push(self.len());
        self.episode_starts.iter().zip(ends).map(|(&s, e)| s..e).collect()
    }

    /// Returns of the episodes that end with a terminal or a timeout (collected data starts every
    /// episode at a reset, so these are whole-episode returns there).
    pub fn completed_episode_returns(&self) -> Vec<f64> {
        self.episodes()
            .into_iter()
            .filter(|r| self.terminals[r.end - 1] || self.timeouts[r.end - 1])
            .map(|r| self.rewards[r].iter().map(|&x| x as f64).sum())
            .collect()
    }

    /// The transitions at `indices` (in that order), whole, with episode boundaries wherever two
    /// picked transitions were not consecutive in one episode. Metadata is copied.
    pub fn select(&self, indices: &[usize]) -> Result<OfflineData> {
        let mut is_start = vec![false; self.len()];
        for &s in &self.episode_starts {
            is_start[s] = true;
        }
        let mut out = OfflineData::new(self.obs_dim, self.act_dim);
        out.metadata = self.metadata.clone();
        let mut prev: Option<usize> = None;
        for &i in indices {
            if i >= self.len() {
                bail!("transition index {i} out of range: the dataset has {} transitions", self.len());
            }
            if is_start[i] || prev != i.checked_sub(1) {
                out.start_episode();
            }
            out.push(self.transition(i))?;
            prev = Some(i);
        }
        Ok(out)
    }

    fn transition(&self, i: usize) -> Transition<'_> {
        Transition {
            obs: self.obs_row(i),
            action: self.action_row(i),
            reward: self.rewards[i],
            next_obs: self.next_obs_row(i),
            terminal: self.terminals[i],
            timeout: self.timeouts[i],
        }
    }

    /// `k` distinct transitions drawn uniformly by `seed` (the paper's 200 / 5000-transition
    /// subsets, Section 4.3), kept in dataset order; the same seed gives the same subset.
    pub fn subset(&self, k: usize, seed: u64) -> Result<OfflineData> {
        if k == 0 || k > self.len() {
            bail!("subset of {k} transitions from a dataset of {}: expected 1..={}", self.len(), self.len());
        }
        let mut rng = StdRng::seed_from_u64(seed);
        let mut idx = rand::seq::index::sample(&mut rng, self.len(), k).into_vec();
        idx.sort_unstable();
        let mut out = self.select(&idx)?;
        out.metadata.insert("size".into(), Value::from(k));
        out.metadata.insert("subset_of".into(), Value::from(self.len()));
        out.metadata.insert("subset_seed".into(), Value::from(seed));
        Ok(out)
    }

    /// `parts` one after the other (D4RL's medium-expert = medium + expert); each part's episodes
    /// stay separate. Metadata is left empty for the caller.
    pub fn concat(parts: &[&OfflineData]) -> Result<OfflineData> {
        let first = parts.first().ok_or_else(|| anyhow!("concatenating no datasets"))?;
        let mut out = OfflineData::new(first.obs_dim, first.act_dim);
        for p in parts {
            if (p.obs_dim, p.act_dim) != (first.obs_dim, first.act_dim) {
                bail!("cannot concatenate datasets of obs/action dims {}/{} and {}/{}", first.obs_dim, first.act_dim, p.obs_dim, p.act_dim);
            }
            let offset = out.len();
            out.obs.extend_from_slice(&p.obs);
            out.actions.extend_from_slice(&p.actions);
            out.next_obs.extend_from_slice(&p.next_obs);
            out.rewards.extend_from_slice(&p.rewards);
            out.terminals.extend_from_slice(&p.terminals);
            out.timeouts.extend_from_slice(&p.timeouts);
            out.episode_starts.extend(p.episode_starts.iter().map(|s| s + offset));
            out.dropped += p.dropped;
        }
        Ok(out)
    }

    pub fn tensors(&self, device: Device) -> OfflineTensors {
        let n = self.len() as i64;
        let mat = |v: &[f32], d: usize| Tensor::from_slice(v).view([n, d as i64]).to_device(device);
        let flag = |v: &[bool]| Tensor::from_slice(v).to_kind(Kind::Float).to_device(device);
        OfflineTensors {
            obs: mat(&self.obs, self.obs_dim),
            actions: mat(&self.actions, self.act_dim),
            next_obs: mat(&self.next_obs, self.obs_dim),
            rewards: Tensor::from_slice(&self.rewards).to_device(device),
            terminals: flag(&self.terminals),
            timeouts: flag(&self.timeouts),
        }
    }
}

/// D4RL's reference returns (d4rl/infos.py REF_MIN_SCORE, REF_MAX_SCORE): (domain, random, expert).
pub const D4RL_REFERENCE: [(&str, f64, f64); 5] = [
    ("halfcheetah", -280.178953, 12135.0),
    ("hopper", -20.272305, 3234.3),
    ("walker2d", 1.629008, 4592.3),
    ("pen", 96.262799, 3076.8331017826877),
    ("hammer", -274.856578, 12794.134825156867),
];

/// (random, expert) reference returns of a D4RL domain, named as a D4RL, Minari or gymnasium id
/// (`hopper-medium-v2`, `mujoco/hopper/medium-v0`, `Hopper-v5`) or a redm task name.
pub fn d4rl_reference(name: &str) -> Result<(f64, f64)> {
    let lower = name.to_ascii_lowercase();
    lower
        .split(['/', '-', '_', ' '])
        .find_map(|tok| D4RL_REFERENCE.iter().find(|(d, _, _)| *d == tok))
        .map(|&(_, lo, hi)| (lo, hi))
        .ok_or_else(|| {
            let known: Vec<&str> = D4RL_REFERENCE.iter().map(|r| r.0).collect();
            anyhow!("no D4RL reference returns for `{name}`; known domains: {}", known.join(", "))
        })
}

/// D4RL normalised score: 100 (R - random) / (expert - random).
pub fn normalized_score(name: &str, ret: f64) -> Result<f64> {
    let (lo, hi) = d4rl_reference(name)?;
    Ok(100.0 * (ret - lo) / (hi - lo))
}

/// Root of the Minari datasets: `MINARI_DATASETS_PATH`, else `~/.minari/datasets` (as Minari).
pub fn minari_root() -> PathBuf {
    match std::env::var_os("MINARI_DATASETS_PATH") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".minari").join("datasets"),
    }
}

/// Loads a dataset for `task`: a D4RL-layout file, a Minari `main_data.hdf5`, a Minari dataset
/// directory (`<root>/<id>`), or a Minari dataset id looked up under [`minari_root`].
pub fn load(path: &Path, task: Task) -> Result<OfflineData> {
    let file = resolve(path)?;
    let minari = with_python(|py| {
        module(py)?
            .call_method1("is_minari", (file.as_os_str(),))
            .and_then(|v| v.extract::<bool>())
            .map_err(|e| py_error(py, e, &format!("{}: cannot open as HDF5", file.display())))
    })?;
    if minari {
        load_minari(&file, task)
    } else {
        load_d4rl(&file, task)
    }
}

fn resolve(path: &Path) -> Result<PathBuf> {
    let in_dataset_dir = |dir: &Path| dir.join("data").join("main_data.hdf5");
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if path.is_dir() {
        let file = in_dataset_dir(path);
        if file.is_file() {
            return Ok(file);
        }
        bail!("{}: a directory without data/main_data.hdf5, expected a Minari dataset directory", path.display());
    }
    let root = minari_root();
    let file = in_dataset_dir(&root.join(path));
    if file.is_file() {
        return Ok(file);
    }
    bail!("{}: no such file, and no Minari dataset of that id under {} (MINARI_DATASETS_PATH or ~/.minari/datasets)", path.display(), root.display())
}

/// The embedded `redm_datasets` helper module, loaded on first use.
fn module<'py>(py: Python<'py>) -> Result<Bound<'py, PyModule>> {
    if let Ok(m) = py.import("redm_datasets") {
        return Ok(m);
    }
    let code = CString::new(REDM_DATASETS_PY).context("redm_datasets.py contains a NUL byte")?;
    PyModule::from_code(py, &code, c"redm_datasets.py", c"redm_datasets")
        .map_err(|e| py_error(py, e, "loading redm's h5py helpers (scripts/redm_datasets.py; h5py comes with the venv of scripts/setup.sh)"))
}

/// A float32 or bool array from the helper, with its shape.
struct Array<T> {
    shape: Vec<usize>,
    data: Vec<T>,
}

fn array<T: numpy::Element + Copy>(obj: &Bound<'_, PyAny>, file: &Path, key: &str) -> Result<Array<T>> {
    let a = obj.cast::<PyArrayDyn<T>>().map_err(|e| anyhow!("{}: key `{key}`: unexpected array type: {e}", file.display()))?;
    let ro = a.readonly();
    let data = ro.as_slice().map_err(|e| anyhow!("{}: key `{key}`: {e}", file.display()))?.to_vec();
    Ok(Array { shape: a.shape().to_vec(), data })
}

fn get<'py>(dict: &Bound<'py, PyDict>, key: &str) -> Result<Option<Bound<'py, PyAny>>> {
    dict.get_item(key).map_err(|e| anyhow!("dict lookup of `{key}`: {e}"))
}

/// Rows of an `[N, cols]` array (`[N]` is accepted when cols is 1); `what` names the dimension.
fn rows_of(file: &Path, key: &str, shape: &[usize], cols: usize, what: &str) -> Result<usize> {
    match *shape {
        [n, c] if c == cols => Ok(n),
        [n] if cols == 1 => Ok(n),
        [_, c] => bail!("{}: key `{key}`: expected {cols} columns ({what}), found {c} (shape {shape:?})", file.display()),
        _ => bail!("{}: key `{key}`: expected shape [N, {cols}] ({what}), found {shape:?}", file.display()),
    }
}

/// Rows of an `[N]` (or `[N, 1]`) array.
fn len_of(file: &Path, key: &str, shape: &[usize]) -> Result<usize> {
    match *shape {
        [n] | [n, 1] => Ok(n),
        _ => bail!("{}: key `{key}`: expected shape [N], found {shape:?}", file.display()),
    }
}

fn same_rows(file: &Path, key: &str, n: usize, reference: &str, expected: usize) -> Result<()> {
    if n != expected {
        bail!("{}: key `{key}` has {n} rows but `{reference}` has {expected}", file.display());
    }
    Ok(())
}

/// Names the first NaN/Inf of a row-major array by key, row and column.
fn check_finite(file: &Path, key: &str, data: &[f32], cols: usize) -> Result<()> {
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        bail!("{}: key `{key}`: non-finite value {} at row {}, column {}", file.display(), data[i], i / cols, i % cols);
    }
    Ok(())
}

fn parse_metadata(file: &Path, json: &str) -> Result<Metadata> {
    serde_json::from_str(json).with_context(|| format!("{}: metadata", file.display()))
}

fn row(v: &[f32], d: usize, i: usize) -> &[f32] {
    &v[i * d..(i + 1) * d]
}

/// Reads a D4RL-layout file (see the module docs for the semantics).
pub fn load_d4rl(file: &Path, task: Task) -> Result<OfflineData> {
    let (od, ad) = (task.obs_dim(), task.act_dim());
    type Raw = (Option<Array<f32>>, Option<Array<f32>>, Option<Array<f32>>, Option<Array<f32>>, Option<Array<bool>>, Option<Array<bool>>, String);
    let raw: Raw = with_python(|py| {
        let out = module(py)?
            .call_method1("read_d4rl", (file.as_os_str(),))
            .map_err(|e| py_error(py, e, &format!("reading {}", file.display())))?;
        let out = out.cast::<PyTuple>().map_err(|e| anyhow!("read_d4rl returned {e}"))?;
        let arrays = out.get_item(0).map_err(|e| py_error(py, e, "read_d4rl()[0]"))?;
        let arrays = arrays.cast::<PyDict>().map_err(|e| anyhow!("read_d4rl returned {e}"))?;
        let meta: String = out.get_item(1).and_then(|m| m.extract()).map_err(|e| py_error(py, e, "read_d4rl()[1]"))?;
        let f = |key: &str| -> Result<Option<Array<f32>>> { get(arrays, key)?.map(|a| array(&a, file, key)).transpose() };
        let b = |key: &str| -> Result<Option<Array<bool>>> { get(arrays, key)?.map(|a| array(&a, file, key)).transpose() };
        Ok((f("observations")?, f("actions")?, f("next_observations")?, f("rewards")?, b("terminals")?, b("timeouts")?, meta))
    })?;
    let (obs, act, next, rew, term, tout, meta) = raw;
    let missing: Vec<&str> = [("observations", obs.is_none()), ("actions", act.is_none()), ("rewards", rew.is_none()), ("terminals", term.is_none()), ("timeouts", tout.is_none())]
        .iter()
        .filter(|(_, m)| *m)
        .map(|(k, _)| *k)
        .collect();
    let (Some(obs), Some(act), Some(rew), Some(term), Some(tout)) = (obs, act, rew, term, tout) else {
        let keys: Vec<String> = missing.iter().map(|k| format!("`{k}`")).collect();
        bail!("{}: missing key {} (a D4RL file has observations, actions, rewards, terminals, timeouts and optionally next_observations)", file.display(), keys.join(", "));
    };
    let obs_what = format!("the {task} observation dim");
    let n = rows_of(file, "observations", &obs.shape, od, &obs_what)?;
    if n == 0 {
        bail!("{}: key `observations`: empty, the file has no transitions", file.display());
    }
    same_rows(file, "actions", rows_of(file, "actions", &act.shape, ad, &format!("the {task} action dim"))?, "observations", n)?;
    same_rows(file, "rewards", len_of(file, "rewards", &rew.shape)?, "observations", n)?;
    same_rows(file, "terminals", len_of(file, "terminals", &term.shape)?, "observations", n)?;
    same_rows(file, "timeouts", len_of(file, "timeouts", &tout.shape)?, "observations", n)?;
    if let Some(next) = &next {
        same_rows(file, "next_observations", rows_of(file, "next_observations", &next.shape, od, &obs_what)?, "observations", n)?;
    }
    check_finite(file, "observations", &obs.data, od)?;
    check_finite(file, "actions", &act.data, ad)?;
    check_finite(file, "rewards", &rew.data, 1)?;
    if let Some(next) = &next {
        check_finite(file, "next_observations", &next.data, od)?;
    }
    let mut data = OfflineData::new(od, ad);
    data.metadata = parse_metadata(file, &meta)?;
    for i in 0..n {
        let (terminal, timeout) = (term.data[i], tout.data[i]);
        let next_obs = match &next {
            Some(next) => row(&next.data, od, i),
            // Without next_observations the successor is the next row, inside the episode only.
            None if terminal || timeout || i + 1 == n => {
                data.dropped += 1;
                data.start_episode();
                continue;
            }
            None => row(&obs.data, od, i + 1),
        };
        data.push(Transition { obs: row(&obs.data, od, i), action: row(&act.data, ad, i), reward: rew.data[i], next_obs, terminal, timeout })?;
    }
    if data.is_empty() {
        bail!("{}: no transition has a known successor (every episode is a single step and the file has no `next_observations`)", file.display());
    }
    Ok(data)
}

/// Reads a Minari `main_data.hdf5`: `episode_{i}` groups in order of i, `observations` with the
/// reset observation (N + 1 rows), `terminations` as terminals and `truncations` as timeouts.
/// `data/metadata.json` next to it, when present, becomes the metadata.
pub fn load_minari(file: &Path, task: Task) -> Result<OfflineData> {
    let (od, ad) = (task.obs_dim(), task.act_dim());
    type Episode = (String, Option<Array<f32>>, Option<Array<f32>>, Option<Array<f32>>, Option<Array<bool>>, Option<Array<bool>>);
    let (episodes, meta): (Vec<Episode>, String) = with_python(|py| {
        let out = module(py)?
            .call_method1("read_minari", (file.as_os_str(),))
            .map_err(|e| py_error(py, e, &format!("reading {}", file.display())))?;
        let out = out.cast::<PyTuple>().map_err(|e| anyhow!("read_minari returned {e}"))?;
        let meta: String = out.get_item(1).and_then(|m| m.extract()).map_err(|e| py_error(py, e, "read_minari()[1]"))?;
        let list = out.get_item(0).map_err(|e| py_error(py, e, "read_minari()[0]"))?;
        let list = list.cast::<PyList>().map_err(|e| anyhow!("read_minari returned {e}"))?;
        let mut episodes = Vec::new();
        for item in list.iter() {
            let (name, arrays): (String, Bound<PyDict>) = item.extract().map_err(|e| py_error(py, e, "read_minari episode"))?;
            let key = |k: &str| format!("{name}/{k}");
            let f = |k: &str| -> Result<Option<Array<f32>>> { get(&arrays, k)?.map(|a| array(&a, file, &key(k))).transpose() };
            let b = |k: &str| -> Result<Option<Array<bool>>> { get(&arrays, k)?.map(|a| array(&a, file, &key(k))).transpose() };
            episodes.push((name.clone(), f("observations")?, f("actions")?, f("rewards")?, b("terminations")?, b("truncations")?));
        }
        Ok((episodes, meta))
    })?;
    if episodes.is_empty() {
        bail!("{}: key `episode_0`: no `episode_*` groups, the dataset is empty", file.display());
    }
    let mut data = OfflineData::new(od, ad);
    data.metadata = parse_metadata(file, &meta)?;
    if let Some(json) = file.parent().map(|d| d.join("metadata.json")).filter(|p| p.is_file()) {
        let text = std::fs::read_to_string(&json).with_context(|| format!("reading {}", json.display()))?;
        let extra: Metadata = serde_json::from_str(&text).with_context(|| format!("{}: not a JSON object", json.display()))?;
        data.metadata.extend(extra);
    }
    let obs_what = format!("the {task} observation dim");
    for (name, obs, act, rew, term, trunc) in episodes {
        let missing: Vec<String> = [("observations", obs.is_none()), ("actions", act.is_none()), ("rewards", rew.is_none()), ("terminations", term.is_none()), ("truncations", trunc.is_none())]
            .iter()
            .filter(|(_, m)| *m)
            .map(|(k, _)| format!("`{name}/{k}`"))
            .collect();
        let (Some(obs), Some(act), Some(rew), Some(term), Some(trunc)) = (obs, act, rew, term, trunc) else {
            bail!("{}: missing key {} (a Minari episode has observations, actions, rewards, terminations, truncations)", file.display(), missing.join(", "));
        };
        let k = |key: &str| format!("{name}/{key}");
        let steps = rows_of(file, &k("actions"), &act.shape, ad, &format!("the {task} action dim"))?;
        let rows = rows_of(file, &k("observations"), &obs.shape, od, &obs_what)?;
        if rows != steps + 1 {
            bail!("{}: key `{}` has {rows} rows but `{}` has {steps}; Minari stores N + 1 observations (the reset one too)", file.display(), k("observations"), k("actions"));
        }
        same_rows(file, &k("rewards"), len_of(file, &k("rewards"), &rew.shape)?, &k("actions"), steps)?;
        same_rows(file, &k("terminations"), len_of(file, &k("terminations"), &term.shape)?, &k("actions"), steps)?;
        same_rows(file, &k("truncations"), len_of(file, &k("truncations"), &trunc.shape)?, &k("actions"), steps)?;
        check_finite(file, &k("observations"), &obs.data, od)?;
        check_finite(file, &k("actions"), &act.data, ad)?;
        check_finite(file, &k("rewards"), &rew.data, 1)?;
        data.start_episode();
        for i in 0..steps {
            data.push(Transition {
                obs: row(&obs.data, od, i),
                action: row(&act.data, ad, i),
                reward: rew.data[i],
                next_obs: row(&obs.data, od, i + 1),
                terminal: term.data[i],
                timeout: trunc.data[i],
            })?;
        }
    }
    if data.is_empty() {
        bail!("{}: every `episode_*` group is empty, the dataset has no transitions", file.display());
    }
    Ok(data)
}

/// Writes `data` as a D4RL-layout HDF5 file (`observations`, `actions`, `next_observations`,
/// `rewards`, `terminals`, `timeouts`, and `metadata/<key>` scalars from `data.metadata`),
/// atomically. Missing parent directories are created.
pub fn write_d4rl(path: &Path, data: &OfflineData) -> Result<()> {
    if data.is_empty() {
        bail!("{}: refusing to write an empty dataset", path.display());
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let meta = serde_json::to_string(&data.metadata)?;
    let n = data.len();
    with_python(|py| {
        let ctx = || format!("writing {}", path.display());
        let arrays = PyDict::new(py);
        let mat = |v: &[f32], d: usize| PyArray1::from_slice(py, v).reshape([n, d]).map_err(|e| py_error(py, e, &ctx()));
        let set = |k: &str, v: Bound<'_, PyAny>| arrays.set_item(k, v).map_err(|e| py_error(py, e, &ctx()));
        set("observations", mat(&data.obs, data.obs_dim)?.into_any())?;
        set("actions", mat(&data.actions, data.act_dim)?.into_any())?;
        set("next_observations", mat(&data.next_obs, data.obs_dim)?.into_any())?;
        set("rewards", PyArray1::from_slice(py, &data.rewards).into_any())?;
        set("terminals", PyArray1::from_slice(py, &data.terminals).into_any())?;
        set("timeouts", PyArray1::from_slice(py, &data.timeouts).into_any())?;
        module(py)?
            .call_method1("write_d4rl", (path.as_os_str(), arrays, meta.as_str()))
            .map_err(|e| py_error(py, e, &ctx()))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalized_score_by_hand() {
        // hopper: 100 * (1000 - (-20.272305)) / (3234.3 - (-20.272305)) = 100 * 1020.272305 / 3254.572305
        let s = normalized_score("hopper-medium-v2", 1000.0).unwrap();
        assert!((s - 31.348_890).abs() < 1e-5, "{s}");
        // halfcheetah at 3000: 100 * 3280.178953 / 12415.178953 = 26.42071...
        let s = normalized_score("HalfCheetah-v5", 3000.0).unwrap();
        assert!((s - 26.420_714).abs() < 1e-5, "{s}");
        for (name, lo, hi) in D4RL_REFERENCE {
            assert!(normalized_score(name, lo).unwrap().abs() < 1e-9);
            assert!((normalized_score(name, hi).unwrap() - 100.0).abs() < 1e-9);
        }
        assert_eq!(d4rl_reference("mujoco/walker2d/medium-v0").unwrap(), (1.629008, 4592.3));
        assert_eq!(d4rl_reference("pen-human-v1").unwrap().0, 96.262799);
        let err = normalized_score("inverted-pendulum", 1.0).unwrap_err().to_string();
        assert!(err.contains("inverted-pendulum") && err.contains("hammer"), "{err}");
    }

    fn toy(episodes: &[(usize, bool)]) -> OfflineData {
        // Observation of step t of episode e is [100 e + t, -t]; the last step ends terminal or timed out.
        let mut d = OfflineData::new(2, 1);
        for (e, &(len, terminal)) in episodes.iter().enumerate() {
            for t in 0..len {
                let o = [(100 * e + t) as f32, -(t as f32)];
                let next = [(100 * e + t + 1) as f32, -((t + 1) as f32)];
                let last = t + 1 == len;
                d.push(Transition { obs: &o, action: &[t as f32], reward: 1.0, next_obs: &next, terminal: last && terminal, timeout: last && !terminal }).unwrap();
            }
        }
        d
    }

    #[test]
    fn episodes_follow_flags_and_continuity() {
        let mut d = toy(&[(3, true), (2, false)]);
        assert_eq!(d.episode_starts, [0, 3]);
        assert_eq!(d.episodes(), [0..3, 3..5]);
        assert_eq!(d.completed_episode_returns(), [3.0, 2.0]);
        // A transition that does not continue the last one opens an episode without any flag.
        d.timeouts[4] = false;
        d.push(Transition { obs: &[7.0, 7.0], action: &[0.0], reward: 0.0, next_obs: &[8.0, 8.0], terminal: false, timeout: false }).unwrap();
        assert_eq!(d.episode_starts, [0, 3, 5]);
        d.end_with_timeout();
        assert!(d.timeouts[5]);
        assert!(d.push(Transition { obs: &[1.0], action: &[0.0], reward: 0.0, next_obs: &[1.0, 2.0], terminal: false, timeout: false }).is_err());
    }

    #[test]
    fn select_breaks_episodes_at_gaps_and_concat_keeps_parts_apart() {
        let d = toy(&[(4, true), (3, false)]);
        let s = d.select(&[0, 1, 3, 4, 5]).unwrap();
        // 0,1 consecutive; 3 after a gap; 4 starts episode 2; 5 continues it.
        assert_eq!(s.episode_starts, [0, 2, 3]);
        assert_eq!(s.obs_row(2), d.obs_row(3));
        assert!(s.terminals[2] && !s.terminals[1]);
        let c = OfflineData::concat(&[&d, &d]).unwrap();
        assert_eq!(c.len(), 14);
        assert_eq!(c.episode_starts, [0, 4, 7, 11]);
        let t = c.tensors(Device::Cpu);
        assert_eq!(t.obs.size(), [14, 2]);
        assert_eq!(t.terminals.size(), [14]);
        assert_eq!(f64::try_from(t.terminals.sum(Kind::Float)).unwrap(), 2.0);
    }
}
