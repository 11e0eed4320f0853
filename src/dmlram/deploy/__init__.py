"""The headline as one policy object: save/load beside its normalisation and manifest, the
batched select_action export, rollout and explain call, and the step-wise predictor."""
