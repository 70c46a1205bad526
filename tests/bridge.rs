//! Integration tests over the real gymnasium bridge: task knowledge against gymnasium, the
//! parameterised variants against the stock environments, and error reporting.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use redm::gym::{with_python, Env, GymEnv};
use redm::tasks::Task;
use std::ffi::CString;
use tch::{Kind, Tensor};

struct Batch {
    s: Vec<f32>,
    a: Vec<f32>,
    s_next: Vec<f32>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    /// gymnasium's info["reward_forward"] (locomotion tasks), else 0.
    forward: Vec<f64>,
}

/// Actions that reach the terminal states of each task often enough for the test to mean something:
/// uniform random, except energy pumping for MountainCar and Acrobot (random play never finishes).
fn behaviour(task: Task, obs: &[f32], rng: &mut StdRng) -> Vec<f32> {
    let b = task.action_bound() as f32;
    let noise: f32 = rng.random_range(-0.3..0.3);
    match task {
        Task::MountainCar => vec![(obs[1].signum() + noise) * 1.2],
        Task::Acrobot => vec![(obs[5].signum() + noise).clamp(-1.0, 1.0)],
        _ => (0..task.act_dim()).map(|_| rng.random_range(-b..=b)).collect(),
    }
}

fn collect(task: Task, param: f64, steps: usize, seed: u64) -> Batch {
    let mut env = GymEnv::for_task(task, Some(param)).unwrap();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut b = Batch { s: vec![], a: vec![], s_next: vec![], reward: vec![], terminated: vec![], forward: vec![] };
    let mut obs = env.reset(Some(seed)).unwrap();
    for _ in 0..steps {
        let a = behaviour(task, &obs, &mut rng);
        let st = env.step(&a).unwrap();
        b.s.extend(&obs);
        b.a.extend(&a);
        b.s_next.extend(&st.obs);
        b.reward.push(st.reward);
        b.terminated.push(st.terminated);
        b.forward.push(env.info_f64("reward_forward").unwrap().unwrap_or(0.0));
        obs = if st.done() { env.reset(None).unwrap() } else { st.obs };
    }
    b
}

#[test]
fn reward_and_terminal_functions_reproduce_gymnasium() {
    for task in Task::ALL {
        let mut terminals_seen = 0;
        for (k, &param) in task.param().paper_values.iter().step_by(2).enumerate() {
            let n = 400;
            let b = collect(task, param, n, 10 + k as u64);
            let (o, a) = (task.obs_dim() as i64, task.act_dim() as i64);
            let s = Tensor::from_slice(&b.s).view([n as i64, o]);
            let s_next = Tensor::from_slice(&b.s_next).view([n as i64, o]);
            let act = Tensor::from_slice(&b.a).view([n as i64, a]);
            let term: Vec<bool> = Vec::try_from(task.terminal(&s_next)).unwrap();
            let mut r: Vec<f64> = Vec::try_from(task.reward(&s, &act, &s_next).to_kind(Kind::Double)).unwrap();
            if let Some(p) = task.forward_proxy() {
                // Compare everything but the forward term, which needs the unobserved x position.
                let proxy: Vec<f64> =
                    Vec::try_from(s_next.select(1, p.velocity_index as i64).to_kind(Kind::Double) * p.weight).unwrap();
                for i in 0..n {
                    r[i] -= proxy[i];
                }
            }
            for i in 0..n {
                assert_eq!(term[i], b.terminated[i], "{task} param {param} step {i}: terminal");
                let gym_r = b.reward[i] - b.forward[i];
                assert!((r[i] - gym_r).abs() < 1e-4 * (1.0 + gym_r.abs()), "{task} param {param} step {i}: rust {} gym {gym_r}", r[i]);
            }
            terminals_seen += b.terminated.iter().filter(|&&t| t).count();
        }
        if task != Task::HalfCheetah {
            assert!(terminals_seen > 0, "{task}: no terminal transition collected, test would be vacuous");
        }
    }
}

#[test]
fn variants_at_default_parameter_reproduce_stock_envs_step_for_step() {
    // Stock Acrobot-v1 takes discrete torques {0: -1, 1: 0, 2: +1}; the variant takes the torque.
    let code = r#"
import numpy as np, gymnasium as gym, redm_envs
rng = np.random.default_rng(0)
for variant, (_, _, stock) in redm_envs.VARIANTS.items():
    a, b = gym.make(stock), redm_envs.make(variant)
    oa, _ = a.reset(seed=3); ob, _ = b.reset(seed=3)
    assert np.array_equal(oa, ob), (variant, oa, ob)
    for t in range(300):
        if stock == "Acrobot-v1":
            k = int(rng.integers(3)); act_a, act_b = k, np.array([k - 1.0], dtype=np.float32)
        else:
            act_a = act_b = a.action_space.sample()
        ra = a.step(act_a); rb = b.step(act_b)
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4], (variant, t, ra[:4], rb[:4])
        if ra[2] or ra[3]:
            a.reset(seed=t); b.reset(seed=t)
"#;
    with_python(|py| {
        let code = CString::new(code).unwrap();
        py.run(&code, None, None).map_err(|e| redm::gym::py_error(py, e, "stock equivalence"))
    })
    .unwrap();
}

#[test]
fn each_parameter_changes_the_dynamics() {
    for task in Task::ALL {
        let p = task.param();
        let other = *p.paper_values.iter().find(|&&v| v != p.default).unwrap();
        let mut trajs = Vec::new();
        for param in [p.default, other] {
            let mut env = GymEnv::for_task(task, Some(param)).unwrap();
            let mut rng = StdRng::seed_from_u64(1);
            let mut obs = env.reset(Some(1)).unwrap();
            let mut traj: Vec<f32> = Vec::new();
            for _ in 0..10 {
                let st = env.step(&behaviour(task, &obs, &mut rng)).unwrap();
                traj.extend(&st.obs);
                if st.done() {
                    break;
                }
                obs = st.obs;
            }
            trajs.push(traj);
        }
        let n = trajs[0].len().min(trajs[1].len());
        let diff = (0..n).map(|i| (trajs[0][i] - trajs[1][i]).abs()).fold(0.0f32, f32::max);
        assert!(diff > 1e-5, "{task}: {} = {} and {} give the same trajectory", p.name, p.default, other);
    }
}

#[test]
fn python_errors_become_results_with_tracebacks() {
    let err = format!("{:#}", GymEnv::make("NoSuchEnv-v0", &[]).err().unwrap());
    assert!(err.contains("NoSuchEnv") && err.contains("Traceback"), "{err}");
    let mut env = GymEnv::for_task(Task::InvertedPendulum, None).unwrap();
    env.reset(Some(0)).unwrap();
    let err = env.step(&[0.0, 1.0]).unwrap_err().to_string();
    assert!(err.contains("expected 1"), "{err}");
    let err = format!("{:#}", GymEnv::make("redm/Hopper-v5", &[("no_such_kwarg", 1.0)]).err().unwrap());
    assert!(err.contains("no_such_kwarg"), "{err}");
}

#[test]
fn seeded_resets_are_reproducible() {
    let mut env = GymEnv::for_task(Task::Hopper, Some(1.5)).unwrap();
    let a = env.reset(Some(5)).unwrap();
    let b = env.reset(Some(6)).unwrap();
    let c = env.reset(Some(5)).unwrap();
    assert_eq!(a, c);
    assert_ne!(a, b);
}

/// `Task::start_states` (the open-loop test's starts) draws from gymnasium's reset distribution:
/// per observed coordinate, 400 seeded resets and 4096 of redm's draws share their range and
/// mean (uniform draws: the extremes of 400 lie within 1 % of the range's ends).
#[test]
fn start_states_follow_gymnasium_resets() {
    for task in [Task::InvertedPendulum, Task::MountainCar, Task::Acrobot] {
        let o = task.obs_dim() as i64;
        let mut env = GymEnv::for_task(task, None).unwrap();
        let resets: Vec<f32> = (0..400).flat_map(|seed| env.reset(Some(seed)).unwrap()).collect();
        let gym = Tensor::from_slice(&resets).view([400, o]);
        tch::manual_seed(0);
        let ours = task.start_states(4096, tch::Device::Cpu).unwrap();
        assert_eq!(ours.size(), [4096, o], "{task}");
        assert!(!bool::try_from(task.terminal(&ours).any()).unwrap(), "{task}: a start state is terminal");
        for j in 0..o {
            let stats = |t: &Tensor| {
                let c = t.select(1, j);
                [c.min(), c.max(), c.mean(Kind::Float)].map(|v| v.double_value(&[]))
            };
            let (g, r) = (stats(&gym), stats(&ours));
            let width = (r[1] - r[0]).max(g[1] - g[0]);
            let tol = 0.05 * width + 1e-6;
            assert!(g.iter().zip(&r).all(|(a, b)| (a - b).abs() <= tol), "{task} column {j}: gymnasium min/max/mean {g:?}, redm {r:?}");
        }
    }
    assert!(Task::Hopper.start_states(1, tch::Device::Cpu).is_none());
}

/// `Task::mirror` is a symmetry of the real dynamics: from a state and its mirror image, an action
/// and its mirror lead to mirror-image observations (InvertedPendulum at gravity 1.5 through MuJoCo's
/// `set_state`, Acrobot at dt 0.3 through its state), and the action with the wrong sign does not.
/// Acrobot's is exact; InvertedPendulum's is up to its model file's pole, which leans 1 mm to +x
/// over its 0.6 m (`cpole` fromto `0 0 0 0.001 0 0.6`), so upright is not quite an equilibrium.
#[test]
fn mirrors_commute_with_the_real_dynamics() {
    for (task, param, tol) in [(Task::InvertedPendulum, 1.5, 0.02), (Task::Acrobot, 0.3, 1e-9)] {
        let m = task.mirror().unwrap();
        let code = format!(
            r#"
import numpy as np, redm_envs
mo, ma = np.array({obs:?}), np.array({act:?})
env = redm_envs.make("{id}", {key}={param}).unwrapped
rng = np.random.default_rng(0)
def step_from(obs, a):
    env.reset(seed=0)
    if hasattr(env, "set_state"):
        env.set_state(obs[:2], obs[2:])
    else:
        env.state = np.array([np.arctan2(obs[1], obs[0]), np.arctan2(obs[3], obs[2]), obs[4], obs[5]])
    return np.asarray(env.step(a.astype(np.float32))[0], dtype=np.float64)
def draw():
    if hasattr(env, "set_state"):
        return np.concatenate([rng.uniform(-0.5, 0.5, 1), rng.uniform(-0.15, 0.15, 1), rng.uniform(-1, 1, 2)])
    t = rng.uniform(-np.pi, np.pi, 2)
    return np.concatenate([[np.cos(t[0]), np.sin(t[0]), np.cos(t[1]), np.sin(t[1])], rng.uniform(-3, 3, 2)])
same = wrong = 0.0
for i in range(20):
    s, a = draw(), rng.uniform(-{bound}, {bound}, len(ma))
    ref = mo * step_from(s, a)
    same = max(same, np.abs(step_from(mo * s, ma * a) - ref).max())
    wrong = max(wrong, np.abs(step_from(mo * s, -ma * a) - ref).max())
assert same < {tol} and wrong > 0.1, ("{id}", same, wrong)
"#,
            obs = m.obs,
            act = m.act,
            id = task.gym_id(),
            key = task.param().name,
            bound = task.action_bound(),
        );
        with_python(|py| {
            let code = CString::new(code).unwrap();
            py.run(&code, None, None).map_err(|e| redm::gym::py_error(py, e, "mirror symmetry"))
        })
        .unwrap();
    }
}

/// Online SAC's warm-up holds each uniform random action for `sac.warmup_hold` steps and redraws
/// it at every episode start; 1 draws a new action every step (CleanRL's warm-up).
#[test]
fn sac_warmup_holds_each_random_action() {
    use redm::config::Config;
    use redm::rl::{sac, OnlineSpec};
    struct Actions(Vec<(f32, u64)>, u64);
    impl sac::OnlineObserver for Actions {
        fn step(&mut self, _obs: &[f32], action: &[f32], step: &redm::gym::Step) -> anyhow::Result<()> {
            self.0.push((action[0], self.1));
            self.1 = if step.done() { 0 } else { self.1 + 1 };
            Ok(())
        }
    }
    for hold in [1u64, 7] {
        let d = tempfile::tempdir().unwrap();
        let mut config = Config::default();
        config.run.task = Task::MountainCar;
        config.sac = sac::SacConfig { hidden: vec![8, 8], learning_starts: 1100, warmup_hold: hold, ..Default::default() };
        let run = redm::run::RunDir::at(d.path().join("run"), &config, "sac").unwrap();
        let spec = OnlineSpec { task: Task::MountainCar, param: None, total_steps: 1100, eval_every: 1100, eval_episodes: 1, threshold: None, seed: 3, device: tch::Device::Cpu };
        let mut seen = Actions(Vec::new(), 0);
        sac::train_online_with(&spec, &config.sac, &run, &mut seen).unwrap();
        // MountainCar's episodes end at 999 steps (or at the goal): 1100 steps cross an episode start.
        assert!(seen.0.iter().filter(|(_, t)| *t == 0).count() >= 2);
        for w in seen.0.windows(2) {
            let ((a, _), (b, t)) = (w[0], w[1]);
            assert_eq!(a == b, t % hold != 0, "hold {hold}: {a} then {b} at episode step {t}");
        }
    }
}
