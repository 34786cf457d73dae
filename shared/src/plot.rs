//! Plots for benchmarks and reports (PNG through plotters).
