"""The stages of the pipeline: read inputs, call the algorithms, write outputs."""
