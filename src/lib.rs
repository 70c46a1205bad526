//! redm: Policy Rehearsing (ReDM and ReDM-o, ICLR 2024) in Rust on LibTorch.
//!
//! Module map (paper section in brackets):
//! - [`tasks`]: task knowledge — reward, terminal function, state bounds, rehearsal initial states [3.1]
//! - [`gym`]: the pyo3 bridge to gymnasium for ground-truth evaluation
//! - [`config`], [`run`]: configuration, run directories, metrics, progress, seeding
//! - [`eval`]: policy evaluation in real environments
//! - [`bench`]: side-by-side benchmarks against reference implementations

pub mod bench;
pub mod config;
pub mod eval;
pub mod gym;
pub mod nn;
pub mod run;
pub mod tasks;
