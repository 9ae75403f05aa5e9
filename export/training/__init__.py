"""Training and evaluation: MELD reading, the training loop and its state, metrics, evaluation, calibration."""
