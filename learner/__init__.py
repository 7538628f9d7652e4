"""The laptop side: PVP4Real on stable-baselines3, buffers, the training service, evaluation, benchmarks."""
