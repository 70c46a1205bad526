"""Shared by the `redm bench` references: threads as redm sets them (N intra-op, 1 inter-op), rates
per repeat, the machine's fp32 matmul rate measured the way redm measures it, and the time a step
spends in matrix products (the floor any implementation on the same kernels pays)."""

import time

import torch


def setup(threads, seed=0):
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(seed)


def rates(step, work, iters, repeats, warmup):
    """`work` units per call of `step(i)`: units/s of `iters` calls, once per repeat, after `warmup`."""
    for i in range(warmup):
        step(i)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(iters):
            step(i)
        out.append(work * iters / (time.perf_counter() - t0))
    return out


def matmul_gflops(repeats, iters=500, n=256):
    """GFLOP/s of n x n @ n x n products (2 n^3 FLOP each), once per repeat."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return rates(lambda _: a.mm(b), 2 * n**3 / 1e9, iters, repeats, warmup=20)


GEMM_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}


def gemm_ms(step, iters=50):
    """Milliseconds per call of `step(i)` spent inside matrix-product kernels (torch.profiler self
    CPU time of mm / addmm / bmm / baddbmm, forward and backward), over `iters` calls."""
    from torch import profiler

    step(0)  # the profiler's own start-up is not the step's
    with profiler.profile(activities=[profiler.ProfilerActivity.CPU]) as prof:
        for i in range(iters):
            step(i)
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in GEMM_OPS) / iters / 1000.0
