//! Task knowledge: the only thing ReDM knows about an environment (paper Section 3.1).
//!
//! A [`Task`] gives the observation/action spaces, the reward r(s, a, s'), the terminal function,
//! the state bounds that keep generated states reachable, the initial-state distribution used for
//! rehearsal (paper Section 4.1: N(0, I)), and how to build the real environment with a parameter.
//! Every function is batched on tensors; no Python is involved.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use tch::{Device, Kind, Tensor};

/// The environments redm knows. Names are kebab-case; gymnasium ids are accepted as aliases.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Task {
    InvertedPendulum,
    MountainCar,
    Acrobot,
    HalfCheetah,
    Hopper,
    Walker2d,
}

/// The simulator parameter that a task's real environment is built with.
#[derive(Clone, Copy, Debug)]
pub struct TaskParam {
    /// Keyword passed to the redm gymnasium variant (see `scripts/redm_envs.py`).
    pub name: &'static str,
    /// What the parameter means, for `redm envs`.
    pub meaning: &'static str,
    /// Value of the stock environment.
    pub default: f64,
    /// Values the paper evaluates (Section 4.1 and Appendix E).
    pub paper_values: &'static [f64],
}

/// A kinematic link between observed coordinates ([`Task::kinematics`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Link {
    /// position' ≈ position + dt · velocity.
    Linear { pos: usize, vel: usize, dt: f64 },
    /// An angle observed as (cos θ, sin θ) with θ' ≈ θ + dt · θ̇: the pair turns by dt · θ̇.
    Angle { cos: usize, sin: usize, vel: usize, dt: f64 },
}

impl Link {
    /// The same link with its step length multiplied by `k`.
    pub fn scaled(self, k: f64) -> Link {
        match self {
            Link::Linear { pos, vel, dt } => Link::Linear { pos, vel, dt: dt * k },
            Link::Angle { cos, sin, vel, dt } => Link::Angle { cos, sin, vel, dt: dt * k },
        }
    }

    /// The velocity coordinate and the step length.
    pub fn velocity(self) -> (usize, f64) {
        match self {
            Link::Linear { vel, dt, .. } | Link::Angle { vel, dt, .. } => (vel, dt),
        }
    }
}

/// One term of a gradient written in observed coordinates ([`Task::height_gradient`]): `s[a]`
/// (or `s[a] · s[b]`) is part of the component that belongs to velocity `vel`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GradientTerm {
    pub vel: usize,
    pub a: usize,
    pub b: Option<usize>,
}

/// Gymnasium's HalfCheetah/Hopper/Walker2d forward reward is (x_after - x_before) / dt, and x is not
/// in the observation. Task knowledge therefore uses the observed x-velocity of s' as a proxy for
/// that one term; everything else (control cost, healthy reward, termination) is exact.
#[derive(Clone, Copy, Debug)]
pub struct ForwardProxy {
    pub velocity_index: usize,
    pub weight: f64,
}

/// A reflection of a task's observation and action, coordinate by coordinate (each sign ±1):
/// (s, a) ↦ (obs ⊙ s, act ⊙ a). [`Task::mirror`] gives one that the real dynamics, the reward,
/// the terminal function, the state bounds and the reset distribution all commute with.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Mirror {
    pub obs: Vec<f64>,
    pub act: Vec<f64>,
}

impl Mirror {
    /// The signs of a context window's transition features (s, a, s' − s): obs, act, obs.
    pub fn features(&self) -> Vec<f64> {
        self.obs.iter().chain(&self.act).chain(&self.obs).copied().collect()
    }

    /// The action negated, the observation kept: (s, a) ↦ (s, −a).
    pub fn negated_actions(task: Task) -> Mirror {
        Mirror { obs: vec![1.0; task.obs_dim()], act: vec![-1.0; task.act_dim()] }
    }

    /// Both reflections one after the other (the signs multiplied).
    pub fn then(&self, other: &Mirror) -> Mirror {
        let times = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).collect();
        Mirror { obs: times(&self.obs, &other.obs), act: times(&self.act, &other.act) }
    }
}

impl Task {
    pub const ALL: [Task; 6] = [
        Task::InvertedPendulum,
        Task::MountainCar,
        Task::Acrobot,
        Task::HalfCheetah,
        Task::Hopper,
        Task::Walker2d,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Task::InvertedPendulum => "inverted-pendulum",
            Task::MountainCar => "mountain-car",
            Task::Acrobot => "acrobot",
            Task::HalfCheetah => "halfcheetah",
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
        }
    }

    /// The redm gymnasium variant (registered by `scripts/redm_envs.py`).
    pub fn gym_id(self) -> &'static str {
        match self {
            Task::InvertedPendulum => "redm/InvertedPendulum-v5",
            Task::MountainCar => "redm/MountainCarContinuous-v0",
            Task::Acrobot => "redm/AcrobotContinuous-v1",
            Task::HalfCheetah => "redm/HalfCheetah-v5",
            Task::Hopper => "redm/Hopper-v5",
            Task::Walker2d => "redm/Walker2d-v5",
        }
    }

    /// The stock gymnasium id the variant reproduces at the default parameter.
    pub fn stock_gym_id(self) -> &'static str {
        match self {
            Task::InvertedPendulum => "InvertedPendulum-v5",
            Task::MountainCar => "MountainCarContinuous-v0",
            Task::Acrobot => "Acrobot-v1",
            Task::HalfCheetah => "HalfCheetah-v5",
            Task::Hopper => "Hopper-v5",
            Task::Walker2d => "Walker2d-v5",
        }
    }

    pub fn param(self) -> TaskParam {
        const GRAVITY_5: &[f64] = &[0.5, 0.8, 1.0, 1.2, 1.5];
        const GRAVITY_3: &[f64] = &[0.5, 1.0, 1.5];
        let gravity = |paper_values| TaskParam {
            name: "gravity_scale",
            meaning: "gravity as a multiple of the standard -9.81",
            default: 1.0,
            paper_values,
        };
        match self {
            Task::InvertedPendulum => gravity(GRAVITY_5),
            Task::MountainCar => TaskParam {
                name: "coef",
                meaning: "hill shape: v += 0.0015 a - 0.0025 cos(coef x)",
                default: 3.0,
                paper_values: &[2.0, 2.5, 3.0, 3.5, 4.0],
            },
            Task::Acrobot => TaskParam {
                name: "dt",
                meaning: "RK4 integration step in seconds",
                default: 0.2,
                paper_values: &[0.15, 0.2, 0.25, 0.3, 0.4],
            },
            Task::HalfCheetah | Task::Hopper | Task::Walker2d => gravity(GRAVITY_3),
        }
    }

    pub fn obs_dim(self) -> usize {
        match self {
            Task::InvertedPendulum => 4,
            Task::MountainCar => 2,
            Task::Acrobot => 6,
            Task::HalfCheetah => 17,
            Task::Hopper => 11,
            Task::Walker2d => 17,
        }
    }

    pub fn act_dim(self) -> usize {
        match self {
            Task::InvertedPendulum | Task::MountainCar | Task::Acrobot => 1,
            Task::HalfCheetah | Task::Walker2d => 6,
            Task::Hopper => 3,
        }
    }

    /// Symmetric action bound: actions live in [-b, b]^act_dim.
    pub fn action_bound(self) -> f64 {
        match self {
            Task::InvertedPendulum => 3.0,
            _ => 1.0,
        }
    }

    /// Episode length of the real environment (gymnasium's TimeLimit).
    pub fn max_episode_steps(self) -> usize {
        match self {
            Task::MountainCar => 999,
            Task::Acrobot => 500,
            _ => 1000,
        }
    }

    /// Bounds that generated states are clipped to during rehearsal (paper Section 3.1: "the range
    /// of the state space prevents transitioning to unreachable states"). Where gymnasium declares
    /// a finite box it is used; elsewhere the bound is a physically generous range (the rail of the
    /// pendulum cart is [-1, 1]; Hopper/Walker2d velocities are clipped to +-10 by gymnasium).
    pub fn state_bounds(self) -> (Vec<f64>, Vec<f64>) {
        let sym = |high: Vec<f64>| (high.iter().map(|h| -h).collect(), high);
        match self {
            Task::InvertedPendulum => sym(vec![1.0, 0.5, 10.0, 20.0]),
            Task::MountainCar => (vec![-1.2, -0.07], vec![0.6, 0.07]),
            Task::Acrobot => {
                use std::f64::consts::PI;
                sym(vec![1.0, 1.0, 1.0, 1.0, 4.0 * PI, 9.0 * PI])
            }
            Task::HalfCheetah => {
                let mut h = vec![5.0; 8];
                h.extend(vec![30.0; 9]);
                sym(h)
            }
            Task::Hopper => {
                let mut h = vec![2.0, 1.0, 3.0, 3.0, 3.0];
                h.extend(vec![10.0; 6]);
                let (mut lo, hi) = sym(h);
                lo[0] = 0.0;
                (lo, hi)
            }
            Task::Walker2d => {
                let mut h = vec![2.5, 1.5, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0];
                h.extend(vec![10.0; 9]);
                let (mut lo, hi) = sym(h);
                lo[0] = 0.0;
                (lo, hi)
            }
        }
    }

    /// Kinematic links of the observation ([`Link`]): which observed coordinates are a position
    /// (or an angle as cos/sin) and its time derivative, and the env's step length. This is
    /// knowledge of what the observed coordinates *are*, not of the dynamics the paper's
    /// parameters change (gravity, hill shape); `redm.kinematic_prior` adds it to fresh
    /// candidates, which a generic MLP otherwise lacks (session-3 diagnosis in
    /// results/redm_sanity.md). Acrobot's dt is its default 0.2, the parameter the paper varies:
    /// `redm.kinematic_dt_scale` draws each candidate's step from a range around it.
    pub fn kinematics(self) -> Vec<Link> {
        // MuJoCo v5 obs = [qpos[skip..], qvel]: qpos[j] pairs with qvel[j]; dt = frame_skip x timestep.
        let mujoco = |skip: usize, npos: usize, dt: f64| (0..npos).map(|i| Link::Linear { pos: i, vel: npos + i + skip, dt }).collect();
        match self {
            Task::InvertedPendulum => mujoco(0, 2, 0.04),
            // x += v with v already updated: Δx ≈ v (plus the learned part).
            Task::MountainCar => vec![Link::Linear { pos: 0, vel: 1, dt: 1.0 }],
            // obs [cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2]; one RK4 step of dt per env step.
            Task::Acrobot => vec![Link::Angle { cos: 0, sin: 1, vel: 4, dt: 0.2 }, Link::Angle { cos: 2, sin: 3, vel: 5, dt: 0.2 }],
            Task::HalfCheetah => mujoco(1, 8, 0.05),
            Task::Hopper => mujoco(1, 5, 0.008),
            Task::Walker2d => mujoco(1, 8, 0.008),
        }
    }

    /// The task's mirror symmetry, if it has one (`sac.mirror_policy`): InvertedPendulum reflected
    /// about the rail's centre (cart and pole coordinates and the force all negated); Acrobot
    /// reflected about the vertical (both angles, so their sines, and both velocities and the
    /// torque negated, the cosines kept). `None` for MountainCar (the hill and the goal are on
    /// one side) and the locomotion tasks (the reward runs forward).
    pub fn mirror(self) -> Option<Mirror> {
        match self {
            Task::InvertedPendulum => Some(Mirror { obs: vec![-1.0; 4], act: vec![-1.0] }),
            Task::Acrobot => Some(Mirror { obs: vec![1.0, -1.0, 1.0, -1.0, -1.0, -1.0], act: vec![-1.0] }),
            Task::MountainCar | Task::HalfCheetah | Task::Hopper | Task::Walker2d => None,
        }
    }

    /// ∂h/∂q of the height h whose threshold is the terminal function's goal, one component per
    /// velocity coordinate, as terms of the observation (`redm.restoring_stiffness` pulls candidates
    /// down this gradient). Acrobot: h = −cos θ1 − cos(θ1 + θ2), ∂h/∂θ1 = sin θ1 + sin(θ1 + θ2),
    /// ∂h/∂θ2 = sin(θ1 + θ2), and sin(θ1 + θ2) = sin θ1 cos θ2 + cos θ1 sin θ2. `None` where the
    /// goal is not a height.
    pub fn height_gradient(self) -> Option<Vec<GradientTerm>> {
        let term = |vel, a, b| GradientTerm { vel, a, b };
        match self {
            Task::Acrobot => Some(vec![term(4, 1, None), term(4, 1, Some(2)), term(4, 0, Some(3)), term(5, 1, Some(2)), term(5, 0, Some(3))]),
            _ => None,
        }
    }

    /// Where the reward needs a quantity that is not in the observation (MuJoCo locomotion), the
    /// proxy used for it. `None`: [`Task::reward`] is exact.
    pub fn forward_proxy(self) -> Option<ForwardProxy> {
        match self {
            Task::HalfCheetah => Some(ForwardProxy { velocity_index: 8, weight: 1.0 }),
            Task::Hopper => Some(ForwardProxy { velocity_index: 5, weight: 1.0 }),
            Task::Walker2d => Some(ForwardProxy { velocity_index: 8, weight: 1.0 }),
            _ => None,
        }
    }

    /// r(s, a, s') for a batch: `s`, `s_next` are [B, obs_dim], `a` is [B, act_dim] (the raw action
    /// the policy emitted, before the environment clips it). Returns [B] float32.
    pub fn reward(self, s: &Tensor, a: &Tensor, s_next: &Tensor) -> Tensor {
        self.outcome(s, a, s_next).0
    }

    /// The reward ([`Task::reward`], [B] float32) and the terminal flag ([`Task::terminal`], [B]
    /// bool) of a batch of steps, the terminal function evaluated once for both (rollouts need
    /// both at every step).
    pub fn outcome(self, _s: &Tensor, a: &Tensor, s_next: &Tensor) -> (Tensor, Tensor) {
        let done = self.terminal(s_next);
        let terminal = done.to_kind(Kind::Float);
        let ctrl = |w: f64| a.square().sum_dim_intlist(-1, false, Kind::Float) * w;
        let forward = || {
            let p = self.forward_proxy().expect("locomotion task has a forward proxy");
            s_next.select(-1, p.velocity_index as i64).to_kind(Kind::Float) * p.weight
        };
        let reward = match self {
            // Gymnasium v5: reward = 1 while not terminated, 0 on the terminating step.
            Task::InvertedPendulum => 1.0 - terminal,
            Task::MountainCar => terminal * 100.0 - a.select(-1, 0).square().to_kind(Kind::Float) * 0.1,
            Task::Acrobot => terminal - 1.0,
            Task::HalfCheetah => forward() - ctrl(0.1),
            // healthy_reward = is_healthy * 1.0, and unhealthy == terminal for these two.
            Task::Hopper | Task::Walker2d => forward() + (1.0 - terminal) - ctrl(1e-3),
        };
        (reward, done)
    }

    /// Terminal function on s' for a batch: [B] bool.
    pub fn terminal(self, s_next: &Tensor) -> Tensor {
        let col = |i: i64| s_next.select(-1, i);
        match self {
            Task::InvertedPendulum => {
                let nonfinite = s_next.isfinite().logical_not().any_dim(-1, false);
                col(1).abs().gt(0.2).logical_or(&nonfinite)
            }
            Task::MountainCar => col(0).ge(0.45).logical_and(&col(1).ge(0.0)),
            Task::Acrobot => {
                // -cos(t1) - cos(t1 + t2) > 1 written in the observed cos/sin of t1 and t2.
                let (c1, s1, c2, s2) = (col(0), col(1), col(2), col(3));
                let cos12 = &c1 * &c2 - &s1 * &s2;
                (-c1 - cos12).gt(1.0)
            }
            // zeros_like keeps the batch size symbolic when traced (exported candidate models).
            Task::HalfCheetah => col(0).zeros_like().to_kind(Kind::Bool),
            Task::Hopper => {
                // is_healthy: all(-100 < qpos[2:], qvel < 100), z > 0.7, |angle| < 0.2; obs[1:] is
                // qpos[2:] and qvel (clipped to +-10 by gymnasium, so the state range rarely binds).
                let rest = s_next.narrow(-1, 1, s_next.size()[1] - 1);
                let state_ok = rest.gt(-100.0).logical_and(&rest.lt(100.0)).all_dim(-1, false);
                let healthy = state_ok
                    .logical_and(&col(0).gt(0.7))
                    .logical_and(&col(1).gt(-0.2))
                    .logical_and(&col(1).lt(0.2));
                healthy.logical_not()
            }
            Task::Walker2d => {
                let healthy = col(0)
                    .gt(0.8)
                    .logical_and(&col(0).lt(2.0))
                    .logical_and(&col(1).gt(-1.0))
                    .logical_and(&col(1).lt(1.0));
                healthy.logical_not()
            }
        }
    }

    /// Whether reaching a terminal state is the task's goal (its reward is then best there), as
    /// opposed to a failure that ends the episode.
    pub fn terminal_is_goal(self) -> bool {
        matches!(self, Task::MountainCar | Task::Acrobot)
    }

    /// Draws from the real environment's reset distribution (gymnasium's `reset`), [n, obs_dim]
    /// float32; `None` for the locomotion tasks, whose resets perturb a MuJoCo keyframe that the
    /// observation does not show. InvertedPendulum-v5: qpos, qvel ~ U(±0.01); MountainCar:
    /// x ~ U(−0.6, −0.4), v = 0; Acrobot: θ1, θ2, θ̇1, θ̇2 ~ U(±0.1), observed as cos/sin.
    pub fn start_states(self, n: i64, device: Device) -> Option<Tensor> {
        let u = |cols: i64, lo: f64, hi: f64| Tensor::rand([n, cols], (Kind::Float, device)) * (hi - lo) + lo;
        match self {
            Task::InvertedPendulum => Some(u(4, -0.01, 0.01)),
            Task::MountainCar => Some(Tensor::cat(&[u(1, -0.6, -0.4), Tensor::zeros([n, 1], (Kind::Float, device))], 1)),
            Task::Acrobot => {
                let th = u(4, -0.1, 0.1);
                let (t1, t2) = (th.narrow(1, 0, 1), th.narrow(1, 1, 1));
                Some(Tensor::cat(&[t1.cos(), t1.sin(), t2.cos(), t2.sin(), th.narrow(1, 2, 2)], 1))
            }
            Task::HalfCheetah | Task::Hopper | Task::Walker2d => None,
        }
    }

    /// Rehearsal initial states: N(0, diag(scale²)) over the state as in the paper (Section 4.1,
    /// scale 1), clipped to the state bounds so that every start is a reachable state; `scale`
    /// is [obs_dim]. An angle observed as (cos θ, sin θ) ([`Link::Angle`]) is drawn as
    /// θ ~ N(0, scale_cos²) and observed as such, so that its pair lies on the unit circle as
    /// every real observation does (Acrobot: θ = 0 is hanging down). [n, obs_dim] float32.
    pub fn initial_states(self, n: i64, scale: &Tensor, device: Device) -> Tensor {
        let z = Tensor::randn([n, self.obs_dim() as i64], (Kind::Float, device));
        let s = self.clip_to_bounds(&(&z * scale));
        let angles: Vec<(usize, usize)> = self.kinematics().into_iter().filter_map(|l| if let Link::Angle { cos, sin, .. } = l { Some((cos, sin)) } else { None }).collect();
        if angles.is_empty() {
            return s;
        }
        let mut cols: Vec<Tensor> = (0..self.obs_dim() as i64).map(|i| s.select(1, i)).collect();
        for (cos, sin) in angles {
            let theta = z.select(1, cos as i64) * scale.select(0, cos as i64);
            cols[sin] = theta.sin();
            cols[cos] = theta.cos();
        }
        Tensor::stack(&cols, 1)
    }

    /// [`Task::state_bounds`] as float tensors on `device`. Tracing records a tensor made from a
    /// slice as `zeros`, so traced code must take these from outside the trace.
    pub fn bounds_tensors(self, device: Device) -> (Tensor, Tensor) {
        let (lo, hi) = self.state_bounds();
        let t = |v: &[f64]| Tensor::from_slice(v).to_kind(Kind::Float).to_device(device);
        (t(&lo), t(&hi))
    }

    /// Clips states to [`Task::state_bounds`].
    pub fn clip_to_bounds(self, s: &Tensor) -> Tensor {
        let (lo, hi) = self.bounds_tensors(s.device());
        s.clamp_tensor(Some(&lo), Some(&hi))
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let key = s.to_ascii_lowercase().replace(['_', ' '], "-");
        for t in Task::ALL {
            let stock = t.stock_gym_id().to_ascii_lowercase();
            let stock_base = stock.split('-').next().unwrap_or_default().to_string();
            if key == t.name() || key == stock || key == stock_base || key == t.gym_id().to_ascii_lowercase() {
                return Ok(t);
            }
        }
        if matches!(key.as_str(), "mountaincarcontinuous" | "mountaincar") {
            return Ok(Task::MountainCar);
        }
        if key == "invertedpendulum" {
            return Ok(Task::InvertedPendulum);
        }
        let names: Vec<_> = Task::ALL.iter().map(|t| t.name()).collect();
        bail!("unknown task `{s}`; expected one of {}", names.join(", "))
    }
}

impl TryFrom<String> for Task {
    type Error = anyhow::Error;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<Task> for String {
    fn from(t: Task) -> String {
        t.name().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_aliases_parse() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>().unwrap(), t);
            assert_eq!(t.stock_gym_id().parse::<Task>().unwrap(), t);
            assert_eq!(t.gym_id().parse::<Task>().unwrap(), t);
        }
        assert_eq!("MountainCarContinuous".parse::<Task>().unwrap(), Task::MountainCar);
        let err = "cartpole".parse::<Task>().unwrap_err().to_string();
        assert!(err.contains("cartpole") && err.contains("inverted-pendulum"), "{err}");
    }

    #[test]
    fn bounds_match_dims_and_initial_states_respect_them() {
        for t in Task::ALL {
            let (lo, hi) = t.state_bounds();
            assert_eq!(lo.len(), t.obs_dim());
            assert_eq!(hi.len(), t.obs_dim());
            assert!(lo.iter().zip(&hi).all(|(l, h)| l < h), "{t}");
            let s = t.initial_states(512, &Tensor::ones([t.obs_dim() as i64], (Kind::Float, Device::Cpu)), Device::Cpu);
            assert_eq!(s.size(), [512, t.obs_dim() as i64]);
            let lo = Tensor::from_slice(&lo).to_kind(Kind::Float);
            let hi = Tensor::from_slice(&hi).to_kind(Kind::Float);
            assert!(bool::try_from(s.ge_tensor(&lo).all()).unwrap());
            assert!(bool::try_from(s.le_tensor(&hi).all()).unwrap());
            // Angles observed as cos/sin start on the unit circle, spread around it.
            for link in t.kinematics() {
                if let Link::Angle { cos, sin, .. } = link {
                    let r = s.select(1, cos as i64).square() + s.select(1, sin as i64).square();
                    assert!(bool::try_from(r.allclose(&r.ones_like(), 1e-5, 1e-5, false)).unwrap(), "{t}");
                    assert!(s.select(1, sin as i64).std(false).double_value(&[]) > 0.5, "{t}");
                }
            }
        }
    }

    /// The draw is N(0, scale²) before the clip to the bounds: sessions 1–21 clipped z ~ N(0, 1) to
    /// the bounds first, so MountainCar's [0.5, 0.03] gave v within ±0.0021 and a point mass at x = 0.3.
    #[test]
    fn initial_states_have_the_configured_std_before_clipping() {
        let t = Task::MountainCar;
        let s = t.initial_states(20_000, &Tensor::from_slice(&[0.5f32, 0.03]), Device::Cpu);
        let (x, v) = (s.select(1, 0), s.select(1, 1));
        let v_std = v.std(false).double_value(&[]);
        assert!((v_std - 0.03).abs() < 0.001, "v std {v_std}");
        // x ~ N(0, 0.5²) clipped to [-1.2, 0.6]: ~11.5 % at the upper bound, none in between at 0.3.
        let at = |c: f64| f64::try_from(x.eq(c).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        assert!((at(0.6) - 0.115).abs() < 0.01 && at(0.3) < 0.001, "{} {}", at(0.6), at(0.3));
        let x_std = x.std(false).double_value(&[]);
        assert!(x_std > 0.4, "x std {x_std}");
    }

    #[test]
    fn mountain_car_reward_by_hand() {
        let s = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
        let s_next = Tensor::from_slice(&[0.5f32, 0.01, 0.2, 0.01]).view([2, 2]);
        let a = Tensor::from_slice(&[2.0f32, -0.5]).view([2, 1]);
        let r: Vec<f32> = Vec::try_from(Task::MountainCar.reward(&s, &a, &s_next)).unwrap();
        assert!((r[0] - (100.0 - 0.4)).abs() < 1e-5, "{r:?}");
        assert!((r[1] + 0.025).abs() < 1e-6, "{r:?}");
    }

    /// [`Task::mirror`] maps the task knowledge onto itself: signs ±1 of the right dims, the same
    /// reward and terminal flag at mirrored steps (terminal and live ones both present), bounds and
    /// reset ranges that map onto themselves. The real dynamics: `tests/bridge.rs`.
    #[test]
    fn mirrors_leave_reward_terminal_bounds_and_starts_unchanged() {
        let mut with_mirror = 0;
        for t in Task::ALL {
            let Some(m) = t.mirror() else { continue };
            with_mirror += 1;
            assert_eq!((m.obs.len(), m.act.len()), (t.obs_dim(), t.act_dim()), "{t}");
            assert!(m.obs.iter().chain(&m.act).all(|x| x.abs() == 1.0), "{t}");
            let (lo, hi) = t.state_bounds();
            for i in 0..t.obs_dim() {
                let (a, b) = (m.obs[i] * lo[i], m.obs[i] * hi[i]);
                assert_eq!((a.min(b), a.max(b)), (lo[i], hi[i]), "{t} bound {i}");
            }
            let row = |v: &[f64]| Tensor::from_slice(v).to_kind(Kind::Float).unsqueeze(0);
            let (mo, ma) = (row(&m.obs), row(&m.act));
            tch::manual_seed(0);
            let wide = Tensor::full([t.obs_dim() as i64], 3.0, (Kind::Float, Device::Cpu));
            let (s, s_next) = (t.initial_states(4000, &wide, Device::Cpu), t.initial_states(4000, &wide, Device::Cpu));
            let a = (Tensor::rand([4000, t.act_dim() as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0) * t.action_bound();
            let (r, done) = t.outcome(&s, &a, &s_next);
            let (r_m, done_m) = t.outcome(&(&s * &mo), &(&a * &ma), &(&s_next * &mo));
            assert!(r.allclose(&r_m, 1e-6, 1e-6, false), "{t}: reward");
            assert!(bool::try_from(done.eq_tensor(&done_m).all()).unwrap(), "{t}: terminal");
            let share = f64::try_from(done.to_kind(Kind::Float).mean(Kind::Float)).unwrap();
            assert!(share > 0.01 && share < 0.99, "{t}: terminal share {share}");
            let starts = t.start_states(4000, Device::Cpu).unwrap();
            let range = |x: &Tensor| (x.amin(&[0i64][..], false), x.amax(&[0i64][..], false));
            let ((lo, hi), (lo_m, hi_m)) = (range(&starts), range(&(&starts * &mo)));
            assert!(lo.allclose(&lo_m, 0.0, 2e-3, false) && hi.allclose(&hi_m, 0.0, 2e-3, false), "{t}: reset ranges");
        }
        assert_eq!(with_mirror, 2);
    }
}
