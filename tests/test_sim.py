import hashlib
from types import SimpleNamespace

import numpy as np

from dmlram.data.contract import decode_image
from dmlram.sources.sim import iter_sim_episodes


def cfg(scene, episodes, **kw):
    base = dict(scene=scene, episodes=episodes, max_steps=45, image_size=32, action_noise=0.1, seed=3, camera=None)
    return SimpleNamespace(**{**base, **kw})


def digest(episodes) -> str:
    h = hashlib.sha256()
    for ep in episodes:
        for img in ep.images:
            h.update(img)
        h.update(ep.state.tobytes())
        h.update(ep.action.tobytes())
    return h.hexdigest()


def test_same_seed_same_bytes():
    # (in other processes too: tests/test_scale.py compares fetch's worker-made parts with one process)
    one = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8)))
    again = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8)))
    other_seed = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8, seed=4)))
    assert one == again
    assert one != other_seed
    # an episode's bytes depend on its index only, not on where a run starts (a part's first episode)
    assert digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8), start=1)) == digest(
        iter_sim_episodes(cfg("bridge", 3, max_steps=8), start=1, stop=2))


def test_episode_shapes_and_action_convention():
    ep = next(iter_sim_episodes(cfg("kuka", 1, max_steps=6)))
    assert len(ep.images) == len(ep.state) == len(ep.action) == 6
    assert ep.state.shape[1] == 28 and ep.action.shape[1] == 7
    assert decode_image(ep.images[0]).shape == (32, 32, 3)
    assert set(np.unique(ep.action[:, 6])) <= {0.0, 1.0}  # gripper command
    assert np.abs(ep.action[:, :3]).max() < 0.1  # small end-effector deltas, metres


def test_scripted_policy_really_grasps_and_lifts():
    # Real friction grasps (no constraint): stated floors, measured 100% (bridge) and 70-90% (kuka)
    # over 40 episodes at seed 0.
    for scene, floor in (("bridge", 0.8), ("kuka", 0.5)):
        eps = list(iter_sim_episodes(cfg(scene, 6)))
        rate = np.mean([ep.info["success"] for ep in eps])
        assert rate >= floor, f"{scene}: grasp success {rate:.2f} below {floor}"
        lifted = [ep.info["lift_m"] for ep in eps if ep.info["success"]]
        assert min(lifted) > 0.05


def gripper_axis(state) -> np.ndarray:
    """World direction of the gripper's z axis (down when top-down) from the state's ee roll/pitch/yaw."""
    r, p, y = state[:, 24], state[:, 25], state[:, 26]
    return np.stack([np.cos(y) * np.sin(p) * np.cos(r) + np.sin(y) * np.sin(r),
                     np.sin(y) * np.sin(p) * np.cos(r) - np.cos(y) * np.sin(r),
                     np.cos(p) * np.cos(r)], axis=1)


def test_scripted_policy_tilts_the_wrist_and_grasps_level():
    for scene in ("kuka", "bridge"):
        eps = list(iter_sim_episodes(cfg(scene, 3)))
        action = np.concatenate([ep.action for ep in eps])
        std = action.std(axis=0)
        assert (std > 1e-4).all(), f"{scene}: an action dimension is constant: {std}"
        assert std[3:5].min() > 0.01, f"{scene}: droll/dpitch std {std[3:5]}"
        # the state sees it (the kuka arm is still settling from home over the first steps);
        # ee_roll sits near +-pi when top-down, so look at its sine
        state = np.concatenate([ep.state[2:] for ep in eps])
        assert np.sin(state[:, 24]).std() > 0.01 and state[:, 25].std() > 0.01, scene
        tilt = np.arccos(np.clip(-gripper_axis(state)[:, 2], -1, 1))
        assert tilt.max() > 0.08, f"{scene}: the wrist never leans ({tilt.max():.3f} rad)"
        for ep in eps:  # level (top-down) when the fingers close
            close = int(np.argmax(ep.action[:, 6] == 0))
            at_close = np.arccos(np.clip(-gripper_axis(ep.state[close:close + 1])[0, 2], -1, 1))
            assert at_close < 0.04, f"{scene}: gripper {at_close:.3f} rad off top-down at the grasp"

        # without noise the tilt is still there, and leans toward where the arm is going
        eps = list(iter_sim_episodes(cfg(scene, 2, action_noise=0.0)))
        action = np.concatenate([ep.action for ep in eps])
        assert action[:, 3:5].std(axis=0).min() > 0.01, f"{scene}: no deterministic tilt"
        cos = []
        for ep in eps:
            lean, move = gripper_axis(ep.state)[2:, :2], ep.action[2:, :2]
            sel = (np.linalg.norm(lean, axis=1) > 0.05) & (np.linalg.norm(move, axis=1) > 0.01)
            cos += list((lean[sel] * move[sel]).sum(1) / np.linalg.norm(lean[sel], axis=1)
                        / np.linalg.norm(move[sel], axis=1))
        assert len(cos) >= 3 and np.mean(cos) > 0.8, f"{scene}: lean vs motion cosines {np.round(cos, 2)}"


def test_the_panda_is_drawn_with_its_collision_meshes_and_a_wrong_copy_is_rewritten(tmp_path, monkeypatch):
    """sim_bridge's Panda URDF points its visuals at the collision meshes (~20x fewer triangles);
    a file at its path that is not exactly that (half-written, planted, older) is replaced."""
    import tempfile

    from dmlram.sources.robots import panda_urdf

    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))  # not the other tests' copy
    path = panda_urdf()
    text = open(path).read()
    assert "meshes/visual/" not in text and text.count("meshes/collision/") >= 10 and path.startswith(str(tmp_path))
    with open(path, "w") as f:
        f.write("<robot/>")
    assert panda_urdf() == path and open(path).read() == text


def test_the_bridge_scene_names_one_of_two_objects_and_the_script_takes_that_one():
    """Two objects of other colours and shapes; the instruction names the one the scripted
    policy lifts (the other stays on the table); the kuka scene has one instruction."""
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import COLOURS, SHAPES, episode_rng, instruction_vocabulary

    scene = Scene("bridge", 32, 45, 0.1)
    try:
        said = []
        for index in range(4):
            ep = scene.run_episode(episode_rng(3, index))
            said.append(ep.instruction)
            c = scene.client
            named_z = c.getBasePositionAndOrientation(scene.obj)[0][2]
            other_z = c.getBasePositionAndOrientation(scene.distractor)[0][2]
            colours = [w for w in COLOURS if w in ep.instruction.split()]
            shapes = [s for s, words in SHAPES.items() if any(w in ep.instruction.split() for w in words)]
            assert len(colours) == 1 and len(shapes) == 1, ep.instruction
            assert ep.info["success"] and abs(other_z - scene.surface_z - 0.025 * scene.obj_size) < 0.01, index
            assert named_z != other_z
            rgba = [tuple(np.round(v[7][:3], 2)) for v in (c.getVisualShapeData(scene.obj)[0], c.getVisualShapeData(scene.distractor)[0])]
            named_colour = np.array(COLOURS[colours[0]])
            assert np.abs(np.array(rgba[0]) - named_colour).max() <= 0.081  # the named object wears the named colour
            assert np.abs(np.array(rgba[1]) - named_colour).max() > 0.081
        assert len(set(said)) > 1 and set(said) <= set(instruction_vocabulary("bridge"))  # all embedded ahead
    finally:
        scene.close()
    kuka = next(iter_sim_episodes(cfg("kuka", 1, max_steps=4)))
    assert [kuka.instruction] == instruction_vocabulary("kuka") == ["pick up the block and drop it in the tray"]
    assert len(instruction_vocabulary("bridge")) == 6 * 4 * 4  # templates x colours x shape words


def test_the_close_camera_shows_the_same_layouts_nearer_and_the_expert_still_succeeds():
    """data.<D>.camera=close draws the camera's pose over other ranges after the same draws: each
    episode's objects and target stand where the moving camera's do, each object covers more
    pixels (pybullet's segmentation of the frame), the pose still varies per episode, and the
    scripted expert still lifts the named object."""
    import pybullet as pb

    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    def pixels(scene):
        seg = np.reshape(scene.client.getCameraImage(64, 64, scene.view, scene.proj, renderer=pb.ER_TINY_RENDERER)[4], (64, 64))
        return [int((seg == b).sum()) for b in scene.objects]

    moving, close = Scene("bridge", 32, 45, 0.1, "moving"), Scene("bridge", 32, 45, 0.1, "close")
    try:
        seen = {"moving": [], "close": []}
        poses = []
        for index in range(4):
            for name, scene in (("moving", moving), ("close", close)):
                scene.start_episode(episode_rng(0, index))
                seen[name].append(pixels(scene))
            assert np.allclose([close._obj_pos(b) for b in close.objects], [moving._obj_pos(b) for b in moving.objects], atol=1e-4)
            assert np.allclose(close.target_xy, moving.target_xy)
            poses.append(close.camera["distance"])
            assert close.run_episode(episode_rng(0, index)).info["success"], index
        assert np.mean(seen["close"]) > 1.5 * np.mean(seen["moving"]), seen
        assert min(min(p) for p in seen["close"]) > 0  # both objects in view
        assert len(set(poses)) == 4
    finally:
        moving.close()
        close.close()


def test_the_wrist_camera_rides_on_the_hand_and_changes_nothing_else():
    """data.<D>.camera=wrist makes the moving camera's draws: an episode's layout, states and the
    scripted policy's actions are the moving camera's, bit for bit, and the expert still lifts
    the named object. Its frames show both objects larger and follow the hand: after the arm has
    moved, an object stands elsewhere in the wrist's frame and where it stood in the moving one's."""
    import pybullet as pb

    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    def segmented(scene):
        """Each object's pixel count and centroid in the scene's camera now (pybullet's segmentation)."""
        seg = np.reshape(scene.client.getCameraImage(64, 64, *scene.view_proj(), renderer=pb.ER_TINY_RENDERER)[4], (64, 64))
        assert all((seg == b).any() for b in scene.objects), "an object is out of the frame"
        return [int((seg == b).sum()) for b in scene.objects], [np.argwhere(seg == b).mean(axis=0) for b in scene.objects]

    moving, wrist = Scene("bridge", 32, 45, 0.1, "moving"), Scene("bridge", 32, 45, 0.1, "wrist")
    try:
        for index in range(3):
            a, b = moving.run_episode(episode_rng(0, index)), wrist.run_episode(episode_rng(0, index))
            assert np.array_equal(a.action, b.action) and np.array_equal(a.state, b.state)
            assert a.info["task"] == b.info["task"] and a.instruction == b.instruction
            assert b.info["success"], index
            assert not np.array_equal(a.images[0], b.images[0])
        seen = []
        for scene in (moving, wrist):
            scene.start_episode(episode_rng(0, 0))
            pixels, before = segmented(scene)
            seen.append(pixels)
            for _ in range(4):
                scene.apply_action(np.array([0.02, 0.02, 0, 0, 0, 0, 1.0]))
            moved = max(float(np.linalg.norm(p - q)) for p, q in zip(before, segmented(scene)[1]))
            assert (moved > 3) if scene is wrist else (moved < 0.5), (scene.camera_range, moved)
        assert min(seen[1]) > 2 * max(seen[0]), seen
    finally:
        moving.close()
        wrist.close()


def test_the_named_object_is_drawn_from_the_same_spots_as_the_other():
    """Both objects' spots come from one distribution and a coin names one: over many layouts the
    named object is nearer the gripper about half the time (before, the named one's narrower box
    put it nearer in ~70%), and its spot is no nearer the table's centre."""
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    scene = Scene("bridge", 32, 5, 0.1)
    try:
        nearer, centre = [], []
        for index in range(60):
            scene.start_episode(episode_rng(0, index))
            nearer.append(scene.nearer_object() == scene.obj)
            named, other = (np.linalg.norm(scene._obj_pos(b)[:2] - [0.5, 0.0]) for b in (scene.obj, scene.distractor))
            centre.append(named < other)
    finally:
        scene.close()
    assert 0.3 < np.mean(nearer) < 0.7 and 0.3 < np.mean(centre) < 0.7, (np.mean(nearer), np.mean(centre))


def test_a_first_spot_in_the_middle_of_its_half_still_finds_a_second():
    """Seed 42142 draws a first spot that leaves few valid second spots: 100 tries found none
    (a fetch of many episodes would stop there). The two spots follow the layout's rules, and the
    first spot is still the generator's first draw (the committed raw parts' md5s check that every
    recorded layout is unchanged)."""
    from dmlram.sources.tasks import MIN_APART_M, OBJECT_BOX, two_spots

    first, other = two_spots(np.random.default_rng(42142))
    assert np.linalg.norm(other - first) >= MIN_APART_M and np.sign(other[1]) == np.sign(first[1])
    for spot in (first, other):
        assert np.all(spot - [0.5, 0.0] >= OBJECT_BOX[0]) and np.all(spot - [0.5, 0.0] <= OBJECT_BOX[1])
    rng = np.random.default_rng(0)
    expected = np.array([0.5, 0.0]) + rng.uniform(*OBJECT_BOX)
    assert np.array_equal(two_spots(np.random.default_rng(0))[0], expected)


def test_the_instruction_swap_is_the_same_world_with_the_other_object_named():
    """swap=True: every body where it was, the instruction naming the other object, and the
    scripted policy lifting that one; the task features follow the named object."""
    from dmlram.sources.lockstep import run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    scenes = [Scene("bridge", 32, 45, 0.1) for _ in range(2)]
    try:
        for index in range(3):
            worlds = []
            for scene, swap in zip(scenes, (False, True)):
                scene.start_episode(episode_rng(3, index), swap=swap)
                worlds.append({b: tuple(np.round(scene._obj_pos(b), 6)) for b in scene.objects})
            plain, swapped = scenes
            assert worlds[0] == worlds[1] and plain.obj == swapped.distractor and plain.distractor == swapped.obj
            assert plain.instruction != swapped.instruction
            assert np.allclose(swapped.task_features()[:3], plain._obj_pos(plain.distractor))
            assert np.allclose(plain.task_features()[5:], swapped.task_features()[5:])  # the same place target
        rollouts = run_lockstep(scenes, [episode_rng(3, 0), episode_rng(3, 0)], None, images=False, swaps=[False, True])
        assert [r.outcome for r in rollouts] == ["named", "named"]
        assert all(r.closest_m[0] < 0.02 < r.closest_m[1] for r in rollouts)  # the fingers went to the named one only
    finally:
        for scene in scenes:
            scene.close()


def test_the_nearer_object_expert_takes_the_nearer_whatever_is_named():
    """take="nearer": the scripted policy lifts the object nearer the fingertips; its outcome is
    "named" exactly where that one is the named one, "other" elsewhere."""
    from dmlram.sources.lockstep import run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    scenes = [Scene("bridge", 32, 45, 0.1) for _ in range(4)]
    try:
        expected = []
        for index, scene in enumerate(scenes):
            scene.start_episode(episode_rng(3, index))
            expected.append("named" if scene.nearer_object() == scene.obj else "other")
        rollouts = run_lockstep(scenes, [episode_rng(3, k) for k in range(4)], None, images=False, take="nearer")
    finally:
        for scene in scenes:
            scene.close()
    assert [r.outcome for r in rollouts] == expected and set(expected) == {"named", "other"}


def test_fetch_records_each_episodes_task_features_as_the_closed_loop_sees_them():
    """meta.json's episode_info `task` is what Scene.task_features gives at the episode's start:
    the privileged control learns on what it is given in the closed loop."""
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    ep = next(iter_sim_episodes(cfg("bridge", 1, max_steps=4)))
    scene = Scene("bridge", 32, 4, 0.1)
    try:
        scene.start_episode(episode_rng(3, 0))  # cfg's seed, episode 0
        assert np.allclose(ep.info["task"], scene.task_features(), atol=1e-6)
    finally:
        scene.close()
