"""Grid benchmark: inverter-fed LC filter with a stochastic resistive load (docs/benchmarks.md, grid)."""
