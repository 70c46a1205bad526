//! The thin pyo3 bridge to gymnasium: real environments for ground-truth evaluation, data
//! collection and online fine-tuning. Every Python error becomes an `anyhow` error carrying the
//! Python traceback; nothing here unwraps a Python call.
//!
//! The embedded interpreter is the one redm was built against (`PYO3_PYTHON`, see `build.rs`); the
//! venv's site-packages are put on `sys.path` at start-up because the embedded interpreter ignores
//! `VIRTUAL_ENV`. `REDM_VENV=/path/to/venv` overrides the venv baked in at build time.

use crate::tasks::Task;
use anyhow::{anyhow, bail, Context, Result};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::ffi::CString;
use std::path::PathBuf;
use std::sync::OnceLock;

/// The parameterised variants, embedded so the binary does not depend on the working directory.
const REDM_ENVS_PY: &str = include_str!("../scripts/redm_envs.py");

const SETUP_HINT: &str = "run `bash scripts/setup.sh` from the redm repository (it creates the Python venv and rebuilds redm), \
or point REDM_VENV at a venv that has the packages in requirements.txt";

/// One transition of a real environment. `terminated` and `truncated` are kept apart: a time-limit
/// truncation must be bootstrapped, a termination must not.
#[derive(Clone, Debug)]
pub struct Step {
    pub obs: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// An environment that acts on flat f32 observations and actions.
pub trait Env {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Starts an episode; `Some(seed)` reseeds the environment's RNG.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>>;
    fn step(&mut self, action: &[f32]) -> Result<Step>;
}

/// Formats a Python exception with its traceback.
pub fn py_error(py: Python<'_>, err: PyErr, context: &str) -> anyhow::Error {
    let tb = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow!("{context}: {err}\n{tb}")
}

/// Path of the venv's site-packages that the embedded interpreter must see.
fn site_packages() -> Result<PathBuf> {
    if let Ok(venv) = std::env::var("REDM_VENV") {
        let lib = PathBuf::from(&venv).join("lib");
        let found = std::fs::read_dir(&lib)
            .with_context(|| format!("REDM_VENV={venv}: cannot read {}; {SETUP_HINT}", lib.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.path().join("site-packages"))
            .find(|p| p.is_dir());
        return found.ok_or_else(|| anyhow!("REDM_VENV={venv} has no lib/python*/site-packages; {SETUP_HINT}"));
    }
    let baked = env!("REDM_BUILD_SITE_PACKAGES");
    if baked.is_empty() || !std::path::Path::new(baked).is_dir() {
        bail!("the Python venv redm was built against ({baked:?}) does not exist; {SETUP_HINT}");
    }
    Ok(PathBuf::from(baked))
}

/// The venv's `python` executable, for reference scripts run as separate processes.
pub fn venv_python() -> Result<PathBuf> {
    let site = site_packages()?;
    // <venv>/lib/pythonX.Y/site-packages -> <venv>/bin/python
    let venv = site.ancestors().nth(3).ok_or_else(|| anyhow!("odd site-packages path {}", site.display()))?;
    let python = venv.join("bin").join("python");
    if !python.exists() {
        bail!("{} does not exist; {SETUP_HINT}", python.display());
    }
    Ok(python)
}

fn init() -> Result<()> {
    static INIT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    INIT.get_or_init(|| init_once().map_err(|e| format!("{e:#}")))
        .clone()
        .map_err(|e| anyhow!(e))
}

fn init_once() -> Result<()> {
    let site = site_packages()?;
    // Pin the interpreter's home to the installation it was linked against (see build.rs).
    let home = env!("REDM_BUILD_PYTHON_HOME");
    if std::env::var_os("PYTHONHOME").is_none() && !home.is_empty() {
        std::env::set_var("PYTHONHOME", home);
    }
    Python::attach(|py| -> Result<()> {
        let sys = py.import("sys").map_err(|e| py_error(py, e, "import sys"))?;
        let path = sys.getattr("path").map_err(|e| py_error(py, e, "sys.path"))?;
        let path = path.cast::<PyList>().map_err(|e| anyhow!("sys.path is not a list: {e}"))?;
        path.insert(0, site.to_string_lossy().as_ref())
            .map_err(|e| py_error(py, e, "sys.path.insert"))?;
        for package in ["numpy", "gymnasium", "mujoco"] {
            if let Err(e) = py.import(package) {
                let version = sys.getattr("version").map(|v| v.to_string()).unwrap_or_default();
                bail!(
                    "the embedded Python ({version}) cannot import `{package}` from {}: {e}\n{SETUP_HINT}",
                    site.display()
                );
            }
        }
        let code = CString::new(REDM_ENVS_PY).context("redm_envs.py contains a NUL byte")?;
        PyModule::from_code(py, &code, c"redm_envs.py", c"redm_envs")
            .map_err(|e| py_error(py, e, "loading the redm gymnasium variants (scripts/redm_envs.py)"))?;
        Ok(())
    })
}

/// Runs `f` with the embedded interpreter initialised (venv on `sys.path`, variants registered).
pub fn with_python<R>(f: impl for<'py> FnOnce(Python<'py>) -> Result<R>) -> Result<R> {
    init()?;
    Python::attach(f)
}

/// A gymnasium environment behind the [`Env`] interface.
pub struct GymEnv {
    id: String,
    env: Py<PyAny>,
    step_fn: Py<PyAny>,
    info: Option<Py<PyDict>>,
    obs_dim: usize,
    act_dim: usize,
}

impl GymEnv {
    /// `gym.make(id, **kwargs)` for any registered id (stock or redm variant).
    pub fn make(id: &str, kwargs: &[(&str, f64)]) -> Result<GymEnv> {
        with_python(|py| {
            let ctx = || format!("gymnasium.make({id:?}, {kwargs:?})");
            let module = py.import("redm_envs").map_err(|e| py_error(py, e, "import redm_envs"))?;
            let kw = PyDict::new(py);
            for (k, v) in kwargs {
                kw.set_item(k, v).map_err(|e| py_error(py, e, &ctx()))?;
            }
            let env = module
                .getattr("make")
                .and_then(|make| make.call((id,), Some(&kw)))
                .map_err(|e| py_error(py, e, &ctx()))?;
            let dim = |space: &str| -> Result<usize> {
                let shape = env
                    .getattr(space)
                    .and_then(|s| s.getattr("shape"))
                    .map_err(|e| py_error(py, e, &format!("{id}.{space}.shape")))?;
                let shape: Vec<usize> = shape.extract().map_err(|e| py_error(py, e, &format!("{id}.{space}.shape")))?;
                Ok(shape.iter().product::<usize>().max(1))
            };
            let obs_dim = dim("observation_space")?;
            let act_dim = dim("action_space")?;
            let step_fn = module.getattr("step").map_err(|e| py_error(py, e, "redm_envs.step"))?;
            Ok(GymEnv { id: id.to_string(), env: env.unbind(), step_fn: step_fn.unbind(), info: None, obs_dim, act_dim })
        })
    }

    /// The real environment of `task` with its parameter (None: the stock value).
    pub fn for_task(task: Task, param: Option<f64>) -> Result<GymEnv> {
        let p = task.param();
        let env = GymEnv::make(task.gym_id(), &[(p.name, param.unwrap_or(p.default))])?;
        if env.obs_dim != task.obs_dim() || env.act_dim != task.act_dim() {
            bail!(
                "{}: gymnasium reports obs {} / act {}, task knowledge says {} / {}",
                env.id,
                env.obs_dim,
                env.act_dim,
                task.obs_dim(),
                task.act_dim()
            );
        }
        Ok(env)
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    /// The underlying Python object (`gym.Env`), for tests and analysis.
    pub fn py_env(&self) -> &Py<PyAny> {
        &self.env
    }

    /// A float entry of the `info` dict returned by the last `step` (None if absent).
    pub fn info_f64(&self, key: &str) -> Result<Option<f64>> {
        let Some(info) = &self.info else { return Ok(None) };
        with_python(|py| {
            match info.bind(py).get_item(key).map_err(|e| py_error(py, e, key))? {
                None => Ok(None),
                Some(v) => Ok(Some(v.extract::<f64>().map_err(|e| py_error(py, e, key))?)),
            }
        })
    }
}

/// Copies a 1-D array-like (float32 or float64 ndarray, or a sequence) into a Vec<f32>.
fn obs_to_vec(py: Python<'_>, obs: &Bound<'_, PyAny>, id: &str) -> Result<Vec<f32>> {
    if let Ok(a) = obs.cast::<PyArray1<f64>>() {
        let ro = a.readonly();
        return Ok(ro.as_slice().map_err(|e| anyhow!("{id}: observation: {e}"))?.iter().map(|&x| x as f32).collect());
    }
    if let Ok(a) = obs.cast::<PyArray1<f32>>() {
        let ro = a.readonly();
        return Ok(ro.as_slice().map_err(|e| anyhow!("{id}: observation: {e}"))?.to_vec());
    }
    let flat = py
        .import("numpy")
        .and_then(|np| np.getattr("ravel")?.call1((obs,)))
        .and_then(|a| a.call_method1("astype", ("float32",)))
        .and_then(|a| a.call_method0("tolist"))
        .map_err(|e| py_error(py, e, &format!("{id}: observation is not an array")))?;
    flat.extract().map_err(|e| py_error(py, e, id))
}

impl Env for GymEnv {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn act_dim(&self) -> usize {
        self.act_dim
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        with_python(|py| {
            let kw = PyDict::new(py);
            kw.set_item("seed", seed).map_err(|e| py_error(py, e, "reset"))?;
            let out = self
                .env
                .bind(py)
                .call_method("reset", (), Some(&kw))
                .map_err(|e| py_error(py, e, &format!("{}.reset(seed={seed:?})", self.id)))?;
            let out = out.cast::<PyTuple>().map_err(|e| anyhow!("{}.reset returned {e}", self.id))?;
            let obs = out.get_item(0).map_err(|e| py_error(py, e, "reset()[0]"))?;
            self.info = None;
            obs_to_vec(py, &obs, &self.id)
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        if action.len() != self.act_dim {
            bail!("{}: action has {} entries, expected {}", self.id, action.len(), self.act_dim);
        }
        with_python(|py| {
            let a = PyArray1::from_slice(py, action);
            let out = self
                .step_fn
                .bind(py)
                .call1((self.env.bind(py), a))
                .map_err(|e| py_error(py, e, &format!("{}.step({action:?})", self.id)))?;
            let (obs, reward, terminated, truncated, info): (Bound<PyAny>, f64, bool, bool, Bound<PyAny>) =
                out.extract().map_err(|e| py_error(py, e, &format!("{}.step result", self.id)))?;
            self.info = info.cast_into::<PyDict>().ok().map(|d| d.unbind());
            Ok(Step { obs: obs_to_vec(py, &obs, &self.id)?, reward, terminated, truncated })
        })
    }
}
