"""MKL's single-thread rate on the ensemble's GEMM shapes, through torch.mm (best of 5):

    /tmp/peers/bin/python docs/results/bench-2026-12-13-s10/probes/torch_gemm_shapes.py

Compare with `cargo run --release --example gemm_shapes -- 1` in the same minute.
"""
import time

import torch

torch.set_num_threads(1)
for (m, n, k, tr) in [(256, 200, 200, False), (200, 200, 256, True), (256, 200, 23, False),
                      (256, 36, 200, False), (14, 32, 200, False), (1024, 1024, 1024, False)]:
    a = torch.randn(k, m).t() if tr else torch.randn(m, k)
    b = torch.randn(k, n)
    c = torch.empty(m, n)
    reps = max(10, int(2e9 / (2 * m * n * k)))
    best = 1e9
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, b, out=c)
        best = min(best, (time.perf_counter() - t) / reps)
    print(f"{m}x{n}x{k} {'(A^T) ' if tr else ''}{2 * m * n * k / best / 1e9:.1f} GFLOP/s")
