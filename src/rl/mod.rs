//! Learners: SAC for the (context-conditioned) adaptive policy, PPO for candidate-model
//! generation, and their replay buffer.

pub mod buffer;
pub mod sac;
