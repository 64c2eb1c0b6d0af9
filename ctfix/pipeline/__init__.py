"""Pipelines: a validated TOML file names the stages and their parameters; ``run`` chains them."""
