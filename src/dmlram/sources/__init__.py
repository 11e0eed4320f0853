"""Where episodes come from: `source` (the plan of parts of any dataset, `open_source`), `sim` (the
simulated datasets' episodes), `scene` (the PyBullet environment and its scripted policy, which
the rollouts also use), `rlds` (TFDS/RLDS layouts) and `fetch` (writing the parts)."""
