//! Replay buffer as preallocated tensors. It also serves context policies: every stored
//! transition remembers where its episode started, so a sample can carry the window of the K
//! transitions that preceded it (the history the encoder sees at run time) and the window that
//! follows it (for the critic's target), with padding masks at episode starts.

use crate::encoder::transition_features;
use anyhow::{bail, Result};
use std::path::Path;
use tch::{Device, Kind, Tensor};

pub struct ReplayBuffer {
    obs: Tensor,
    act: Tensor,
    rew: Tensor,
    next_obs: Tensor,
    terminated: Tensor,
    /// Global index of each slot's transition, and of the first transition of its episode.
    global: Tensor,
    episode_start: Tensor,
    capacity: i64,
    len: i64,
    total: i64,
    current_start: i64,
    device: Device,
}

/// A sampled minibatch; `context` is present when windows were asked for.
pub struct Batch {
    pub obs: Tensor,
    pub act: Tensor,
    pub rew: Tensor,
    pub next_obs: Tensor,
    pub terminated: Tensor,
    pub context: Option<Context>,
}

/// Windows `[B, K, f]` with validity `[B, K]` before acting at s (`window`) and at s' (`next_window`).
pub struct Context {
    pub window: Tensor,
    pub valid: Tensor,
    pub next_window: Tensor,
    pub next_valid: Tensor,
}

impl Batch {
    /// Rows of several batches in one (all with context windows or all without): MOPO / MAPLE mix
    /// real and model transitions this way.
    pub fn cat(parts: &[Batch]) -> Batch {
        let cat = |f: &dyn Fn(&Batch) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        let context = parts.iter().all(|b| b.context.is_some()).then(|| {
            let c = |f: &dyn Fn(&Context) -> &Tensor| Tensor::cat(&parts.iter().filter_map(|b| b.context.as_ref().map(f)).collect::<Vec<_>>(), 0);
            Context { window: c(&|x| &x.window), valid: c(&|x| &x.valid), next_window: c(&|x| &x.next_window), next_valid: c(&|x| &x.next_valid) }
        });
        Batch { obs: cat(&|b| &b.obs), act: cat(&|b| &b.act), rew: cat(&|b| &b.rew), next_obs: cat(&|b| &b.next_obs), terminated: cat(&|b| &b.terminated), context }
    }
}

impl ReplayBuffer {
    pub fn new(capacity: i64, obs_dim: i64, act_dim: i64, device: Device) -> ReplayBuffer {
        let f = |d: &[i64]| Tensor::zeros(d, (Kind::Float, device));
        let i = || Tensor::zeros([capacity], (Kind::Int64, device));
        ReplayBuffer {
            obs: f(&[capacity, obs_dim]),
            act: f(&[capacity, act_dim]),
            rew: f(&[capacity]),
            next_obs: f(&[capacity, obs_dim]),
            terminated: f(&[capacity]),
            global: i(),
            episode_start: i(),
            capacity,
            len: 0,
            total: 0,
            current_start: 0,
            device,
        }
    }

    pub fn len(&self) -> i64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends a batch of consecutive transitions of one episode (`[n, ·]` tensors); `episode_end`
    /// closes the episode after the last one (terminated or truncated).
    pub fn push(&mut self, obs: &Tensor, act: &Tensor, rew: &Tensor, next_obs: &Tensor, terminated: &Tensor, episode_end: bool) {
        let n = obs.size()[0];
        if n > self.capacity {
            // Only the last `capacity` transitions can be kept; the skipped ones still count.
            let skip = n - self.capacity;
            self.total += skip;
            let tail = |t: &Tensor| t.narrow(0, skip, self.capacity);
            return self.push(&tail(obs), &tail(act), &tail(&rew.reshape([n])), &tail(next_obs), &tail(&terminated.reshape([n])), episode_end);
        }
        let globals = Tensor::arange_start(self.total, self.total + n, (Kind::Int64, self.device));
        let slots = globals.remainder(self.capacity);
        let starts = Tensor::full([n], self.current_start, (Kind::Int64, self.device));
        tch::no_grad(|| {
            for (dst, src) in [
                (&self.obs, obs.shallow_clone()),
                (&self.act, act.shallow_clone()),
                (&self.rew, rew.reshape([n]).to_kind(Kind::Float)),
                (&self.next_obs, next_obs.shallow_clone()),
                (&self.terminated, terminated.reshape([n]).to_kind(Kind::Float)),
                (&self.global, globals.shallow_clone()),
                (&self.episode_start, starts),
            ] {
                let _ = dst.shallow_clone().index_copy_(0, &slots, &src.to_device(self.device));
            }
        });
        self.total += n;
        self.len = (self.len + n).min(self.capacity);
        if episode_end {
            self.current_start = self.total;
        }
    }

    /// Uniform minibatch; with `context_len > 0` also the context windows.
    pub fn sample(&self, batch: i64, context_len: i64) -> Batch {
        let idx = Tensor::randint(self.len, [batch], (Kind::Int64, self.device));
        self.gather(&idx, context_len)
    }

    /// The minibatch at slots `idx`.
    pub fn gather(&self, idx: &Tensor, context_len: i64) -> Batch {
        let pick = |t: &Tensor| t.index_select(0, idx);
        let context = (context_len > 0).then(|| {
            // The window before s' is the one before s shifted by this transition: gather the
            // K + 1 transitions once and take both.
            let (w, v) = self.windows(idx, context_len + 1);
            let (first, last) = (|t: &Tensor| t.narrow(1, 0, context_len), |t: &Tensor| t.narrow(1, 1, context_len));
            Context { window: first(&w), valid: first(&v), next_window: last(&w), next_valid: last(&v) }
        });
        Batch { obs: pick(&self.obs), act: pick(&self.act), rew: pick(&self.rew), next_obs: pick(&self.next_obs), terminated: pick(&self.terminated), context }
    }

    /// Window of the k transitions up to and including global index g (g - k + 1 .. g), for each
    /// slot in `idx`, with its validity (same episode, not yet overwritten).
    fn windows(&self, idx: &Tensor, k: i64) -> (Tensor, Tensor) {
        let g = self.global.index_select(0, idx).unsqueeze(1);
        let start = self.episode_start.index_select(0, idx).unsqueeze(1);
        let offsets = Tensor::arange_start(-k + 1, 1, (Kind::Int64, self.device)).unsqueeze(0);
        let gw = &g + offsets;
        let oldest = self.total - self.len;
        let valid = gw.ge_tensor(&start).logical_and(&gw.ge(oldest));
        let slots = gw.clamp_min(oldest).remainder(self.capacity);
        let flat = slots.reshape([-1]);
        let feats = transition_features(&self.obs.index_select(0, &flat), &self.act.index_select(0, &flat), &self.next_obs.index_select(0, &flat));
        let (b, f) = (idx.size()[0], feats.size()[1]);
        let feats = feats.view([b, k, f]) * valid.unsqueeze(-1).to_kind(Kind::Float);
        (feats, valid)
    }

    /// Writes the whole buffer (slots, episode bookkeeping, the transition count and the open
    /// episode's start) to a safetensors file, so a resumed run samples from what the
    /// uninterrupted one would have.
    pub fn save(&self, path: &Path) -> Result<()> {
        let counters = Tensor::from_slice(&[self.total, self.current_start]);
        crate::checkpoint::save(path, &[], &self.entries(&counters))
    }

    /// Reads a file of [`ReplayBuffer::save`] into this buffer, which must have the same capacity
    /// and dims (a differing `buffer_size` is named by the shape check).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let counters = Tensor::zeros([2], (Kind::Int64, Device::Cpu));
        crate::checkpoint::load(path, &[], &self.entries(&counters), &[])?;
        let c = Vec::<i64>::try_from(&counters)?;
        let (total, current_start) = (c[0], c[1]);
        if !(0..=total).contains(&current_start) {
            bail!("{}: replay-buffer counters total {total}, episode start {current_start}: not a buffer's", path.display());
        }
        // Every push keeps len = min(total, capacity).
        (self.len, self.total, self.current_start) = (total.min(self.capacity), total, current_start);
        Ok(())
    }

    fn entries<'a>(&'a self, counters: &'a Tensor) -> [(&'static str, &'a Tensor); 8] {
        [
            ("obs", &self.obs),
            ("act", &self.act),
            ("rew", &self.rew),
            ("next_obs", &self.next_obs),
            ("terminated", &self.terminated),
            ("global", &self.global),
            ("episode_start", &self.episode_start),
            ("counters", counters),
        ]
    }

    /// All stored transitions in storage order: (obs, act, rew, next_obs, terminated).
    pub fn contents(&self) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
        let n = self.len;
        (self.obs.narrow(0, 0, n), self.act.narrow(0, 0, n), self.rew.narrow(0, 0, n), self.next_obs.narrow(0, 0, n), self.terminated.narrow(0, 0, n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(x: f32, d: i64) -> Tensor {
        Tensor::full([1, d], x as f64, (Kind::Float, Device::Cpu))
    }

    #[test]
    fn windows_stop_at_episode_starts_and_next_window_includes_the_transition() {
        let mut b = ReplayBuffer::new(100, 1, 1, Device::Cpu);
        // Episode A: 3 transitions with obs 0,1,2; episode B: 2 transitions with obs 10, 11.
        for (i, end) in [(0.0, false), (1.0, false), (2.0, true), (10.0, false), (11.0, true)] {
            b.push(&row(i, 1), &row(0.5, 1), &Tensor::from_slice(&[1.0f32]), &row(i + 1.0, 1), &Tensor::from_slice(&[0.0f32]), end);
        }
        let idx = Tensor::from_slice(&[2i64, 3, 4]);
        let batch = b.gather(&idx, 2);
        let c = batch.context.unwrap();
        let valid: Vec<bool> = Vec::try_from(c.valid.reshape([-1])).unwrap();
        // slot 2 (A, t=2): sees A's t=0,1; slot 3 (B, t=0): nothing; slot 4 (B, t=1): B's t=0.
        assert_eq!(valid, [true, true, false, false, false, true]);
        let w: Vec<f32> = Vec::try_from(c.window.select(2, 0).reshape([-1])).unwrap();
        assert_eq!(w, [0.0, 1.0, 0.0, 0.0, 0.0, 10.0]);
        let nv: Vec<bool> = Vec::try_from(c.next_valid.reshape([-1])).unwrap();
        assert_eq!(nv, [true, true, false, true, true, true]);
        let nw: Vec<f32> = Vec::try_from(c.next_window.select(2, 0).reshape([-1])).unwrap();
        assert_eq!(nw, [1.0, 2.0, 0.0, 10.0, 10.0, 11.0]);
        // s' - s feature is 1 for every stored transition.
        let d: Vec<f32> = Vec::try_from(c.next_window.select(2, 2).reshape([-1])).unwrap();
        assert_eq!(d, [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn ring_wraps_and_overwritten_history_is_masked() {
        let mut b = ReplayBuffer::new(4, 1, 1, Device::Cpu);
        for i in 0..6 {
            b.push(&row(i as f32, 1), &row(0.0, 1), &Tensor::from_slice(&[0.0f32]), &row(i as f32 + 1.0, 1), &Tensor::from_slice(&[0.0f32]), false);
        }
        assert_eq!(b.len(), 4);
        // Slot 2 holds global 2 (obs 2); transitions 0 and 1 are gone: its window must be empty.
        let c = b.gather(&Tensor::from_slice(&[2i64]), 2).context.unwrap();
        let valid: Vec<bool> = Vec::try_from(c.valid.reshape([-1])).unwrap();
        assert_eq!(valid, [false, false]);
        // Slot 1 holds global 5 (obs 5): window = transitions 3, 4.
        let c = b.gather(&Tensor::from_slice(&[1i64]), 2).context.unwrap();
        let w: Vec<f32> = Vec::try_from(c.window.select(2, 0).reshape([-1])).unwrap();
        assert_eq!(w, [3.0, 4.0]);
    }

    #[test]
    fn save_load_keeps_slots_windows_and_the_open_episode() {
        let fill = |b: &mut ReplayBuffer, from: i32, to: i32| {
            for i in from..to {
                b.push(&row(i as f32, 2), &row(0.1 * i as f32, 1), &Tensor::from_slice(&[i as f32]), &row(i as f32 + 1.0, 2), &Tensor::from_slice(&[0.0f32]), i % 4 == 3);
            }
        };
        // Wrapped (10 transitions in 6 slots) with an episode still open (transitions 8, 9).
        let mut a = ReplayBuffer::new(6, 2, 1, Device::Cpu);
        fill(&mut a, 0, 10);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("buffer.safetensors");
        a.save(&p).unwrap();
        let mut b = ReplayBuffer::new(6, 2, 1, Device::Cpu);
        b.load(&p).unwrap();
        // More transitions after the load continue the open episode in both.
        fill(&mut a, 10, 13);
        fill(&mut b, 10, 13);
        assert_eq!((a.len(), a.total, a.current_start), (b.len(), b.total, b.current_start));
        let all = Tensor::arange(6, (Kind::Int64, Device::Cpu));
        let (x, y) = (a.gather(&all, 3), b.gather(&all, 3));
        for (u, v) in [(&x.obs, &y.obs), (&x.act, &y.act), (&x.rew, &y.rew), (&x.next_obs, &y.next_obs)] {
            assert!(u.equal(v));
        }
        let (cx, cy) = (x.context.unwrap(), y.context.unwrap());
        assert!(cx.window.equal(&cy.window) && cx.valid.equal(&cy.valid) && cx.next_window.equal(&cy.next_window));
        // Transition 11's window (8, 9, 10) reaches back into the episode open at the save.
        let slot = Tensor::from_slice(&[11i64 % 6]);
        let v: Vec<bool> = Vec::try_from(b.gather(&slot, 3).context.unwrap().valid.reshape([-1])).unwrap();
        assert_eq!(v, [true, true, true]);

        // Another capacity is refused with the file and the tensor named.
        let mut c = ReplayBuffer::new(8, 2, 1, Device::Cpu);
        let err = format!("{:#}", c.load(&p).unwrap_err());
        assert!(err.contains("buffer.safetensors") && err.contains("`obs`"), "{err}");
    }
}
