# The pipeline, once per scenario S of params.yaml:
#   record@S -> extract@S -> fit@S -> select@S -> metrics@S
#   record@S -> detect@S -> metrics@S, report@S
#   table1, fig15, table2 (the benchmarks; off unless params.yaml turns them on) -> report@S
# `dvc repro` reruns what changed: a stage depends on its inputs, on the modules it runs and on
# its block of params.yaml. Stages run the project's own commands (put the venv's bin first on
# PATH). Where two stages write into one directory, each lists its files, not the directory.
stages:
  record:
    foreach: ${scenarios}
    do:
      cmd: recorder record ${record} --scenario ${item} --force -o datasets/logs/${item}.mcap
      deps:
        - recorder
        - pipeline/__init__.py
        - pipeline/clitools.py
        - pipeline/errors.py
        - pipeline/logs.py
        - pipeline/transforms.py
      params:
        - record
      outs:
        - datasets/logs/${item}.mcap

  extract:
    foreach: ${scenarios}
    do:
      cmd: pipeline extract datasets/logs/${item}.mcap -o datasets/extracted/${item} --params params.yaml
      deps:
        - datasets/logs/${item}.mcap
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/errors.py
        - pipeline/extract.py
        - pipeline/logs.py
        - pipeline/params.py
        - pipeline/perception.py
        - pipeline/tables.py
        - pipeline/transforms.py
      params:
        - extract
      outs:
        - datasets/extracted/${item}

  fit:
    foreach: ${scenarios}
    do:
      cmd: pipeline fit datasets/extracted/${item} -o datasets/models/${item} --params params.yaml
      deps:
        - datasets/extracted/${item}
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/errors.py
        - pipeline/fit.py
        - pipeline/gp.py
        - pipeline/logs.py
        - pipeline/models.py
        - pipeline/params.py
        - pipeline/tables.py
        - pipeline/transforms.py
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
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/errors.py
        - pipeline/fit.py
        - pipeline/gp.py
        - pipeline/logs.py
        - pipeline/models.py
        - pipeline/params.py
        - pipeline/schema.py
        - pipeline/select.py
        - pipeline/structure.py
        - pipeline/tables.py
        - pipeline/transforms.py
      params:
        - select
      outs:
        - datasets/models/${item}/schema.json

  # From scratch (the monitor learns its schema from the first detect.learn_steps steps), not
  # from select's schema: see "The DVC pipeline" in the README. detect extracts the log itself
  # into its own cache (keyed on the log's content), which is this stage's uncached output.
  detect:
    foreach: ${scenarios}
    do:
      cmd: >-
        pipeline detect datasets/logs/${item}.mcap -o reports/${item}
        --cache datasets/detect-cache/${item} --no-report --params params.yaml
      deps:
        - datasets/logs/${item}.mcap
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/detect.py
        - pipeline/errors.py
        - pipeline/extract.py
        - pipeline/fit.py
        - pipeline/gp.py
        - pipeline/logs.py
        - pipeline/models.py
        - pipeline/monitor.py
        - pipeline/params.py
        - pipeline/perception.py
        - pipeline/schema.py
        - pipeline/structure.py
        - pipeline/tables.py
        - pipeline/transforms.py
      params:
        - detect
      outs:
        - reports/${item}/events.json
        - reports/${item}/timeline.parquet
        - reports/${item}/summary.json
        - reports/${item}/trees.json
        - datasets/detect-cache/${item}:
            cache: false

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
        - datasets/models/${item}/schema.json
        - reports/${item}/events.json
        - reports/${item}/timeline.parquet
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/detect.py
        - pipeline/errors.py
        - pipeline/evaluate.py
        - pipeline/extract.py
        - pipeline/fit.py
        - pipeline/gp.py
        - pipeline/logs.py
        - pipeline/metrics.py
        - pipeline/models.py
        - pipeline/monitor.py
        - pipeline/perception.py
        - pipeline/schema.py
        - pipeline/structure.py
        - pipeline/tables.py
        - pipeline/transforms.py
      metrics:
        - reports/${item}/metrics.json
      plots:
        - reports/${item}/plots/end_effector_error.csv:
            x: step
            y: end_effector_error_mm
            title: ${item}, end-effector prediction error of the monitor (mm)
        - reports/${item}/plots/models_held.csv:
            x: step
            y: models_held
            title: ${item}, local models held by the monitor

  # The report reads the run, the log and the extraction the run names, and the benchmark results.
  report:
    foreach: ${scenarios}
    do:
      cmd: pipeline report reports/${item} --benchmarks reports/benchmarks
      deps:
        - datasets/logs/${item}.mcap
        - datasets/detect-cache/${item}
        - reports/${item}/events.json
        - reports/${item}/summary.json
        - reports/${item}/timeline.parquet
        - reports/${item}/trees.json
        - reports/benchmarks/fig15.json
        - reports/benchmarks/table1.json
        - reports/benchmarks/table2.json
        - pipeline/__init__.py
        - pipeline/cli.py
        - pipeline/clitools.py
        - pipeline/detect.py
        - pipeline/errors.py
        - pipeline/extract.py
        - pipeline/fit.py
        - pipeline/gp.py
        - pipeline/logs.py
        - pipeline/models.py
        - pipeline/monitor.py
        - pipeline/perception.py
        - pipeline/report.py
        - pipeline/report_benchmarks.py
        - pipeline/report_figures.py
        - pipeline/report_frames.py
        - pipeline/report_html.py
        - pipeline/schema.py
        - pipeline/structure.py
        - pipeline/tables.py
        - pipeline/transforms.py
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
