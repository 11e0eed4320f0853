"""What is trained: image heads, state regressors, fusion strategies, and the out-of-fold
cross-fitting and training loop they share."""
