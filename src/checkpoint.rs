//! Checkpoints: several VarStores in one safetensors file (names prefixed by the store's role,
//! e.g. `actor.trunk.layers.0.weight`) plus a JSON sidecar of counters. Written atomically
//! (temp file, fsync, rename) so a kill at any moment leaves the previous checkpoint loadable.
//!
//! Learners save their Adam moments and step counts too (`optim::OptimState`), as optional
//! entries: a checkpoint written before they were saved still loads, and its optimiser restarts.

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

/// Loads a file written by [`save`] into the same stores; every variable and every `extra` tensor
/// must be present with the same shape, and `extra` tensors are filled in place. `optional` tensors
/// (state older checkpoints lack) are filled when the file has all of them; returns whether it did.
pub fn load(path: &Path, stores: &[(&str, &nn::VarStore)], extra: &[(&str, &Tensor)], optional: &[(&str, &Tensor)]) -> Result<bool> {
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
    let present = optional.iter().filter(|(n, _)| tensors.contains_key(*n)).count();
    if present > 0 && present < optional.len() {
        let absent: Vec<&str> = optional.iter().map(|(n, _)| *n).filter(|n| !tensors.contains_key(*n)).collect();
        bail!("{}: checkpoint has {present} of the {} optional tensors (optimiser state; lacks e.g. {:?}): a damaged or foreign file", path.display(), optional.len(), &absent[..absent.len().min(3)]);
    }
    let restored = present > 0;
    if restored {
        targets.extend(optional.iter().map(|(n, t)| (n.to_string(), t.shallow_clone())));
    }
    for (name, t) in &targets {
        let src = &tensors[name];
        if src.size() != t.size() || src.kind() != t.kind() {
            bail!("{}: tensor `{name}` has shape {:?} ({:?}) in the file but {:?} ({:?}) in the model; the config differs", path.display(), src.size(), src.kind(), t.size(), t.kind());
        }
    }
    tch::no_grad(|| {
        for (name, t) in &targets {
            let _ = t.shallow_clone().copy_(&tensors[name]);
        }
    });
    Ok(restored)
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
        // The file has no optional entries: loaded without them.
        let absent = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        assert!(!load(&p, &[("net", &vs2)], &[("counter", &c2)], &[("opt.m", &absent)]).unwrap());
        for (n, t) in vs.variables() {
            assert!(bool::try_from(t.eq_tensor(&vs2.variables()[&n]).all()).unwrap());
        }
        assert_eq!(f64::try_from(&c2).unwrap(), 7.0);

        // Optional entries that are present are filled; a file with some of them is refused.
        let (m, v) = (Tensor::from_slice(&[1.0f32, 2.0]), Tensor::from_slice(&[3.0f32, 4.0]));
        let with_opt = d.path().join("with_opt.safetensors");
        save(&with_opt, &[("net", &vs)], &[("counter", &counter), ("opt.m", &m), ("opt.v", &v)]).unwrap();
        let (m2, v2) = (m.zeros_like(), v.zeros_like());
        assert!(load(&with_opt, &[("net", &vs2)], &[("counter", &c2)], &[("opt.m", &m2), ("opt.v", &v2)]).unwrap());
        assert!(m2.equal(&m) && v2.equal(&v));
        let partial = d.path().join("partial.safetensors");
        save(&partial, &[("net", &vs)], &[("counter", &counter), ("opt.m", &m)]).unwrap();
        let err = format!("{:#}", load(&partial, &[("net", &vs2)], &[("counter", &c2)], &[("opt.m", &m2), ("opt.v", &v2)]).unwrap_err());
        assert!(err.contains("partial.safetensors") && err.contains("opt.v"), "{err}");

        // Truncated file.
        let bytes = std::fs::read(&p).unwrap();
        let q = d.path().join("truncated.safetensors");
        std::fs::write(&q, &bytes[..bytes.len() / 2]).unwrap();
        let err = format!("{:#}", load(&q, &[("net", &vs2)], &[], &[]).unwrap_err());
        assert!(err.contains("truncated.safetensors") && err.contains("not a readable"), "{err}");
        // Another shape.
        let vs3 = nn::VarStore::new(Device::Cpu);
        let _l3 = nn::linear(vs3.root() / "fc", 4, 2, Default::default());
        let err = format!("{:#}", load(&p, &[("net", &vs3)], &[], &[]).unwrap_err());
        assert!(err.contains("net.fc.weight") && err.contains("shape"), "{err}");
        // Missing role.
        let err = format!("{:#}", load(&p, &[("actor", &vs3)], &[], &[]).unwrap_err());
        assert!(err.contains("lacks"), "{err}");
    }
}
