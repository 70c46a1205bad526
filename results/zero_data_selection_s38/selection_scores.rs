use redm::config::Config;
use redm::rehearsal::{initial_states, load_candidates, new_candidate, new_policy, rehearsal_set, returns_in_models, CandidateSet};
use std::path::Path;
use tch::Device;

#[test]
#[ignore]
fn selection_scores() {
    tch::set_num_threads(std::env::var("TH").ok().and_then(|v| v.parse().ok()).unwrap_or(2));
    let horizons: Vec<i64> = std::env::var("HZ").unwrap_or("20,200".into()).split(',').map(|v| v.parse().unwrap()).collect();
    let dev = Device::Cpu;
    let out = std::env::var("OUT").unwrap();
    let mut lines = vec!["run,set,horizon,snapshot,mean,min".to_string()];
    for run in std::env::var("RUNS").unwrap().split(',') {
        let run = Path::new(run);
        let config = Config::load(Some(&run.join("config.toml")), &[]).unwrap();
        let (task, cfg) = (config.run.task, &config.redm);
        let mut sets = vec![];
        for (name, set) in [("generated", CandidateSet::Generated), ("random", CandidateSet::Random)] {
            sets.push((name.to_string(), rehearsal_set(&load_candidates(run, &config, set, dev).unwrap(), cfg).unwrap()));
        }
        tch::manual_seed(12345);
        let fresh: Vec<_> = (0..20).map(|_| new_candidate(task, cfg, dev).unwrap()).collect();
        sets.push(("fresh20".into(), rehearsal_set(&fresh, cfg).unwrap()));
        tch::manual_seed(config.run.seed as i64 * 1_000_003 - 2);
        let starts = initial_states(task, cfg, 64, dev);
        let mut pol = new_policy(&config, dev).unwrap();
        for k in 1..=cfg.e_total {
            pol.load(&run.join(format!("checkpoints/snapshots/policy_{k:03}.safetensors"))).unwrap();
            for (name, set) in &sets {
                for &h in &horizons {
                    tch::manual_seed(7);
                    let r = returns_in_models(set, &pol, task, &starts, h);
                    let mean = r.iter().sum::<f64>() / r.len() as f64;
                    let min = r.iter().copied().fold(f64::INFINITY, f64::min);
                    lines.push(format!("{},{name},{h},{k},{mean},{min}", run.display()));
                }
            }
            eprintln!("{} snapshot {k}", run.display());
        }
        std::fs::write(&out, lines.join("\n") + "\n").unwrap();
    }
}
