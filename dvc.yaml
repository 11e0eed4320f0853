stages:
  fetch:
    matrix:
      dataset: ${datasets}
    cmd: python stages/fetch.py ${item.dataset}
    deps:
      - stages/fetch.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/contract.py
      - src/dmlram/sources
      - src/dmlram/plots.py
    params:
      - data.${item.dataset}
      - data.on_bad_episode
    outs:
      - data/raw/${item.dataset}
      - plots/${item.dataset}/episodes.png:
          cache: false

  window:
    matrix:
      dataset: ${datasets}
    cmd: python stages/window.py ${item.dataset}
    deps:
      - stages/window.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/contract.py
      - src/dmlram/windows.py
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
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/contract.py
      - src/dmlram/backbones.py
      - src/dmlram/features.py
      - data/raw/${item.dataset}
    params:
      - seed
      - image.weights
      - image.input_size
      - image.precision
      - image.device
      - image.batch_size
    outs:
      - data/features/${item.dataset}/${item.backbone}.parquet

  train_image:
    matrix:
      dataset: ${datasets}
      backbone: ${image.compare}
    cmd: python stages/train_image.py ${item.dataset} ${item.backbone}
    deps:
      - stages/train_image.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/windows.py
      - src/dmlram/features.py
      - src/dmlram/crossfit.py
      - src/dmlram/training.py
      - src/dmlram/image_model.py
      - data/windows/${item.dataset}
      - data/features/${item.dataset}/${item.backbone}.parquet
    params:
      - seed
      - image.head
    outs:
      - data/preds/${item.dataset}/image-${item.backbone}.parquet
      - data/models/${item.dataset}/image-${item.backbone}.pt
      - dvclive/${item.dataset}/image-${item.backbone}:
          cache: false

  train_state:
    matrix:
      dataset: ${datasets}
      regressor: ${state.compare}
    cmd: python stages/train_state.py ${item.dataset} ${item.regressor}
    deps:
      - stages/train_state.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/windows.py
      - src/dmlram/crossfit.py
      - src/dmlram/state_models.py
      - data/windows/${item.dataset}
    params:
      - seed
      - state.${item.regressor}
    outs:
      - data/preds/${item.dataset}/state-${item.regressor}.parquet
      - data/models/${item.dataset}/state-${item.regressor}.pkl

  fuse:
    matrix:
      dataset: ${datasets}
      backbone: ${image.compare}
      regressor: ${state.compare}
    cmd: python stages/fuse.py ${item.dataset} ${item.backbone} ${item.regressor}
    deps:
      - stages/fuse.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/windows.py
      - src/dmlram/crossfit.py
      - src/dmlram/training.py
      - src/dmlram/fusion.py
      - data/windows/${item.dataset}
      - data/preds/${item.dataset}/image-${item.backbone}.parquet
      - data/preds/${item.dataset}/state-${item.regressor}.parquet
    params:
      - seed
      - fusion
    outs:
      - data/preds/${item.dataset}/fusion-${item.backbone}+${item.regressor}.parquet
      - data/models/${item.dataset}/fusion-${item.backbone}+${item.regressor}.pt
      - dvclive/${item.dataset}/fusion-${item.backbone}+${item.regressor}:
          cache: false

  evaluate:
    cmd: python stages/evaluate.py
    deps:
      - stages/evaluate.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/metrics.py
      - src/dmlram/report.py
      - src/dmlram/predictor.py
      - reference/paper_tables.json
      - data/windows
      - data/preds
      - data/models
    params:
      - seed
      - datasets
      - image.compare
      - image.backbone
      - state.compare
      - state.regressor
      - evaluate
    outs:
      - models
      - metrics/metrics.json:
          cache: false
      - metrics/summary.json:
          cache: false
      - metrics/tables.md:
          cache: false

  plot:
    matrix:
      dataset: ${datasets}
    cmd: python stages/plot.py ${item.dataset}
    deps:
      - stages/plot.py
      - src/dmlram/params.py
      - src/dmlram/cli.py
      - src/dmlram/plots.py
      - metrics/metrics.json
      - data/windows/${item.dataset}
      - data/preds/${item.dataset}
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
      - plots/${item.dataset}/headline_pred_vs_actual.png:
          cache: false
      - plots/${item.dataset}/headline_pred_vs_actual.csv:
          cache: false
          template: scatter
          x: actual
          y: predicted

metrics:
  - metrics/summary.json
  - metrics/metrics.json

plots:
  - dvclive:
      x: step
