# The pipeline, once per scenario S of params.yaml; each stage reads its predecessor's files:
#   record -> extract@S -> fit@S -> select@S -> metrics@S
#               extract@S -> detect@S -> metrics@S, report@S   (detect learns its own schema from scratch)
#   table1, fig15, table2 (the benchmarks; off unless params.yaml turns them on) -> report@S
# `dvc dag` draws it. `dvc repro` reruns what changed: a stage depends on its inputs, on the code it
# runs (a test checks these lists against the imports) and on its block of params.yaml, which every
# `pipeline` command is given explicitly (--params). Stages run the project's own commands (put the
# venv's bin first on PATH). Where two stages write into one directory, each lists its files.
stages:
  # every scenario's log at once, one recorder process per core (tools/record_scenarios.py runs
  # `recorder record ${record} --scenario S --force -o datasets/logs/S.mcap` for each S)
  record:
    cmd: python tools/record_scenarios.py --params params.yaml -o datasets/logs -- ${record}
    deps:
      - tools/record_scenarios.py
      - recorder
      - pipeline/__init__.py
      - pipeline/checks.py
      - pipeline/errors.py
      - pipeline/params.py
      - pipeline/transforms.py
      - pipeline/io/__init__.py
      - pipeline/io/cdr.py
      - pipeline/io/contracts.py
      - pipeline/io/files.py
      - pipeline/io/logs.py
      - pipeline/io/mcap_records.py
      - pipeline/io/topics.py
      - pipeline/cli/__init__.py
      - pipeline/cli/common.py
    params:
      - scenarios
      - record
    outs:
      - datasets/logs

  extract:
    foreach: ${scenarios}
    do:
      cmd: pipeline extract datasets/logs/${item}.mcap -o datasets/extracted/${item} --force --params params.yaml
      deps:
        - datasets/logs/${item}.mcap
        - pipeline/__init__.py
        - pipeline/checks.py
        - pipeline/errors.py
        - pipeline/params.py
        - pipeline/transforms.py
        - pipeline/io
        - pipeline/perception
        - pipeline/learn/__init__.py
        - pipeline/learn/dataset.py
        - pipeline/cli/__init__.py
        - pipeline/cli/common.py
        - pipeline/cli/main.py
        - pipeline/cli/extract.py
        - pipeline/stages/__init__.py
        - pipeline/stages/extract.py
      params:
        - extract
      outs:
        - datasets/extracted/${item}

  fit:
    foreach: ${scenarios}
    do:
      cmd: pipeline fit datasets/extracted/${item} -o datasets/models/${item} --force --params params.yaml
      deps:
        - datasets/extracted/${item}
        - pipeline/__init__.py
        - pipeline/checks.py
        - pipeline/errors.py
        - pipeline/params.py
        - pipeline/transforms.py
        - pipeline/io
        - pipeline/learn
        - pipeline/cli/__init__.py
        - pipeline/cli/common.py
        - pipeline/cli/main.py
        - pipeline/cli/fit.py
        - pipeline/stages/__init__.py
        - pipeline/stages/fit.py
        - pipeline/stages/select.py
      params:
        - fit
      outs:  # select writes schema.json into the same directory
        - datasets/models/${item}/candidates.parquet
        - datasets/models/${item}/fit.json
        - datasets/models/${item}/models

  select:
    foreach: ${scenarios}
    do:
      cmd: pipeline select datasets/models/${item} --params params.yaml
      deps:
        - datasets/models/${item}/candidates.parquet
        - datasets/models/${item}/fit.json
        - datasets/models/${item}/models
        - datasets/extracted/${item}
        - pipeline/__init__.py
        - pipeline/checks.py
        - pipeline/errors.py
        - pipeline/params.py
        - pipeline/transforms.py
        - pipeline/io
        - pipeline/learn
        - pipeline/cli/__init__.py
        - pipeline/cli/common.py
        - pipeline/cli/main.py
        - pipeline/cli/fit.py
        - pipeline/stages/__init__.py
        - pipeline/stages/select.py
      params:
        - select
      outs:
        - datasets/models/${item}/schema.json
        - datasets/models/${item}/refined

  # From scratch (the monitor learns its schema from the first detect.learn_steps steps of the
  # extraction), not from select's schema: see docs/explanation.md.
  detect:
    foreach: ${scenarios}
    do:
      cmd: >-
        pipeline detect datasets/extracted/${item} -o reports/${item} --no-report --force --params params.yaml
      deps:
        - datasets/extracted/${item}
        - pipeline
      params:
        - detect
      outs:
        - reports/${item}/events.json
        - reports/${item}/timeline.parquet
        - reports/${item}/summary.json
        - reports/${item}/trees.json
        - reports/${item}/candidates.parquet
        - reports/${item}/models

  metrics:
    foreach: ${scenarios}
    do:
      cmd: >-
        pipeline metrics reports/${item} --log datasets/logs/${item}.mcap
        --model datasets/models/${item} --extracted datasets/extracted/${item}
      deps:
        - datasets/logs/${item}.mcap
        - datasets/extracted/${item}
        - datasets/models/${item}/fit.json
        - datasets/models/${item}/models
        - datasets/models/${item}/refined
        - datasets/models/${item}/schema.json
        - reports/${item}/events.json
        - reports/${item}/timeline.parquet
        - pipeline
      metrics:
        - reports/${item}/metrics.json
      outs:  # the curves as tables
        - reports/${item}/plots/end_effector_error.csv
        - reports/${item}/plots/models_held.csv
      # the same curves drawn (dvc plots show puts images on its page as they are: no Vega from a CDN,
      # so the page renders offline)
      plots:
        - reports/${item}/plots/end_effector_error.png
        - reports/${item}/plots/models_held.png

  # The report reads the run, the extraction and the log the run names (to draw a few camera frames
  # with what extract found in them), and the benchmark results; it detects and fits nothing.
  report:
    foreach: ${scenarios}
    do:
      cmd: pipeline report reports/${item} --benchmarks reports/benchmarks
      deps:
        - datasets/logs/${item}.mcap
        - datasets/extracted/${item}
        - reports/${item}/events.json
        - reports/${item}/summary.json
        - reports/${item}/timeline.parquet
        - reports/${item}/trees.json
        - reports/${item}/candidates.parquet
        - reports/${item}/models
        - reports/benchmarks/fig15.json
        - reports/benchmarks/table1.json
        - reports/benchmarks/table2.json
        - pipeline
      outs:
        - reports/${item}/report.html

  # The benchmarks: each writes reports/benchmarks/NAME.json (the report renders it); when its
  # `run` flag in params.yaml is false it writes a result saying it was not run.
  table1:
    cmd: >-
      if ${benchmarks.table1.run}; then
      python benchmarks/table1_detect.py --seeds ${benchmarks.table1.seeds}
      --babble-seeds ${benchmarks.table1.babble_seeds} --mode ${benchmarks.table1.mode}
      --json reports/benchmarks/table1.json;
      else pipeline benchmark-skipped table1 -o reports/benchmarks/table1.json
      --title "Table 1: recovery after a failure, its repair and the same failure again"
      --command "python benchmarks/table1_detect.py" --flag benchmarks.table1.run; fi
    deps:
      - benchmarks/table1_detect.py
      - pipeline
      - recorder
    params:
      - benchmarks.table1
    outs:
      - reports/benchmarks/table1.json

  fig15:
    cmd: >-
      if ${benchmarks.fig15.run}; then
      python benchmarks/fig15_prediction.py --seeds ${benchmarks.fig15.seeds}
      --json reports/benchmarks/fig15.json;
      else pipeline benchmark-skipped fig15 -o reports/benchmarks/fig15.json
      --title "Fig. 15: prediction error of a schema learned from N samples"
      --command "python benchmarks/fig15_prediction.py" --flag benchmarks.fig15.run; fi
    deps:
      - benchmarks/fig15_prediction.py
      - pipeline
      - recorder
    params:
      - benchmarks.fig15
    outs:
      - reports/benchmarks/fig15.json

  table2:
    cmd: >-
      if ${benchmarks.table2.run}; then
      python benchmarks/table2_control.py --runs ${benchmarks.table2.runs} --mode ${benchmarks.table2.mode}
      --json reports/benchmarks/table2.json;
      else pipeline benchmark-skipped table2 -o reports/benchmarks/table2.json
      --title "Table 2: reaching targets with the learned schema, before and after a bent limb"
      --command "python benchmarks/table2_control.py" --flag benchmarks.table2.run; fi
    deps:
      - benchmarks/table2_control.py
      - pipeline
      - recorder
    params:
      - benchmarks.table2
    outs:
      - reports/benchmarks/table2.json
