"""Workstation subcommands: `ugotme export`, and train/eval/extract-faces/calibrate/pack-default."""
