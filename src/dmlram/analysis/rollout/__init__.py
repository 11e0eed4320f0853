"""Closed-loop rollouts (the `rollout@D` stage): do the predicted actions drive the arm to success?

The offline metrics score each prediction against the recorded action; here a policy's actions
*are* the control inputs. Every held-out TEST episode of a sim dataset is replayed from its own
initial conditions (fetch's episode `index`: the same object, target and camera poses and
per-episode factors, `dmlram.sources.scene.Scene.run_policy`) for the dataset's `max_steps`, with
the actions chosen by each policy, and scored by the scene's own rule (the object held more than
5 cm above its start at some step) plus the object's final distance to the place target:

  scripted     the scene's own noisy scripted policy: the reference, which must reproduce the
               recorded success of every episode (checked and reported)
  headline     `HeadlinePolicy` (models/<D>/headline) on the rendered frame and measured state
  image_only   the headline's image head alone (frames t-2..t), de-standardised with norm.json
  state_only   the headline's state regressor alone (states t-2..t and their differences)
  mean_action  the train-split mean action of norm.json at every step: a baseline

The learned policies' continuous dimensions are played as predicted; the gripper value is
thresholded to the scene's convention, open (1) when the prediction is >= 0.5 and closed (0)
below, 0.5 being half-way between the two commands the models were trained on. Models see the
frame as fetch records it (JPEG at quality 95, decoded), like their training data. Physics,
models and episode seeds are deterministic, so the same params give the same file.

Cost: every (policy, episode) has its own PyBullet world and all learned policies' episodes are
stepped together (`dmlram.sources.lockstep.run_lockstep`, `Together`), so that each control step
makes one backbone call for every new frame; only the image policies' worlds render. On a
2-core CPU a call's fixed cost dominates (a batch of 14 VGG16 frames costs less than 7 one at a
time). The default (20 test episodes and 40 fresh conditions per scene, 40 steps, 128 px) takes
minutes per scene on 2 cores (docs/performance.md).

Parts: `conditions` (which initial conditions), `policies` (the learned and baseline policies,
stepped together), `closed_loop` (running and scoring them), `stats` (Wilson intervals,
McNemar's test), `figures`. Writes `metrics/rollouts/<D>.json` ({D: {policy: {...}}}) and `plots/<D>/rollouts.png` (success
with 95% Wilson intervals per policy, and a filmstrip of one headline rollout). A non-sim
dataset has no simulator to close the loop in: both files then say that rollouts are not
available, so that a pipeline over mixed datasets still runs.
"""
