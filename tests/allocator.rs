//! `run::keep_freed_memory` in a process of its own (mallopt is process-wide and has no getter):
//! LibTorch's activations stop page-faulting back in once the thresholds are fixed.

/// Minor page faults while 8 tensors of 2 MiB are made, touched and dropped, 10 times over.
fn faults_of_churn() -> i64 {
    let usage = || {
        // SAFETY: getrusage writes the struct it is given.
        let mut r: libc::rusage = unsafe { std::mem::zeroed() };
        unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut r) };
        r.ru_minflt
    };
    let churn = || {
        let live: Vec<tch::Tensor> = (0..8).map(|_| tch::Tensor::ones([512 * 1024], (tch::Kind::Float, tch::Device::Cpu))).collect();
        drop(live);
    };
    churn();
    let before = usage();
    for _ in 0..10 {
        churn();
    }
    usage() - before
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn freed_tensors_are_reused_without_page_faults() {
    // glibc 2.36's defaults fault 8192 pages back in over the 10 rounds (of 40960 touched).
    let default = faults_of_churn();
    redm::run::keep_freed_memory();
    faults_of_churn();
    let kept = faults_of_churn();
    eprintln!("minor faults: {default} with glibc's defaults, {kept} after keep_freed_memory");
    assert!(kept < 1_000 && 4 * kept < default, "{kept} minor faults after keep_freed_memory (default: {default})");
}
