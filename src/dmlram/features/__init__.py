"""Frozen image backbones: the registry, the embedder, inference plumbing, the featurize
stage's engine and the features store."""
