# Every key is validated by src/dmlram/core/params.py at the start of each stage.
seed: 0
# Every trained model (image heads, state regressors, fusions, strategies) is trained this many
# times with different seeds; tables give the mean over them and intervals that resample test
# episodes and seeds together (a two-level bootstrap). Replicate 0 is the model exported.
seeds: 3

# Datasets the pipeline runs on; each must have an entry under `data`.
datasets: [sim_kuka, sim_bridge]

data:
  on_bad_episode: drop          # drop | fail: what fetch does with an episode that breaks the contract
  sim_kuka:                     # PyBullet KUKA iiwa picking a block out of a tray (like OXE kuka)
    source: sim
    scene: kuka
    episodes: 60                # with window.test_fraction 0.34: 20 held-out test episodes
    max_steps: 40
    image_size: 128
    action_noise: 0.1
    seed: 0
    camera: fixed               # the scene's one camera
  sim_bridge:                   # PyBullet Franka Panda tabletop pick-and-place (like BridgeData)
    source: sim
    scene: bridge
    episodes: 60                # with window.test_fraction 0.34: 20 held-out test episodes
    max_steps: 40
    image_size: 128
    action_noise: 0.1
    seed: 0
    camera: moving              # moving (BridgeData's many viewpoints) | close: nearer, higher, less varied | wrist: on the hand (src/dmlram/core/cameras.py)
  bridge:                       # Open X-Embodiment bridge 0.1.0 (not run by default)
    source: rlds
    path: gs://gresearch/robotics/bridge/0.1.0
    layout: oxe_bridge
    splits: [train, test]
    max_episodes: 200
    camera: image
    image_size: 224
    resize: pad
  kuka:                         # Open X-Embodiment kuka 0.1.0 (not run by default)
    source: rlds
    path: gs://gresearch/robotics/kuka/0.1.0
    layout: oxe_kuka
    splits: [train]
    max_episodes: 200
    camera: image
    image_size: 224
    resize: pad
  bridge_debug:                 # the real 25-episode Bridge slice in tests/data (tests/data/README.md)
    source: rlds
    path: tests/data/bridge_debug/bridge_dataset/1.0.0
    layout: bridge_dataset
    splits: [train]
    max_episodes: 25
    camera: image_0
    image_size: 64
    resize: pad

window:
  state_history: 3              # states t-2..t fed to the state models
  val_fraction: 0.15            # 9 of the sims' 60 episodes: what early stopping watches
  test_fraction: 0.34           # 20 of the sims' 60: enough held-out episodes for intervals that mean something
                                # (a dataset with its own test split keeps that instead; bridge_debug: 8 of 25)
  folds: 4                      # K-fold by episode on train, for out-of-fold predictions

image:
  # backbones featurized and trained (Tables II and V): the paper's vgg16, resnet (ResNet-50) and
  # vit (ViT-B/16), efficientnet_lite2 (EfficientNet-Lite2, ImageNet weights bundled in its wheel:
  # pre-trained offline, the headline) and <arch>_random, the pretraining ablation: the same
  # architecture with seeded random weights ("Does pre-training help?"). efficientnet (Lite0) is
  # one entry away.
  compare: [vgg16, resnet, vit, efficientnet_lite2, efficientnet_lite2_random]
  backbone: efficientnet_lite2  # the headline pair's backbone (must be in compare): pre-trained offline
  # stated per architecture, never guessed from what the machine has: no stage downloads. The
  # paper's three are random here because their ImageNet files are not in a wheel; after
  # `python -m dmlram.features.weights fetch vit` (once, online), `-S image.weights.vit=imagenet`
  weights:                      # imagenet | random | path/to/state_dict.pth
    vgg16: random
    resnet: random
    vit: random
    efficientnet: imagenet
    efficientnet_lite2: imagenet
  precision: auto               # auto | fp32 | bf16 (auto: bf16 where the hardware has it)
  device: auto                  # auto | cpu | cuda
  compile: auto                 # auto | always | never: torch.compile (auto: where it was measured to pay, for runs big enough to repay its compile time)
  input_size:                   # backbone input (crop) size per architecture; null = the weights' native 224
    vgg16: 64                   # 64 keeps the default run in minutes on a 2-core CPU without AMX
    resnet: 64
    vit: 64
    efficientnet: 96            # the smallest size at which ImageNet photos are still classified right
    efficientnet_lite2: 96      # likewise (at 64 its espresso is a cup; tests/test_imagenet_weights.py)
  batch_size: 32
  feature_dtype: float32        # float32 | float16: how features are stored (float16 halves disk and memory; full datasets)
  # the models that train on features (image head, early and hybrid fusion) read them part by part:
  # each epoch visits the parts in a random order, this many at a time, shuffling their rows
  # together (it holds at most twice this many parts in memory). With at most this many parts
  # (the default run has 5) an epoch is one global shuffle.
  buffer_parts: 16
  head:
    hidden: 128
    dropout: 0.1
    lr: 0.002
    weight_decay: 0.0001
    epochs: 200
    patience: 15
    batch_size: 512

state:
  compare: [rf, sgd]            # regressors trained (Tables III and VI)
  regressor: rf                 # the headline pair's regressor (must be in compare)
  rf:
    n_estimators: 100
    max_depth: 12
    min_samples_leaf: 2
    max_features: 0.5
    max_samples: 0.5            # each tree's bootstrap draws half the rows: ~1.6x faster fits (2 cores), the metrics within their intervals
    max_rows: 200000            # fit on a seeded subsample of at most this many train rows (null: all); bounds memory at full-dataset scale
  sgd:
    alpha: 0.0001
    max_iter: 1000
    tol: 0.0001
    eta0: 0.01
    buffer_parts: 16            # streamed: window parts an epoch shuffles together (<= this many parts: one global shuffle)

fusion:
  # late = the paper's; stack_state: the late CNN without the image input (the stacking control);
  # late_language / early_language: late and early with the instruction as a third input (each
  # also with the text encoder's random twin); see src/dmlram/models/fusion.py
  compare: [late, early, hybrid, stack_state, late_language, early_language]
  hidden: 64                    # early fusion's layer width
  dropout: 0.1
  projection: 8                 # hybrid and late_language: width of the embedding, state and instruction projections
  channels: 16
  kernel_size: 3
  lr: 0.003
  weight_decay: 0.0001
  epochs: 200
  patience: 10
  batch_size: 512

language:                       # the instruction as a third modality (the paper's next step)
  encoder: minilm               # frozen sentence encoder (src/dmlram/features/text.py); minilm_random, its random twin, is embedded beside it

end_to_end:                     # the end-to-end baseline: a CNN over the 3 frames + an MLP over the state window, from pixels
  enabled: false                # off by default: +~3 min of a 2-core CPU (docs/performance.md); `-S end_to_end.enabled=true`
  image_size: 32                # frames resized to this (the sims' are 128 px)
  channels: [16, 32, 32]        # conv widths: a 5x5 stride-2 layer, then 3x3 ones, then a spatial softmax
  hidden: 64
  dropout: 0.1
  shift: 2                      # random-shift augmentation (pixels) while training
  lr: 0.001
  weight_decay: 0.0001
  epochs: 100
  patience: 10
  batch_size: 64

spatial:                        # the spatial variant of the image model (models/spatial.py): where in the frame things are
  backbone: efficientnet_lite2  # whose frozen mid-level maps: the headline's (any of the registry's, e.g. resnet; weights: image.weights)
  keypoints: 32                 # the 1x1 convolution's channels, each read by the spatial softmax as an x, y
  shift: 1                      # random-shift augmentation of the maps while training, in cells (1 cell: 8 px of the 128 px frame)
  hidden: 64
  dropout: 0.1
  lr: 0.001
  weight_decay: 0.0001
  epochs: 200
  patience: 15
  batch_size: 128

perception:                     # perceive, then act (models/perception.py, perceive@D): where the named object and the target are,
                                # from an episode's first frame and instruction; the privileged control acts on that estimate
  layouts: 1000                 # rendered initial layouts it is taught on (sim labels), each with each object named on bridge; 0: off
  camera:                       # per scene, the camera it reads (the same worlds whichever camera); a scene left out: the dataset's
    bridge: wrist               # on the hand: each object covers many pixels (bench/results/perceive-then-act-amd-epyc.json)
  keypoints: 32                 # the 1x1 convolution's channels, each read by the spatial softmax as an x, y
  width: 32                     # the two 3x3 convolutions' channels (the second FiLM-ed by the instruction); 64: ~2x the fit, 0.95 vs 1.01 cm
  lr: 0.001
  weight_decay: 0.0001
  epochs: 100                   # a cap early stopping (on the val layouts) stays under: at 30 the cap stopped both scenes' fits
  patience: 8
  batch_size: 128

privileged:                     # the privileged control (train_privileged@D, dagger@D): given the scene's true start poses; perceive, then act drives it
  regressor:                    # per scene, its head; a scene left out: state.regressor's (the headline's forest)
    bridge: mlp                 # chosen on validation conditions: 35 of 40 against the forest's 21 (bench/results/privileged-head-validation-amd-epyc.json)
  mlp:                          # scikit-learn's MLPRegressor on standardised inputs, early stopping on a tenth of its rows
    hidden: [256, 256]
    alpha: 0.0001
    lr: 0.001
    max_iter: 500
    patience: 10

evaluate:
  bootstrap: 1000               # two-level resamples (test episodes, then seeds) for the 95% intervals

rollout:                        # closed-loop rollouts of sim datasets (the rollout stage)
  fresh_conditions: 40          # besides the test episodes' own: initial conditions no episode used, the same for every policy (the stated design's 80% power needs 36)

dagger:                         # DAgger on the privileged control (dagger@D) and the spatial variant (dagger_spatial@D)
  rounds: 3                     # roll out, label with the corrective expert, refit on all; 0: off
  conditions: 30                # initial conditions per round, none of them a test or fresh one
  beta: 0.5                     # round r plays the expert's action at each step with probability beta^(r-1)
  spatial: false                # the spatial variant's rounds too (dagger_spatial@D): ~7 min a scene on 2 cores, and on the
                                # default they moved nothing (bench/results/dagger-curve-spatial-amd-epyc.json)
