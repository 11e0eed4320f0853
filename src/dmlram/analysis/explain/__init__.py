"""Explanations of the headline pair (the `explain@D` stage): what its prediction relies on.

Three views, all on the test episodes, in standardised action units (train statistics):

1. Modalities (`modality_occlusion`). The headline fusion CNN's test MSE per action dimension
   with its image input, its state input, or both replaced by their *training mean* (occlusion):
   the mean over the train rows of that channel's out-of-fold predictions, i.e. the average of
   the very inputs the CNN was fitted on. With both replaced every row gets the prediction for the
   mean inputs, so that column is a constant predictor; the gap between "image occluded" and
   "intact" is what the image model adds given the state model, and vice versa.

2. State groups (`group_permutation_importance`). Permutation importance of the headline state
   model over named groups of state dimensions (`state_groups`: joint positions, velocities,
   efforts, end-effector pose, gripper; unrecognised names become one group each). A group's
   columns are permuted *together*: every lag of its dimensions in the state window and their
   step-to-step differences (`group_columns`, the layout of `windows.state_features`), with
   one row permutation shared by all of them. `sklearn.inspection.permutation_importance`
   permutes one column at a time and has no notion of groups, so its protocol is reproduced here
   by hand: a `RandomState(seed)` draws one seed, each group starts from that seed and reshuffles
   the same index vector `n_repeats` times, the score is the (uniformly averaged) MSE and the
   importance is the increase over the intact MSE, reported as mean and std over repeats. With
   one-column groups the numbers equal scikit-learn's exactly (a test checks it). The same
   permuted rows are also passed through the fusion CNN (image input intact), which says how much
   the headline as a whole relies on each group.

3. Image saliency (`saliency_maps`). Integrated gradients (Captum) of the headline image model,
   i.e. the frozen backbone followed by the trained `ImageHead`, with respect to the pixels of
   frame t (frames t-2 and t-1 held fixed at their embeddings), in fp32, from a blurred (or
   black) copy of the frame as baseline. Preprocessing is the embedder's own, re-done on a float
   tensor so that gradients flow (resize, centre crop, normalise: `preprocess_float`; it differs
   from the uint8 path used at featurize time by that path's rounding, and from the features by
   their precision where featurize ran in bf16: the output records how far the float path's
   prediction is from the embedder's own, `max_abs_diff_vs_embedder_path`). The frames drawn
   (`choose_frames`) come from distinct test episodes, seeded. The attributed scalar is, by
   default, the prediction's component along its own direction (`<f(x), f(frame)>/|f(frame)|`):
   which pixels push the predicted action away from what the baseline frame gives, in the
   direction predicted; an integer `target` attributes one action dimension instead. A map is
   the attribution summed over colour channels, with the frame's height and width.

Parts: `occlusion` (1), `importance` (2), `saliency` (3), `figures` (the three plots) and
`headline` (`explain_headline`: all of it for one exported headline, inputs and outputs given
as paths). Outputs: `metrics/explain/<D>.json` and `plots/<D>/explain_*.png`
(`dmlram.core.layout.explain_path`, `explain_plot_paths`).
"""

