//! Datasets end to end: `redm collect` writes D4RL-layout files that read back with their episode
//! structure; handmade D4RL files (with and without `next_observations`) and Minari datasets
//! (handmade and made by minari itself) load with next observations that never cross an episode;
//! each validation error names the file and the key; subsets are whole transitions drawn by seed;
//! the SAC recipes work with tiny budgets.

use redm::datasets::{self, OfflineData};
use redm::tasks::Task;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

fn redm(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_redm")).args(args).current_dir(cwd).output().unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// Runs `script` with the venv's python (`sys.argv[1]` = `dir`) and returns its stdout.
fn python(script: &str, dir: &Path, envs: &[(&str, &Path)]) -> String {
    let py = redm::gym::venv_python().unwrap();
    let mut cmd = Command::new(py);
    cmd.arg("-c").arg(script).arg(dir);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "python failed:\n{}", text(&o));
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// Every transition's next observation is the next row's observation inside an episode, and
/// never across one.
fn assert_episode_structure(d: &OfflineData) {
    assert_eq!(d.episode_starts.first(), Some(&0));
    for r in d.episodes() {
        assert!(!r.is_empty());
        for i in r.start..r.end - 1 {
            assert_eq!(d.next_obs_row(i), d.obs_row(i + 1), "transition {i} inside an episode");
            assert!(!d.terminals[i] && !d.timeouts[i], "flag inside an episode at {i}");
        }
        if r.end < d.len() {
            assert_ne!(d.next_obs_row(r.end - 1), d.obs_row(r.end), "next obs crosses the boundary at {}", r.end);
        }
    }
}

fn collect(dir: &Path, task: &str, size: usize, file: &str) -> OfflineData {
    let o = redm(&["collect", "--task", task, "--kind", "random", "--out", file, "--set", &format!("collect.size={size}"), "--seed", "1", "--quiet"], dir);
    assert!(o.status.success(), "{}", text(&o));
    datasets::load(&dir.join(file), task.parse().unwrap()).unwrap()
}

#[test]
fn random_collect_reads_back_with_terminals_and_timeouts_apart() {
    let d = tempfile::tempdir().unwrap();
    // Hopper: random play falls within tens of steps, so episodes end in terminals.
    let hop = collect(d.path(), "hopper", 3000, "hopper.hdf5");
    assert_eq!((hop.len(), hop.obs_dim, hop.act_dim), (3000, 11, 3));
    assert!(hop.obs.iter().chain(&hop.next_obs).chain(&hop.actions).chain(&hop.rewards).all(|x| x.is_finite()));
    assert!(hop.actions.iter().all(|a| a.abs() <= 1.0));
    let terminals = hop.terminals.iter().filter(|&&t| t).count();
    assert!(terminals > 20, "{terminals} terminals");
    // Only the last transition, cut by the collection budget, is a timeout.
    assert_eq!(hop.timeouts.iter().filter(|&&t| t).count(), 1);
    assert!(hop.timeouts[2999] && !hop.terminals[2999]);
    assert_eq!(hop.episode_starts.len(), terminals + 1);
    assert_episode_structure(&hop);
    assert_eq!(hop.dropped, 0);
    assert_eq!(hop.metadata["kind"], "random");
    assert_eq!(hop.metadata["size"], 3000);
    assert_eq!(hop.metadata["seed"], 1);
    assert_eq!(hop.metadata["env_id"], "redm/Hopper-v5");
    assert_eq!(hop.metadata["param"], 1.0);
    assert_eq!(hop.metadata["redm_version"], env!("CARGO_PKG_VERSION"));
    assert!(hop.metadata["policy_return"].as_f64().unwrap() > -20.0);

    // HalfCheetah never terminates: its episodes end in 1000-step time limits.
    let hc = collect(d.path(), "halfcheetah", 2500, "hc.hdf5");
    assert_eq!((hc.len(), hc.obs_dim, hc.act_dim), (2500, 17, 6));
    assert!(hc.terminals.iter().all(|&t| !t));
    let timeouts: Vec<usize> = (0..hc.len()).filter(|&i| hc.timeouts[i]).collect();
    assert_eq!(timeouts, [999, 1999, 2499]);
    assert_eq!(hc.episode_starts, [0, 1000, 2000]);
    assert_episode_structure(&hc);
    // The same seed collects the same data.
    assert_eq!(collect(d.path(), "halfcheetah", 2500, "hc2.hdf5").obs, hc.obs);

    // The file is plain D4RL layout for other tools.
    let layout = python(
        "import h5py, sys\nf = h5py.File(sys.argv[1] + '/hc.hdf5')\n\
         print(sorted(f.keys()))\nprint([str(f[k].dtype) for k in ['observations', 'actions', 'next_observations', 'rewards', 'terminals', 'timeouts']])\n\
         print(f['metadata/kind'][()].decode(), int(f['metadata/size'][()]), float(f['metadata/param'][()]))",
        d.path(),
        &[],
    );
    assert_eq!(
        layout,
        "['actions', 'metadata', 'next_observations', 'observations', 'rewards', 'terminals', 'timeouts']\n\
         ['float32', 'float32', 'float32', 'float32', 'bool', 'bool']\nrandom 2500 1.0\n"
    );
}

#[test]
fn d4rl_file_without_next_observations_pairs_within_episodes_only() {
    let d = tempfile::tempdir().unwrap();
    // Episodes of 4 (terminal), 3 (timeout) and 2 (cut by the end of the file) steps; row i has
    // obs [i, 10+i, 20+i, 30+i]. Actions are 1-D, rewards [N, 1], terminals float: all accepted.
    python(
        "import h5py, numpy as np, sys\n\
         obs = np.array([[i, 10 + i, 20 + i, 30 + i] for i in range(9)], dtype=np.float64)\n\
         with h5py.File(sys.argv[1] + '/nonext.hdf5', 'w') as f:\n\
         \x20   f['observations'] = obs\n\
         \x20   f['actions'] = np.arange(9, dtype=np.float32) / 10\n\
         \x20   f['rewards'] = np.arange(9, dtype=np.float32).reshape(9, 1)\n\
         \x20   f['terminals'] = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0], dtype=np.float32)\n\
         \x20   f['timeouts'] = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0], dtype=bool)\n",
        d.path(),
        &[],
    );
    let data = datasets::load(&d.path().join("nonext.hdf5"), Task::InvertedPendulum).unwrap();
    let kept = [0usize, 1, 2, 4, 5, 7];
    assert_eq!(data.len(), kept.len());
    assert_eq!(data.dropped, 3);
    assert_eq!(data.episode_starts, [0, 3, 5]);
    for (j, &i) in kept.iter().enumerate() {
        let f = i as f32;
        assert_eq!(data.obs_row(j), [f, 10.0 + f, 20.0 + f, 30.0 + f]);
        assert_eq!(data.next_obs_row(j), [f + 1.0, 11.0 + f, 21.0 + f, 31.0 + f]);
        assert_eq!(data.action_row(j), [f / 10.0]);
        assert_eq!(data.rewards[j], f);
    }
    // The terminal and timed-out steps had no recorded successor and were dropped with their flags.
    assert!(data.terminals.iter().chain(&data.timeouts).all(|&t| !t));
    assert_episode_structure(&data);
}

#[test]
fn minari_datasets_load_handmade_and_made_by_minari() {
    let d = tempfile::tempdir().unwrap();
    // Groups episode_0, episode_2, episode_10 (numeric order, not lexicographic), N + 1 observations.
    python(
        "import h5py, numpy as np, os, sys\n\
         path = sys.argv[1] + '/test/hand-v0/data'\nos.makedirs(path)\n\
         with h5py.File(path + '/main_data.hdf5', 'w') as f:\n\
         \x20   for e, (n, term, trunc) in {0: (3, [0, 0, 1], [0, 0, 0]), 2: (2, [0, 0], [0, 1]), 10: (1, [0], [0])}.items():\n\
         \x20       g = f.create_group(f'episode_{e}')\n\
         \x20       g['observations'] = np.array([[100 * e + t, 0, 0, -t] for t in range(n + 1)], dtype=np.float64)\n\
         \x20       g['actions'] = np.full((n, 1), e, dtype=np.float32)\n\
         \x20       g['rewards'] = np.ones(n, dtype=np.int64)\n\
         \x20       g['terminations'] = np.array(term, dtype=bool)\n\
         \x20       g['truncations'] = np.array(trunc, dtype=bool)\n",
        d.path(),
        &[],
    );
    let data = datasets::load(&d.path().join("test/hand-v0"), Task::InvertedPendulum).unwrap();
    assert_eq!(data.len(), 6);
    assert_eq!(data.episode_starts, [0, 3, 5]);
    assert_eq!(data.actions, [0.0, 0.0, 0.0, 2.0, 2.0, 10.0]);
    assert_eq!(data.terminals, [false, false, true, false, false, false]);
    assert_eq!(data.timeouts, [false, false, false, false, true, false]);
    assert_eq!(data.obs_row(3), [200.0, 0.0, 0.0, 0.0]);
    assert_eq!(data.next_obs_row(5), [1001.0, 0.0, 0.0, -1.0]);
    assert_episode_structure(&data);

    // A dataset written by minari itself, found by id under MINARI_DATASETS_PATH.
    let out = python(
        "import gymnasium as gym, minari, numpy as np, warnings\nfrom minari.data_collector import EpisodeBuffer\n\
         warnings.simplefilter('ignore')\nenv = gym.make('InvertedPendulum-v5')\nbufs = []\n\
         for ep in range(3):\n\
         \x20   o, _ = env.reset(seed=ep); obs, acts, rews, terms, truncs = [o], [], [], [], []\n\
         \x20   env.action_space.seed(ep)\n\
         \x20   while not (terms and (terms[-1] or truncs[-1])):\n\
         \x20       a = env.action_space.sample(); o, r, t, tr, _ = env.step(a)\n\
         \x20       obs.append(o); acts.append(a); rews.append(r); terms.append(t); truncs.append(tr)\n\
         \x20   bufs.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(obs), actions=np.array(acts), rewards=np.array(rews, dtype=np.float64), terminations=np.array(terms), truncations=np.array(truncs), infos={}))\n\
         ds = minari.create_dataset_from_buffers('test/pendulum-v0', bufs, env=env)\n\
         print(ds.total_steps, sum(float(b.rewards.sum()) for b in bufs), sum(int(b.terminations.sum()) for b in bufs))",
        d.path(),
        &[("MINARI_DATASETS_PATH", d.path())],
    );
    let nums: Vec<f64> = out.split_whitespace().map(|x| x.parse().unwrap()).collect();
    std::env::set_var("MINARI_DATASETS_PATH", d.path());
    let m = datasets::load(Path::new("test/pendulum-v0"), Task::InvertedPendulum).unwrap();
    assert_eq!(m.len(), nums[0] as usize);
    assert_eq!(m.rewards.iter().map(|&r| r as f64).sum::<f64>(), nums[1]);
    assert_eq!(m.terminals.iter().filter(|&&t| t).count(), nums[2] as usize);
    assert_eq!(m.episode_starts.len(), 3);
    assert_eq!(m.metadata["dataset_id"], "test/pendulum-v0");
    assert_episode_structure(&m);
}

#[test]
fn validation_errors_name_the_file_and_the_key() {
    let d = tempfile::tempdir().unwrap();
    python(
        "import h5py, numpy as np, os, sys\nd = sys.argv[1]\n\
         def base(n=10):\n\
         \x20   return dict(observations=np.zeros((n, 11), 'f4'), actions=np.zeros((n, 3), 'f4'), rewards=np.zeros(n, 'f4'), terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool))\n\
         def write(name, arrays):\n\
         \x20   with h5py.File(f'{d}/{name}', 'w') as f:\n\
         \x20       for k, v in arrays.items(): f[k] = v\n\
         a = base(); a['observations'] = np.zeros((10, 5), 'f4'); write('obs_dims.hdf5', a)\n\
         a = base(); a['actions'] = np.zeros((10, 2), 'f4'); write('act_dims.hdf5', a)\n\
         a = base(); a['actions'][3, 2] = np.nan; write('nan.hdf5', a)\n\
         a = base(); a['next_observations'] = np.zeros((10, 11), 'f4'); a['next_observations'][7, 0] = np.inf; write('inf.hdf5', a)\n\
         a = base(); del a['rewards']; write('missing.hdf5', a)\n\
         a = base(); a['terminals'] = np.zeros(9, bool); write('length.hdf5', a)\n\
         write('empty.hdf5', base(0))\n\
         os.makedirs(f'{d}/mini/data')\n\
         with h5py.File(f'{d}/mini/data/main_data.hdf5', 'w') as f:\n\
         \x20   for e in range(2):\n\
         \x20       g = f.create_group(f'episode_{e}')\n\
         \x20       g['observations'] = np.zeros((4 if e == 0 else 3, 11)); g['rewards'] = np.zeros(3); g['terminations'] = np.zeros(3, bool); g['truncations'] = np.zeros(3, bool)\n\
         \x20       if e == 0: g['actions'] = np.zeros((3, 3))\n\
         os.makedirs(f'{d}/rows/data')\n\
         with h5py.File(f'{d}/rows/data/main_data.hdf5', 'w') as f:\n\
         \x20   g = f.create_group('episode_0'); g['observations'] = np.zeros((3, 11)); g['actions'] = np.zeros((3, 3)); g['rewards'] = np.zeros(3); g['terminations'] = np.zeros(3, bool); g['truncations'] = np.zeros(3, bool)\n",
        d.path(),
        &[],
    );
    let err = |name: &str| format!("{:#}", datasets::load(&d.path().join(name), Task::Hopper).unwrap_err());
    let cases: &[(&str, &[&str])] = &[
        ("obs_dims.hdf5", &["obs_dims.hdf5", "`observations`", "expected 11 columns", "found 5"]),
        ("act_dims.hdf5", &["act_dims.hdf5", "`actions`", "expected 3 columns", "found 2"]),
        ("nan.hdf5", &["nan.hdf5", "`actions`", "NaN", "row 3", "column 2"]),
        ("inf.hdf5", &["inf.hdf5", "`next_observations`", "inf", "row 7"]),
        ("missing.hdf5", &["missing.hdf5", "missing key `rewards`"]),
        ("length.hdf5", &["length.hdf5", "`terminals` has 9 rows", "`observations` has 10"]),
        ("empty.hdf5", &["empty.hdf5", "`observations`", "empty"]),
        ("mini", &["main_data.hdf5", "missing key `episode_1/actions`"]),
        ("rows", &["main_data.hdf5", "`episode_0/observations` has 3 rows", "`episode_0/actions` has 3", "N + 1"]),
        ("nowhere.hdf5", &["nowhere.hdf5", "no such file"]),
    ];
    for (name, needles) in cases {
        let e = err(name);
        for n in *needles {
            assert!(e.contains(n), "{name}: `{n}` missing from: {e}");
        }
    }
}

#[test]
fn subsets_are_whole_transitions_drawn_by_seed() {
    let d = tempfile::tempdir().unwrap();
    let o = redm(&["collect", "--task", "hopper", "--kind", "random", "--out", "h.hdf5", "--subsets", "200,1000", "--set", "collect.size=3000", "--quiet"], d.path());
    assert!(o.status.success(), "{}", text(&o));
    let full = datasets::load(&d.path().join("h.hdf5"), Task::Hopper).unwrap();
    let a = full.subset(200, 1).unwrap();
    assert_eq!(a, full.subset(200, 1).unwrap());
    let b = full.subset(200, 2).unwrap();
    assert_ne!(a.obs, b.obs);
    // Each picked transition is a whole row of the original, in order; an episode of the subset
    // continues only across transitions that were consecutive in one original episode.
    let index: HashMap<Vec<u32>, usize> = (0..full.len()).map(|i| (full.obs_row(i).iter().map(|x| x.to_bits()).collect(), i)).collect();
    let picked: Vec<usize> = (0..a.len()).map(|j| index[&a.obs_row(j).iter().map(|x| x.to_bits()).collect::<Vec<_>>()]).collect();
    assert!(picked.windows(2).all(|w| w[0] < w[1]));
    for (j, &i) in picked.iter().enumerate() {
        assert_eq!(a.next_obs_row(j), full.next_obs_row(i));
        assert_eq!(a.action_row(j), full.action_row(i));
        assert_eq!((a.rewards[j], a.terminals[j], a.timeouts[j]), (full.rewards[i], full.terminals[i], full.timeouts[i]));
        let continues = j > 0 && picked[j - 1] + 1 == i && !full.episode_starts.contains(&i);
        assert_eq!(!a.episode_starts.contains(&j), continues, "subset row {j} (original {i})");
    }
    assert_episode_structure(&a);
    assert_eq!(a.metadata["subset_of"], 3000);
    assert!(full.subset(0, 1).is_err() && full.subset(3001, 1).is_err());

    // The subsets written by --subsets (seed 0) read back with the same episodes.
    for k in [200usize, 1000] {
        let file = redm::collect::subset_path(&d.path().join("h.hdf5"), k);
        let read = datasets::load(&file, Task::Hopper).unwrap();
        let expected = full.subset(k, 0).unwrap();
        assert_eq!((read.len(), &read.episode_starts, &read.obs, &read.next_obs), (k, &expected.episode_starts, &expected.obs, &expected.next_obs));
        assert_eq!((&read.terminals, &read.timeouts), (&expected.terminals, &expected.timeouts));
        assert_eq!(read.metadata["size"], k);
    }
}

#[test]
fn sac_recipes_with_tiny_budgets() {
    let d = tempfile::tempdir().unwrap();
    let tiny = [
        "--task", "inverted-pendulum", "--quiet",
        "--set", "sac.hidden=[32, 32]", "--set", "sac.batch_size=32", "--set", "sac.learning_starts=50",
        "--set", "collect.eval_every=100", "--set", "collect.eval_episodes=1", "--set", "collect.medium_max_steps=200",
        "--set", "collect.expert_steps=300", "--set", "collect.size=400",
    ];
    // A target every policy reaches: the run stops at its first evaluation, after 100 steps, and
    // medium-replay is those 100 training transitions.
    let mut args = vec!["collect", "--kind", "medium-replay", "--out", "replay.hdf5", "--set", "collect.medium_return=0"];
    args.extend(tiny);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    let replay = datasets::load(&d.path().join("replay.hdf5"), Task::InvertedPendulum).unwrap();
    assert_eq!(replay.len(), 100);
    assert_episode_structure(&replay);
    assert_eq!(replay.metadata["kind"], "medium-replay");
    assert_eq!(replay.metadata["medium_target_reached"], true);
    assert_eq!(replay.metadata["policy_env_steps"], 100);

    // An unreachable target: the medium policy is the one at medium_max_steps (with a warning),
    // the expert the one at expert_steps, and medium-expert holds both rollouts.
    let mut args = vec!["collect", "--kind", "medium-expert", "--out", "me.hdf5", "--set", "collect.medium_return=1e9"];
    args.extend(tiny);
    let o = redm(&args, d.path());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("did not reach the target return"), "{}", text(&o));
    let me = datasets::load(&d.path().join("me.hdf5"), Task::InvertedPendulum).unwrap();
    assert_eq!(me.len(), 800);
    assert!(me.episode_starts.contains(&400), "{:?}", me.episode_starts);
    assert!((me.terminals[399] || me.timeouts[399]) && (me.terminals[799] || me.timeouts[799]));
    assert_episode_structure(&me);
    assert_eq!(me.metadata["medium_target_reached"], false);
    assert_eq!(me.metadata["medium_policy_env_steps"], 200);
    assert_eq!(me.metadata["expert_policy_env_steps"], 300);
    assert_eq!((me.metadata["medium_size"].as_u64(), me.metadata["expert_size"].as_u64()), (Some(400), Some(400)));
    for key in ["medium_policy_return", "expert_policy_return", "data_return_mean"] {
        assert!(me.metadata[key].as_f64().is_some_and(|r| r >= 0.0), "{key}: {:?}", me.metadata.get(key));
    }

    let o = redm(&["collect", "--kind", "mediocre", "--task", "hopper"], d.path());
    assert!(!o.status.success() && text(&o).contains("medium-expert"), "{}", text(&o));
    assert!(!d.path().join("runs/hopper").exists());
}
