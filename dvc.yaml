stages:
  fetch:
    matrix:
      dataset: ${datasets}
    cmd: python stages/fetch.py ${item.dataset}
    deps:
      - stages/fetch.py
      - src/dmlram/params.py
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
      - src/dmlram/contract.py
      - src/dmlram/windows.py
      - data/raw/${item.dataset}
    params:
      - seed
      - window
    outs:
      - data/windows/${item.dataset}
