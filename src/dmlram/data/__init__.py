"""Episodes in, windows out: the raw-data contract and its parts, the sources (PyBullet sim,
RLDS/TFDS), fetch, and the windowed rows every model reads."""
