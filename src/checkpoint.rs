//! Checkpoints: several VarStores in one safetensors file (names prefixed by the store's role,
//! e.g. `actor.trunk.layers.0.weight`) plus a JSON sidecar of counters. Written atomically
//! (temp file, fsync, rename) so a kill at any moment leaves the previous checkpoint loadable.
//!
//! Adam moments (`optim::Adam`) are not saved: a resumed learner restarts its optimizer state
//! (the README says so).

use anyhow::{anyhow, bail, Context, Result};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use tch::{nn, Tensor};

/// Replaces `path` atomically: `write` fills the temp file `tmp`, which is fsynced and renamed
/// over `path`, so a kill at any moment leaves the previous file (or none).
pub fn replace_atomically(path: &Path, tmp: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    write(tmp)?;
    std::fs::File::open(tmp).with_context(|| format!("opening {}", tmp.display()))?.sync_all()?;
    std::fs::rename(tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_atomically(path, &path.with_extension("tmp"), |tmp| {
        let mut f = std::fs::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes).with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Saves `stores` (role, VarStore) and `extra` tensors into one safetensors file.
pub fn save(path: &Path, stores: &[(&str, &nn::VarStore)], extra: &[(&str, &Tensor)]) -> Result<()> {
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (role, vs) in stores {
        for (name, t) in vs.variables() {
            named.push((format!("{role}.{name}"), t.detach().to_device(tch::Device::Cpu)));
        }
    }
    for (name, t) in extra {
        named.push((name.to_string(), t.detach().to_device(tch::Device::Cpu)));
    }
    replace_atomically(path, &path.with_extension("safetensors.tmp"), |tmp| {
        Tensor::write_safetensors(&named, tmp).with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Loads a file written by [`save`] into the same stores; every variable must be present with the
/// same shape. `extra` tensors are filled in place.
pub fn load(path: &Path, stores: &[(&str, &nn::VarStore)], extra: &[(&str, &Tensor)]) -> Result<()> {
    let tensors: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(|e| anyhow!("{}: not a readable redm checkpoint (truncated or foreign file?): {e}", path.display()))?
        .into_iter()
        .collect();
    let mut targets: Vec<(String, Tensor)> = Vec::new();
    for (role, vs) in stores {
        for (name, t) in vs.variables() {
            targets.push((format!("{role}.{name}"), t));
        }
    }
    for (name, t) in extra {
        targets.push((name.to_string(), t.shallow_clone()));
    }
    let missing: Vec<&str> = targets.iter().filter(|(n, _)| !tensors.contains_key(n)).map(|(n, _)| n.as_str()).collect();
    if !missing.is_empty() {
        bail!("{}: checkpoint lacks {} tensor(s), e.g. {:?}; was it written by another model or config?", path.display(), missing.len(), &missing[..missing.len().min(3)]);
    }
    for (name, t) in &targets {
        let src = &tensors[name];
        if src.size() != t.size() {
            bail!("{}: tensor `{name}` has shape {:?} in the file but {:?} in the model; the config differs", path.display(), src.size(), t.size());
        }
    }
    tch::no_grad(|| {
        for (name, t) in &targets {
            let _ = t.shallow_clone().copy_(&tensors[name]);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn round_trip_and_clear_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _l = nn::linear(vs.root() / "fc", 3, 2, Default::default());
        let counter = Tensor::from_slice(&[7.0f32]);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("ck.safetensors");
        save(&p, &[("net", &vs)], &[("counter", &counter)]).unwrap();

        let vs2 = nn::VarStore::new(Device::Cpu);
        let _l2 = nn::linear(vs2.root() / "fc", 3, 2, Default::default());
        let c2 = Tensor::zeros([1], (Kind::Float, Device::Cpu));
        load(&p, &[("net", &vs2)], &[("counter", &c2)]).unwrap();
        for (n, t) in vs.variables() {
            assert!(bool::try_from(t.eq_tensor(&vs2.variables()[&n]).all()).unwrap());
        }
        assert_eq!(f64::try_from(&c2).unwrap(), 7.0);

        // Truncated file.
        let bytes = std::fs::read(&p).unwrap();
        let q = d.path().join("truncated.safetensors");
        std::fs::write(&q, &bytes[..bytes.len() / 2]).unwrap();
        let err = format!("{:#}", load(&q, &[("net", &vs2)], &[]).unwrap_err());
        assert!(err.contains("truncated.safetensors") && err.contains("not a readable"), "{err}");
        // Another shape.
        let vs3 = nn::VarStore::new(Device::Cpu);
        let _l3 = nn::linear(vs3.root() / "fc", 4, 2, Default::default());
        let err = format!("{:#}", load(&p, &[("net", &vs3)], &[]).unwrap_err());
        assert!(err.contains("net.fc.weight") && err.contains("shape"), "{err}");
        // Missing role.
        let err = format!("{:#}", load(&p, &[("actor", &vs3)], &[]).unwrap_err());
        assert!(err.contains("lacks"), "{err}");
    }
}
