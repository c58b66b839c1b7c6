"""Training curves of the capacity tests under the CPU kernel this process runs (``ATEN_CPU_CAPABILITY``).

The figures behind docs/benchmarks.md "Test verdicts across CPU kernels": for each preset, the test's own
fit (``tests/test_capacity.py``: ``fit_curve``, its fixture, seed, optimiser and step counts), and from its
curve the error after the last step against the statistic the test reads (the evaluation of the second half
with the lowest ADE, and its FDE). One line per preset, ADE / FDE in m, and CV's on the same windows.

Usage (one kernel per process; torch reads the variable at start-up):

    for cap in default avx2 avx512; do
      ATEN_CPU_CAPABILITY=$cap OMP_NUM_THREADS=1 python bench/capacity_curves.py two-channel mha-lstm-cv
    done
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import test_capacity as cap  # noqa: E402  (the test's own fit, so these figures are the test's)

from xtrack.model.physics import predict_baseline  # noqa: E402
from xtrack.model.synthetic import highway_batch  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    names = sys.argv[1:] or cap.LEARNED
    batch = highway_batch(cap.N_WINDOWS, seed=0)
    cv_ade, cv_fde = cap._errors(predict_baseline("cv", batch).xy, batch)
    print(f"kernel {torch.backends.cpu.get_cpu_capability()}; cv ADE {cv_ade:.2f} / FDE {cv_fde:.2f} m")
    for name in names:
        curve = cap.fit_curve(name, batch)
        steps = curve[-1][0]
        step, a, f = min((c for c in curve if c[0] > steps // 2), key=lambda c: c[1])  # as the test reads it
        print(f"{name} ({steps} steps): best of second half (step {step}) ADE {a:.2f} / FDE {f:.2f} m; last step "
              f"ADE {curve[-1][1]:.2f} / FDE {curve[-1][2]:.2f} m", flush=True)


if __name__ == "__main__":
    main()
