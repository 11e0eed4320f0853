"""The sim scenes' tasks without the physics: what each episode is asked (the instructions and
their vocabulary), how the bridge scene chooses and places its two objects, and how an episode
is seeded and named. No pybullet: embed_language reads the vocabulary from here."""

from __future__ import annotations

import numpy as np

# The bridge scene's language: two objects per episode, of two different colours and shapes, and
# an instruction naming the one to take, from paraphrase templates, so that neither the frames
# nor the state tell which (the scripted policy takes the named one; success is it lifted).
# The kuka scene has one block and one instruction.
KUKA_INSTRUCTION = "pick up the block and drop it in the tray"
COLOURS = {"red": (0.85, 0.12, 0.1), "green": (0.1, 0.7, 0.15), "blue": (0.12, 0.25, 0.9), "yellow": (0.9, 0.82, 0.1)}
SHAPES = {"cube": ("cube", "block"), "cylinder": ("cylinder", "can")}  # each shape's words
TEMPLATES = ("pick up the {colour} {shape}", "grab the {colour} {shape}", "lift the {colour} {shape}",
             "put the {colour} {shape} on the disc", "move the {colour} {shape} onto the disc",
             "take the {colour} {shape} to the disc")
MIN_APART_M = 0.11  # centre to centre: the open gripper over one does not touch the other


def _two_objects(rng: np.random.Generator) -> tuple[tuple[str, str], tuple[str, str]]:
    """(shape, colour) of the named object and of the other one: different shapes and colours."""
    shapes, colours = list(SHAPES), list(COLOURS)
    first, second = rng.permutation(len(shapes))[:2], rng.permutation(len(colours))[:2]
    return (shapes[first[0]], colours[second[0]]), (shapes[first[1]], colours[second[1]])


OBJECT_BOX = ((-0.10, -0.20), (0.10, 0.20))  # both objects' spots: the table's centre (0.5, 0) plus this box (m)


SPOT_TRIES = 10_000


def two_spots(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two spots on the same half of the table, MIN_APART_M or more apart, both from one
    distribution: which object is named is drawn afterwards (`named_first`), so that nothing
    about where an object stands (nearer the centre, the arm or the camera) tells which is named."""
    lo, hi = OBJECT_BOX
    first = np.array([0.5, 0.0]) + rng.uniform(lo, hi)
    # a first spot near the middle of its half leaves ~6% of the draws valid: 100 tries failed
    # once in ~30,000 layouts (a fetch of many episodes would stop), 10,000 do not. A layout that
    # found its spot within 100 tries draws the same numbers as before.
    for _ in range(SPOT_TRIES):
        other = np.array([0.5, 0.0]) + rng.uniform(lo, hi)
        if np.linalg.norm(other - first) >= MIN_APART_M and np.sign(other[1]) == np.sign(first[1]):
            return first, other
    raise RuntimeError(f"no spot for the second object in {SPOT_TRIES} draws")


def named_first(rng: np.random.Generator) -> bool:
    """Whether the object on the first spot is the one the instruction names: a fair coin."""
    return bool(rng.integers(2))


def instruction_vocabulary(scene: str) -> list[str]:
    """Every instruction the scene can give (embed_language embeds them all, so that a closed loop
    from fresh conditions looks its instructions up instead of loading the text encoder)."""
    if scene == "kuka":
        return [KUKA_INSTRUCTION]
    return sorted({t.format(colour=c, shape=w) for t in TEMPLATES for c in COLOURS for words in SHAPES.values() for w in words})


def instruction_text(shape: str, colour: str, rng: np.random.Generator) -> str:
    words = SHAPES[shape]
    return TEMPLATES[rng.integers(len(TEMPLATES))].format(colour=colour, shape=words[rng.integers(len(words))])




def episode_rng(seed: int, index: int) -> np.random.Generator:
    """The stream that seeds episode `index` of a sim dataset with `seed`."""
    return np.random.default_rng([seed, index])


def source_id(scene: str, seed: int, index: int) -> str:
    return f"{scene}-{seed}-{index}"


def parse_source_id(sid: str) -> tuple[str, int, int]:
    """(scene, seed, index) of a sim episode's `source_id`."""
    scene, seed, index = sid.rsplit("-", 2)
    return scene, int(seed), int(index)
