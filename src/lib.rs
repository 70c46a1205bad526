//! redm: Policy Rehearsing (ReDM and ReDM-o, ICLR 2024) in Rust on LibTorch.
//!
//! Module map (paper section in brackets):
//! - [`tasks`]: task knowledge — reward, terminal function, state bounds, rehearsal initial states [3.1]
//! - [`gym`]: the pyo3 bridge to gymnasium for ground-truth evaluation
//! - [`config`], [`run`]: configuration, run directories, metrics, progress, seeding
//! - [`nn`]: MLPs, the tanh-Gaussian actor, twin critics, `EnsembleLinear`
//! - [`optim`]: Adam over one flat parameter buffer, Polyak averaging of target networks
//! - [`dynamics`]: Gaussian dynamics models / ensembles trained by NLL
//! - [`encoder`]: context encoders φ (Transformer, GRU) [Eq. 1]
//! - [`rl`]: SAC (`rl::sac`), PPO (`rl::ppo`), TD3+BC (`rl::td3bc`), replay buffers (`rl::buffer`)
//! - [`checkpoint`]: atomic safetensors checkpoints of several VarStores
//! - [`rehearsal`]: ReDM — candidate generation (Alg. 2), policy optimisation (Alg. 3), the loop (Alg. 4)
//! - [`eval`]: policy evaluation in real environments
//! - [`datasets`]: offline data for ReDM-o — D4RL / Minari readers, D4RL writer, subsets, normalised score
//! - [`collect`]: `redm collect`, D4RL-style random / medium / medium-replay / expert / medium-expert datasets
//! - [`experiments`]: `redm experiment NAME`, runs that train for real and write their numbers
//! - [`export`]: export of the adaptive policy (TorchScript, and safetensors weights for a mirrored `nn.Module`)
//! - [`bench`]: side-by-side benchmarks against reference implementations

pub mod bench;
pub mod checkpoint;
pub mod collect;
pub mod config;
pub mod datasets;
pub mod dynamics;
pub mod encoder;
pub mod eval;
pub mod experiments;
pub mod finetune;
pub mod export;
pub mod gym;
pub mod nn;
pub mod offline;
pub mod optim;
pub mod rehearsal;
pub mod rl;
pub mod run;
pub mod tasks;
