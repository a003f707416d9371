# Parameters of the DVC pipeline (dvc.yaml), one block per stage. Each `pipeline` command reads
# its own block with `--params params.yaml` (an unknown key is an error that names it); options
# given on the command line override the block. `dvc repro` reruns a stage when its block changes.

# the logs recorded and processed, one per built-in fault scenario (see `recorder scenarios`)
scenarios:
  - babble
  - blocked-joint
  - deformed-limb

# `recorder record`: every key is passed as its option (--arm sturm6 --steps 400 ...), so the keys
# are the recorder's option names; the fast mode is `observe: synthetic` with `noise: paper` (and
# `dropout`), which the camera mode refuses.
record:
  arm: sturm6
  steps: 400       # the scenarios' four blocks of 100 steps
  seed: 0
  observe: camera  # rendered frames
  # teleport: each target is set, then the arm settles under gravity (about 80 physics sub-steps a step;
  # drive simulates the whole path, about 530, and doubles the recording time); a step's frame shows the
  # settled arm either way
  motion: teleport

# `pipeline extract` (pipeline.extract.ExtractParams)
extract:
  settle_ms: 0.0

# `pipeline fit` (pipeline.params.FitParams): learn from the healthy first block of every log
fit:
  learn_steps: 100
  theta: auto  # rendered frames: thresholds 3 sigma of the noise estimated from the data
  max_complexity: 2

# `pipeline select` (pipeline.params.SelectParams)
select:
  end_effector: null  # null: the part with the most actions on its path to the camera

# `pipeline detect` (pipeline.monitor.MonitorParams): from scratch, as measured in the README
detect:
  d_train: 30
  d_test: 15
  learn_steps: 100
  theta: auto  # thresholds from the noise estimated while learning (rendered frames)
  trim: 0.2  # leave a window's largest fifth of errors out of its mean (heavy-tailed perception)
  test: cusum  # the sequential test (window: the paper's window test)
  false_alarm_steps: 100000  # cusum: mean steps between false alarms per edge
  switch: true  # cusum: a remembered model replaces an edge once it explains the pair better (repairs, repeats)

# The paper's benchmarks, each behind its `run` flag (off by default: they take from minutes to an
# hour). A stage that is off writes a result that says so; turn one on and `dvc repro` runs it.
benchmarks:
  table1:  # benchmarks/table1_detect.py: recovery times, beside the paper's Table 1
    run: false
    seeds: 20
    babble_seeds: 5
    mode: synthetic
  fig15:  # benchmarks/fig15_prediction.py: prediction error against samples, the paper's Fig. 15
    run: false
    seeds: 10
  table2:  # benchmarks/table2_control.py: following a trajectory before and after a bent limb, Table 2
    run: false
    runs: 20
    mode: synthetic
