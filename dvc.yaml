# Stages grow with the pipeline; `dvc repro` reruns what changed.
stages:
  record:
    foreach: ${scenarios}
    do:
      cmd: >-
        recorder record --arm ${record.arm} --scenario ${item} --steps ${record.steps}
        --seed ${record.seed} --force -o datasets/logs/${item}.mcap
      deps:
        - recorder
      params:
        - record.arm
        - record.steps
        - record.seed
      outs:
        - datasets/logs/${item}.mcap
