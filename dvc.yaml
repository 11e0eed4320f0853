# The pipeline: one DVC matrix stage per step, each running one script in stages/.
# Code deps are the layers of src/dmlram/ the script imports (core, data, sources, features,
# models, evaluation, deploy, analysis/explain, analysis/rollout), transitively, imports inside
# functions included: tests/test_dvc_deps.py checks that they cover every module, and that each
# stage's `params:` cover the params its code reads. Editing a module re-runs the stages that use
# its layer; a stage whose outputs come out unchanged stops the re-run there. Every stage also
# writes a timing file (wall times, throughput; dmlram.core.timing), which is deliberately no
# output here (git ignores it): a re-run whose data come out byte-identical leaves dvc.lock as it was.
# Each command is the stage's script, run as it stands: `python stages/X.py ARGS`.
stages:
  fetch:
    matrix:
      dataset: ${datasets}
    cmd: python stages/fetch.py ${item.dataset}
    deps:
      - stages/fetch.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/sources
    params:
      - data.${item.dataset}
      - data.on_bad_episode
    outs:
      # persist: a killed fetch leaves its finished parts for its re-run to skip; any other run
      # re-makes every part (a run marker holds the params and the code; dmlram.sources.fetch)
      - data/raw/${item.dataset}:
          persist: true
      - plots/${item.dataset}/episodes.png:
          cache: false

  window:
    matrix:
      dataset: ${datasets}
    cmd: python stages/window.py ${item.dataset}
    deps:
      - stages/window.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - data/raw/${item.dataset}
    params:
      - seed
      - window
    outs:
      - data/windows/${item.dataset}

  featurize:
    matrix:
      dataset: ${datasets}
      backbone: ${image.compare}
    cmd: python stages/featurize.py ${item.dataset} ${item.backbone}
    deps:
      - stages/featurize.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/features
      - data/raw/${item.dataset}
    params:
      - seed
      - seeds                   # a random twin is embedded once per training replicate
      - image.weights
      - image.input_size
      - image.precision
      - image.device
      - image.compile
      - image.batch_size
      - image.feature_dtype
    outs:
      - data/features/${item.dataset}/${item.backbone}

  embed_language:
    # each distinct instruction embedded once by language.encoder and its random twin (nothing
    # loaded where the instructions tell nothing apart: a line says so)
    matrix:
      dataset: ${datasets}
    cmd: python stages/embed_language.py ${item.dataset}
    deps:
      - stages/embed_language.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/features
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/tasks.py      # a sim scene's instructions (instruction_vocabulary), no physics
      - data/raw/${item.dataset}
    params:
      - seed
      - language.encoder
      - data.${item.dataset}
    outs:
      - data/language/${item.dataset}

  train_image:
    # one process for every backbone of the dataset (a head's fit costs about what starting a
    # process that imports torch does); data/features/D holds every backbone's features
    matrix:
      dataset: ${datasets}
    cmd: python stages/train_image.py ${item.dataset}
    deps:
      - stages/train_image.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - data/windows/${item.dataset}
      - data/features/${item.dataset}
    params:
      - seed
      - seeds
      - image.compare
      - image.head
      - image.buffer_parts
    outs:
      - data/image/${item.dataset}
      - dvclive/${item.dataset}/image:
          cache: false

  train_end_to_end:
    # the end-to-end baseline from pixels (end_to_end.enabled: off by default, its cost is in
    # docs/performance.md); off, it writes only a line saying so
    matrix:
      dataset: ${datasets}
    cmd: python stages/train_end_to_end.py ${item.dataset}
    deps:
      - stages/train_end_to_end.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - src/dmlram/features/__init__.py
      - src/dmlram/features/text.py      # the language-conditioned twin's encoder (the policy loads it)
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      - data/language/${item.dataset}
    params:
      - seed
      - seeds
      - end_to_end
      - language.encoder
    outs:
      - data/end_to_end/${item.dataset}
      - dvclive/${item.dataset}/end_to_end:
          cache: false

  train_spatial:
    # the spatial variant: the frozen backbone's mid-level maps, keypoints, the state (sim and real)
    matrix:
      dataset: ${datasets}
    cmd: python stages/train_spatial.py ${item.dataset}
    deps:
      - stages/train_spatial.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/features
      - src/dmlram/models
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      - data/language/${item.dataset}
    params:
      - seed
      - seeds
      - spatial
      - image.weights
      - language.encoder
    outs:
      - data/spatial/${item.dataset}
      - dvclive/${item.dataset}/spatial:
          cache: false

  train_state:
    matrix:
      dataset: ${datasets}
      regressor: ${state.compare}
    cmd: python stages/train_state.py ${item.dataset} ${item.regressor}
    deps:
      - stages/train_state.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - data/windows/${item.dataset}
    params:
      - seed
      - seeds
      - state.${item.regressor}
    outs:
      - data/preds/${item.dataset}/state-${item.regressor}.parquet
      - data/models/${item.dataset}/state-${item.regressor}.skops

  train_privileged:
    # the privileged control: its head (privileged.regressor, else state.regressor) given the scene's task features (sim only)
    matrix:
      dataset: ${datasets}
    cmd: python stages/train_privileged.py ${item.dataset}
    deps:
      - stages/train_privileged.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      # the headline's regressor: checked by the headline stage first (a regressor outside
      # state.compare is its one line, before this stage would fail on it)
      - data/headline.json
    params:
      - seed
      - seeds
      - data.${item.dataset}
      - state
      - privileged
    outs:
      - data/privileged/${item.dataset}

  fuse:
    # one process for every pair (B, R) of the dataset (a pair's fit is cheaper than starting a
    # process that imports torch)
    matrix:
      dataset: ${datasets}
    cmd: python stages/fuse.py ${item.dataset}
    deps:
      - stages/fuse.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - data/windows/${item.dataset}
      - data/image/${item.dataset}
      - data/preds/${item.dataset}
    params:
      - seed
      - seeds
      - fusion
      - image.compare
      - state.compare
    outs:
      - data/fusion/${item.dataset}
      - dvclive/${item.dataset}/fusion:
          cache: false

  headline:
    # the headline pair checked against image.compare and state.compare (a one-line error naming
    # the list and how to add it): the stages that read the headline's files depend on its output,
    # so DVC runs this first, before it would look for files that no stage makes
    cmd: python stages/headline.py
    deps:
      - stages/headline.py
      - src/dmlram/__init__.py
      - src/dmlram/core
    params:
      - image.backbone
      - image.compare
      - state.regressor
      - state.compare
    outs:
      - data/headline.json

  fuse_strategies:
    # the headline pair's strategies only (the strategy table's), every replicate in one process
    matrix:
      dataset: ${datasets}
    cmd: python stages/fuse_strategies.py ${item.dataset}
    deps:
      - stages/fuse_strategies.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/models
      - data/windows/${item.dataset}
      - data/headline.json
      - data/features/${item.dataset}/${image.backbone}
      - data/image/${item.dataset}/image-${image.backbone}.parquet
      - data/preds/${item.dataset}/state-${state.regressor}.parquet
      - data/language/${item.dataset}
    params:
      - seed
      - seeds
      - fusion
      - image.backbone
      - state.regressor
      - image.buffer_parts
      - language.encoder
    outs:
      - data/strategies/${item.dataset}
      - dvclive/${item.dataset}/strategies:
          cache: false

  evaluate:
    cmd: python stages/evaluate.py
    deps:
      - stages/evaluate.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/evaluation
      - reference/paper_tables.json
      - data/raw
      - data/windows
      - data/image
      - data/preds
      - data/fusion
      - data/strategies
      - data/end_to_end
      - data/language
      - data/privileged
      - data/spatial
      # the closed loop's results, for tables.md's closed-loop table (rollout@D writes them)
      - metrics/rollouts
    params:
      - seed
      - seeds
      - datasets
      - fusion.compare
      - image.compare
      - image.backbone
      - state.compare
      - state.regressor
      - end_to_end.enabled
      - language.encoder
      - evaluate
    metrics:
      # the compact headline numbers: what `dvc exp show` and `dvc metrics diff` compare
      - metrics/summary.json:
          cache: false
    outs:
      # every model, every dimension: full detail, an ordinary output
      - metrics/metrics.json:
          cache: false
      - metrics/tables.md:
          cache: false

  export:
    matrix:
      dataset: ${datasets}
    cmd: python stages/export.py ${item.dataset}
    deps:
      - stages/export.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/deploy
      - data/windows/${item.dataset}
      # the headline pair's files only (params.yaml values are dvc.yaml variables)
      - data/headline.json
      - data/image/${item.dataset}/image-${image.backbone}.parquet
      - data/image/${item.dataset}/image-${image.backbone}.safetensors
      - data/models/${item.dataset}/state-${state.regressor}.skops
      - data/fusion/${item.dataset}/fusion-${image.backbone}+${state.regressor}.safetensors
    params:
      - image.backbone
      - state.regressor
    outs:
      - models/${item.dataset}/headline

  plot:
    matrix:
      dataset: ${datasets}
    cmd: python stages/plot.py ${item.dataset}
    deps:
      - stages/plot.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/evaluation
      - metrics/metrics.json
      - data/windows/${item.dataset}
      - data/headline.json
      - data/fusion/${item.dataset}/fusion-${image.backbone}+${state.regressor}.parquet
    params:
      - image.backbone
      - state.regressor
    plots:
      - plots/${item.dataset}/fig2_image_models.png:
          cache: false
      - plots/${item.dataset}/fig3_state_models.png:
          cache: false
      - plots/${item.dataset}/fig4_fusion_models.png:
          cache: false
      - plots/${item.dataset}/fig5_fusion_strategies.png:
          cache: false
      - plots/${item.dataset}/fig6_language.png:
          cache: false
      - plots/${item.dataset}/headline_pred_vs_actual.png:
          cache: false
      - plots/${item.dataset}/headline_pred_vs_actual.csv:
          cache: false
          template: scatter
          x: actual
          y: predicted

  dagger:
    # DAgger rounds of the privileged control: roll out, label the visited states with the
    # corrective expert, refit (sim only; dagger.rounds: 0 writes only why not)
    matrix:
      dataset: ${datasets}
    cmd: python stages/dagger.py ${item.dataset}
    deps:
      - stages/dagger.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/scene.py
      - src/dmlram/sources/robots.py
      - src/dmlram/sources/expert.py
      - src/dmlram/sources/lockstep.py
      - src/dmlram/sources/tasks.py
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/deploy
      - src/dmlram/analysis/__init__.py
      - src/dmlram/analysis/rollout
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      - models/${item.dataset}/headline/norm.json
      - models/${item.dataset}/headline/state_model.skops
      - data/privileged/${item.dataset}
    params:
      - seed
      - data.${item.dataset}
      - state
      - privileged
      - dagger
    outs:
      - data/dagger/${item.dataset}

  dagger_spatial:
    # DAgger rounds of the spatial variant (its language twin where the instructions vary): roll
    # out, record the visited frames' maps, label with the corrective expert, refit (sim only)
    matrix:
      dataset: ${datasets}
    cmd: python stages/dagger_spatial.py ${item.dataset}
    deps:
      - stages/dagger_spatial.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/scene.py
      - src/dmlram/sources/robots.py
      - src/dmlram/sources/expert.py
      - src/dmlram/sources/lockstep.py
      - src/dmlram/sources/tasks.py
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/deploy
      - src/dmlram/analysis/__init__.py
      - src/dmlram/analysis/rollout
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      - data/language/${item.dataset}
      - data/spatial/${item.dataset}
    params:
      - seed
      - data.${item.dataset}
      - spatial
      - dagger
    outs:
      - data/dagger_spatial/${item.dataset}

  perceive:
    # perceive, then act: a FiLM head on the frozen spatial.backbone maps of rendered layouts' first
    # frames, taught with the simulator's labels where the named object and the target are (sim
    # only; perception.layouts: 0 writes only why not)
    matrix:
      dataset: ${datasets}
    cmd: python stages/perceive.py ${item.dataset}
    deps:
      - stages/perceive.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/scene.py
      - src/dmlram/sources/robots.py
      - src/dmlram/sources/expert.py
      - src/dmlram/sources/lockstep.py
      - src/dmlram/sources/tasks.py
      - src/dmlram/sources/layouts.py
      - data/language/${item.dataset}
    params:
      - seed
      - data.${item.dataset}
      - perception
      - spatial.backbone
      - image.weights
      - language.encoder
    outs:
      - data/perception/${item.dataset}

  rollout_baselines:
    # the policies that do not read the headline's image backbone (scripted, mean action, the state
    # model alone, the privileged control, perceive then act on spatial.backbone's maps): a headline
    # backbone change leaves their inputs byte-identical, so DVC skips them
    matrix:
      dataset: ${datasets}
    cmd: python stages/rollout_baselines.py ${item.dataset}
    deps:
      - stages/rollout_baselines.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/scene.py
      - src/dmlram/sources/robots.py
      - src/dmlram/sources/expert.py
      - src/dmlram/sources/lockstep.py
      - src/dmlram/sources/tasks.py
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/deploy
      - src/dmlram/analysis/__init__.py
      - src/dmlram/analysis/rollout
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      # the two files of the exported policy folder these policies read
      - models/${item.dataset}/headline/norm.json
      - models/${item.dataset}/headline/state_model.skops
      - data/privileged/${item.dataset}
      - data/dagger/${item.dataset}
      # perceive, then act (and the instructions' embeddings its head reads)
      - data/perception/${item.dataset}
      - data/language/${item.dataset}
    params:
      - data.${item.dataset}
      - rollout
    outs:
      # per-episode results on the test episodes' starts and the fresh conditions
      - data/rollouts/${item.dataset}/baselines.json

  rollout:
    # the headline and its image model alone, on the same initial conditions, paired with the
    # baselines' results (McNemar), and the figure
    matrix:
      dataset: ${datasets}
    cmd: python stages/rollout.py ${item.dataset}
    deps:
      - stages/rollout.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/sources/__init__.py
      - src/dmlram/sources/scene.py
      - src/dmlram/sources/robots.py
      - src/dmlram/sources/expert.py
      - src/dmlram/sources/lockstep.py
      - src/dmlram/sources/tasks.py
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/deploy
      - src/dmlram/analysis/__init__.py
      - src/dmlram/analysis/rollout
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      - data/rollouts/${item.dataset}/baselines.json
      - models/${item.dataset}/headline
      - data/end_to_end/${item.dataset}
      # the headline with language: the late-language fusion and whether it was fitted
      - data/strategies/${item.dataset}
      - data/language/${item.dataset}
      # the spatial variant (and its language twin)
      - data/spatial/${item.dataset}
      # and after its DAgger rounds
      - data/dagger_spatial/${item.dataset}
    params:
      - data.${item.dataset}
      - rollout
      - end_to_end.enabled
      - fusion.compare
      - image.backbone
    outs:
      # closed-loop success of the headline and baseline policies from the test episodes' starts
      - metrics/rollouts/${item.dataset}.json:
          cache: false
    plots:
      - plots/${item.dataset}/rollouts.png:
          cache: false

  explain:
    matrix:
      dataset: ${datasets}
    cmd: python stages/explain.py ${item.dataset}
    deps:
      - stages/explain.py
      - src/dmlram/__init__.py
      - src/dmlram/core
      - src/dmlram/data
      - src/dmlram/features
      - src/dmlram/models
      - src/dmlram/deploy
      - src/dmlram/analysis/__init__.py
      - src/dmlram/analysis/explain
      - data/raw/${item.dataset}
      - data/windows/${item.dataset}
      # the headline pair's files only (params.yaml values are dvc.yaml variables)
      - data/headline.json
      - data/image/${item.dataset}/image-${image.backbone}.parquet
      - data/preds/${item.dataset}/state-${state.regressor}.parquet
      - data/fusion/${item.dataset}/fusion-${image.backbone}+${state.regressor}.parquet
      - models/${item.dataset}/headline
    params:
      - seed
      - image.backbone
      - state.regressor
    outs:
      # per-modality occlusion, state-group importance, saliency summary (an ordinary output)
      - metrics/explain/${item.dataset}.json:
          cache: false
    plots:
      - plots/${item.dataset}/explain_modalities.png:
          cache: false
      - plots/${item.dataset}/explain_state.png:
          cache: false
      - plots/${item.dataset}/explain_saliency.png:
          cache: false

plots:
  # one chart per trained model: train and val loss per epoch (dvclive custom plots)
  - dvclive:
      x: epoch
      y: [train_loss, val_loss]
      template: linear
