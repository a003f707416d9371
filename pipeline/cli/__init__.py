"""The `pipeline` command: one module per command (`pipeline.cli.main` is the group), the options
and error handling they share in `pipeline.cli.common`."""
