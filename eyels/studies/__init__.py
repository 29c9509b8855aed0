"""Studies over the closed loop: ablations, robustness and light sweeps, benchmarks (``make bench``)."""
