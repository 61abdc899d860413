"""DGPMP2-ND: a batched, differentiable Gaussian-process motion planner for N-DoF arms."""
